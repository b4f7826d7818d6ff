"""Saving and resuming a training run: :class:`TrainerCheckpoints`, the part of
:class:`~filterkit.training.Trainer` that writes its checkpoint files and continues from them."""

from __future__ import annotations

import json
import warnings
from datetime import datetime, timezone
from typing import Any

import torch

from .._version import __version__
from . import distributed
from .checkpoint import CHECKPOINT_FORMAT, read_checkpoint, write_checkpoint
from .history import TrainHistory
from .random_streams import _stream_seed


def _json_normalised(value: Any) -> Any:
    # Tuples become lists (and so on) exactly as they would after a trip through config.json.
    return json.loads(json.dumps(value))


class TrainerCheckpoints:
    """A base class of :class:`~filterkit.training.Trainer`: its :meth:`save` and :meth:`resume`,
    which write and restore the trainer's model, optimiser, schedule, history and random streams."""

    def save(self) -> None:
        """Write the checkpoint files to ``checkpoint_dir`` now (rank 0 writes; all ranks must call)."""
        if self.checkpoint_dir is None:
            raise ValueError(
                "save: expected a Trainer with checkpoint_dir, got checkpoint_dir=None"
            )
        cuda_state = torch.cuda.get_rng_state(self.device) if self.device.type == "cuda" else None
        local = {
            "windows": self._window_generator.get_state(),
            "loss": self._loss_generator.get_state(),
            "torch": torch.get_rng_state(),
            "cuda": cuda_state,
        }
        states = distributed.all_gather(local, self.context)
        if self.context.is_main:
            self._write(states)
        # Nobody may go on (and perhaps resume from the directory) before rank 0 has finished writing.
        distributed.barrier(self.context)

    def _write(self, states: list[dict[str, Any]]) -> None:
        assert self.checkpoint_dir is not None
        state = {
            "format": CHECKPOINT_FORMAT,
            "step": self.step,
            "model": self.model.state_dict(),
            "best_model": self._best_state,
            "optimizer": self.optimizer.state_dict(),
            "scheduler": self.scheduler.state_dict(),
            "best_val_loss": self.history.best_val_loss,
            "best_step": self.history.best_step,
            "bad_evals": self._bad_evals,
            "elapsed": self._elapsed_now(),
            "rng": {key: [s[key] for s in states] for key in states[0]},
            "history": self.history.to_dict(),
        }
        write_checkpoint(
            self.checkpoint_dir,
            state=state,
            config=self._run_config(),
            history=self.history.to_dict(),
        )

    def _run_config(self) -> dict[str, Any]:
        model_class = type(self.model)
        return {
            "model": self._model_config,
            "model_class": f"{model_class.__module__}.{model_class.__qualname__}",
            "train": self.config.to_dict(),
            "seed": self.config.seed,
            "data_fingerprint": self.data_fingerprint,
            "world_size": self.context.world_size,
            "torch_version": torch.__version__,
            "filterkit_version": __version__,
            "date": datetime.now(timezone.utc).isoformat(timespec="seconds"),
        }

    def resume(self) -> int:
        """Load the latest checkpoint from ``checkpoint_dir``; returns the step it continues from.

        Restores weights, optimiser, schedule, step, best weights and early-stopping count, the
        elapsed time (the time budget covers all sessions), the history and the random states
        (window and loss generators of every rank, the global torch generator), so that
        continuing gives the same result as never stopping. Raises if there is no checkpoint, if
        the model's ``config()`` or the data fingerprint differ from the saved ones; warns if
        the training options differ.
        """
        if self.checkpoint_dir is None:
            raise ValueError(
                "resume: expected a Trainer with checkpoint_dir, got checkpoint_dir=None"
            )
        state, saved = read_checkpoint(self.checkpoint_dir, map_location="cpu")
        if saved["model"] != self._model_config:
            raise ValueError(
                f"{self.checkpoint_dir}: expected a checkpoint of a model with config {self._model_config}, "
                f"got {saved['model']}"
            )
        if None not in (saved.get("data_fingerprint"), self.data_fingerprint) and (
            saved["data_fingerprint"] != self.data_fingerprint
        ):
            raise ValueError(
                f"data_fingerprint: expected the checkpoint's {saved['data_fingerprint']!r} (resuming on other "
                f"data would mix two runs), got {self.data_fingerprint!r}"
            )
        current = _json_normalised(self.config.to_dict())
        changed = sorted(k for k in current if saved["train"].get(k) != current[k])
        if changed and self.context.is_main:
            warnings.warn(
                f"resuming {self.checkpoint_dir} with changed training options {changed}: "
                "the continuation will differ from an uninterrupted run",
                UserWarning,
                stacklevel=2,
            )
        self.model.load_state_dict(state["model"])
        self.optimizer.load_state_dict(state["optimizer"])
        self.scheduler.load_state_dict(state["scheduler"])
        self.step = int(state["step"])
        self._best_state = (
            None
            if state["best_model"] is None
            else {k: v.to(self.device) for k, v in state["best_model"].items()}
        )
        self._bad_evals = int(state["bad_evals"])
        self._elapsed = float(state["elapsed"])
        self.history = TrainHistory.from_dict(state["history"])
        self._restore_rng(state["rng"])
        self._release()
        return self.step

    def _restore_rng(self, rng: dict[str, list[Any]]) -> None:
        rank = self.context.rank
        if len(rng["windows"]) != self.context.world_size:
            # Another process count cannot continue the saved streams; derive fresh ones from
            # the step so that the run stays deterministic, if not equal to an uninterrupted one.
            if self.context.is_main:
                warnings.warn(
                    f"resuming a {len(rng['windows'])}-process checkpoint with {self.context.world_size} "
                    "processes: random streams are re-seeded",
                    UserWarning,
                    stacklevel=3,
                )
            self._window_generator.manual_seed(
                _stream_seed(self.config.seed, rank, f"windows/{self.step}")
            )
            self._loss_generator.manual_seed(
                _stream_seed(self.config.seed, rank, f"loss/{self.step}")
            )
            return
        self._window_generator.set_state(rng["windows"][rank])
        self._loss_generator.set_state(rng["loss"][rank])
        torch.set_rng_state(rng["torch"][rank])
        if rng["cuda"][rank] is not None and self.device.type == "cuda":
            torch.cuda.set_rng_state(rng["cuda"][rank], self.device)
