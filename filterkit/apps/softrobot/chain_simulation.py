"""The chains of a generation run simulated: one job per chain of trials, its records from one
simulator per process, run in this process or in worker processes (``spawn``)."""

from __future__ import annotations

import multiprocessing
import os
from collections.abc import Iterator, Sequence
from dataclasses import dataclass

import numpy as np
from tqdm.auto import tqdm

from ...data import SequenceRecord
from .arm_model import ArmConfig
from .simulator import NoiseConfig, SoftArmSimulator


@dataclass(frozen=True)
class _ChainJob:
    seed: int
    chain: int
    trials: int
    steps: int
    image_size: int
    images: bool
    background_blend: float
    background_seed: int
    noise: NoiseConfig
    config: ArmConfig

    def simulator_key(self) -> tuple:
        return (
            self.image_size,
            self.images,
            self.background_blend,
            self.background_seed,
            self.noise,
            self.config,
        )


_WORKER_SIMULATOR: tuple[tuple, SoftArmSimulator] | None = None


def _simulator_for(job: _ChainJob) -> SoftArmSimulator:
    """One simulator per process, reused across chains with the same settings (a GL context is
    the slow part of building one)."""
    global _WORKER_SIMULATOR
    if _WORKER_SIMULATOR is not None and _WORKER_SIMULATOR[0] == job.simulator_key():
        return _WORKER_SIMULATOR[1]
    if _WORKER_SIMULATOR is not None:
        _WORKER_SIMULATOR[1].close()
    simulator = SoftArmSimulator(
        job.config,
        image_size=job.image_size,
        render=job.images,
        noise=job.noise,
        background_blend=job.background_blend,
        background_seed=job.background_seed,
    )
    _WORKER_SIMULATOR = (job.simulator_key(), simulator)
    return simulator


def _chain_records(job: _ChainJob) -> Iterator[SequenceRecord]:
    simulator = _simulator_for(job)
    rng = np.random.default_rng(np.random.SeedSequence(job.seed, spawn_key=(job.chain,)))
    simulator.reset(simulator.sample_pressures(rng))
    for _ in range(job.trials):
        yield simulator.run_trial(rng, job.steps).to_record()


def _run_chain(job: _ChainJob) -> list[SequenceRecord]:
    return list(_chain_records(job))


def _release_simulator() -> None:
    global _WORKER_SIMULATOR
    if _WORKER_SIMULATOR is not None:
        _WORKER_SIMULATOR[1].close()
        _WORKER_SIMULATOR = None


def _worker_init(render_threads: int | None) -> None:
    # Mesa's CPU rasteriser starts one thread per core in every process; with one process per
    # core that oversubscribes the machine, so workers get ``render_threads`` each.
    if render_threads is not None and "LP_NUM_THREADS" not in os.environ:
        os.environ["LP_NUM_THREADS"] = str(render_threads)


def _serial_records(jobs: Sequence[_ChainJob], bar: tqdm) -> Iterator[SequenceRecord]:
    """The chains' records simulated in this process, chain after chain, counted on ``bar``;
    the simulator is released when they end (or the consumer stops)."""
    try:
        for job in jobs:
            for record in _chain_records(job):
                bar.update(record.steps)
                yield record
    finally:
        _release_simulator()


def _parallel_records(
    jobs: Sequence[_ChainJob], workers: int, bar: tqdm
) -> Iterator[SequenceRecord]:
    """The chains' records simulated in up to ``workers`` processes, in chain order, counted on
    ``bar``."""
    # 'spawn': children import mujoco afresh; MUJOCO_GL, chosen here, reaches them by the
    # environment. A forked copy of a process that holds OpenGL state is not safe.
    processes = min(workers, len(jobs))
    threads = max(1, (os.cpu_count() or 1) // processes)
    with multiprocessing.get_context("spawn").Pool(processes, _worker_init, (threads,)) as pool:
        for chain in pool.imap(_run_chain, jobs):
            for record in chain:
                bar.update(record.steps)
                yield record
