"""One training loop for every learned filter: :class:`Trainer`.

Its curriculum stages are in ``trainer_curriculum`` and its checkpoints, saved and resumed, in
``trainer_checkpoints`` (its two base classes)."""

from __future__ import annotations

import logging
import math
import os
import time
from pathlib import Path

import torch
from torch import Tensor, nn
from tqdm.auto import tqdm

from .._checks import check_positive_int
from ..sequences import Sequences
from . import distributed
from .checkpoint import has_checkpoint
from .history import TrainHistory
from .random_streams import _stream_seed
from .schedules import make_scheduler
from .train_config import TrainConfig
from .trainable import Trainable
from .trainer_checkpoints import TrainerCheckpoints, _json_normalised
from .trainer_curriculum import TrainerCurriculum
from .window_sampling import sample_windows, to_device

logger = logging.getLogger("filterkit.training")


class Trainer(TrainerCurriculum, TrainerCheckpoints):
    """Trains any :class:`~filterkit.training.Trainable` module with AdamW on random windows.

    ``model`` is an ``nn.Module`` with ``training_loss`` and ``config`` (see :class:`Trainable`);
    its parameters that require gradients when the trainer is built are the ones it trains.
    ``checkpoint_dir`` (by convention under the project's ``models/`` folder) receives
    ``checkpoint.pt``, ``config.json`` and ``history.json`` after every validation, every
    ``checkpoint_every`` steps and at the end; ``data_fingerprint`` (e.g.
    :func:`filterkit.data.fingerprint` of the training file) is stored with them and checked on
    resume.

    A run is deterministic for ``config.seed``: window draws come from a generator seeded with
    ``seed + rank`` and the model's ``generator`` from another derived stream. Initialising the
    module (``torch.manual_seed`` before building it) is the caller's job.

    Under ``torchrun`` with more than one process the trainer joins the process group, trains a
    DistributedDataParallel copy per process on different windows (``batch_size`` windows per
    process), averages validation losses over processes and writes checkpoints and progress from
    rank 0 only; every process must get the same arguments, and resuming reads the checkpoint
    from every process (a shared file system).
    """

    def __init__(
        self,
        model: nn.Module,
        config: TrainConfig,
        *,
        checkpoint_dir: str | os.PathLike[str] | None = None,
        data_fingerprint: str | None = None,
    ) -> None:
        if not isinstance(model, nn.Module) or not isinstance(model, Trainable):
            raise TypeError(
                "model: expected a torch.nn.Module with training_loss(batch, *, generator) and config(), "
                f"got {type(model).__name__}"
            )
        if not isinstance(config, TrainConfig):
            raise TypeError(f"config: expected a TrainConfig, got {type(config).__name__}")
        if data_fingerprint is not None and not isinstance(data_fingerprint, str):
            raise TypeError(
                f"data_fingerprint: expected a str or None, got {type(data_fingerprint).__name__}"
            )
        try:
            self._model_config = _json_normalised(model.config())
        except TypeError as error:
            raise TypeError(
                f"{type(model).__name__}.config(): expected a JSON-serialisable dict ({error})"
            ) from None
        self._trainable = {name: p.requires_grad for name, p in model.named_parameters()}
        if not any(self._trainable.values()):
            raise ValueError(
                f"model: expected parameters that require gradients, {type(model).__name__} has none"
            )
        self._check_curriculum(config.curriculum)

        first = next(p for p in model.parameters())
        self.context = distributed.setup(first.device)
        self.model = model.to(self.context.device) if self.context.distributed else model
        self.device = self.context.device if self.context.distributed else first.device
        self.config = config
        self.checkpoint_dir = None if checkpoint_dir is None else Path(checkpoint_dir)
        self.data_fingerprint = data_fingerprint

        self.optimizer = torch.optim.AdamW(
            [p for p in self.model.parameters() if p.requires_grad],
            lr=config.lr,
            weight_decay=config.weight_decay,
        )
        self.scheduler = make_scheduler(self.optimizer, config)
        self.step = 0
        self.history = TrainHistory()
        self._best_state: dict[str, Tensor] | None = None
        self._bad_evals = 0
        self._elapsed = 0.0
        self._window_generator = torch.Generator().manual_seed(config.seed + self.context.rank)
        self._loss_generator = torch.Generator(self.device).manual_seed(
            _stream_seed(config.seed, self.context.rank, "loss")
        )
        self._adapter = distributed.LossModule(self.model)
        self._loss_module: nn.Module | None = None
        self._stage_index: int | None = None
        # Wall-clock bookkeeping: seconds of earlier sessions, and the start of the running one.
        self._session_start: float | None = None
        self._session_elapsed = 0.0
        self._time_up = False

    # -- the loop ----------------------------------------------------------------------------

    def fit(
        self,
        train: Sequences,
        val: Sequences | None = None,
        *,
        resume: bool = False,
        stop_after: int | None = None,
    ) -> TrainHistory:
        """Train on windows of ``train`` until a stopping rule fires; returns the history.

        ``train`` and ``val`` hold states [B, T, D] (the ground truth the loss needs),
        observations, actions and masks as in :class:`~filterkit.sequences.Sequences`. The
        validation loss is ``training_loss`` on whole ``val`` sequences (in chunks of
        ``batch_size``, without curriculum loss options, in eval mode, without gradients). Early
        stopping counts evaluations only after the curriculum, but the best weights are chosen
        over every evaluation and restored when training ends.

        ``resume=True`` first loads ``checkpoint_dir``'s checkpoint if there is one (a fresh
        start otherwise, so a re-queued job can always pass it). ``stop_after`` pauses after
        that many more steps (the history's ``stopped`` is then 'paused' and the latest, not the
        best, weights stay in the model), e.g. to split a run into job-sized sessions; the
        schedule still spans ``max_steps``.
        """
        self._check_data("train", train)
        if val is not None:
            self._check_data("val", val)
        if stop_after is not None:
            check_positive_int("stop_after", stop_after)
        if resume:
            if self.checkpoint_dir is None:
                raise ValueError(
                    "resume: expected a Trainer with checkpoint_dir, got checkpoint_dir=None"
                )
            if has_checkpoint(self.checkpoint_dir):
                self.resume()
            elif self.context.is_main:
                logger.info("no checkpoint in %s: starting from step 0", self.checkpoint_dir)
        pause_at = None if stop_after is None else self.step + stop_after
        rank, world = self.context.rank, self.context.world_size
        val_shard = None if val is None else val.select(slice(rank, None, world))

        self._session_start, self._session_elapsed = time.perf_counter(), self._elapsed
        self._time_up = self._any_process(self._out_of_time())
        was_training = self.model.training
        bar = tqdm(
            total=self.config.max_steps,
            initial=min(self.step, self.config.max_steps),
            desc="training",
            unit="step",
            dynamic_ncols=True,
            disable=not (self.config.progress and self.context.is_main),
        )
        try:
            reason = self._stop_reason(pause_at)
            while reason is None:
                self._train_step(train)
                bar.update(1)
                ending = self.step >= self.config.max_steps or self._time_up
                validated = val_shard is not None and (
                    self.step % self.config.val_every == 0
                    or self.step in self.config.val_at
                    or ending
                )
                if validated:
                    self._validate(val_shard)
                reason = self._stop_reason(pause_at)
                self.history.stopped = reason
                if self.step % self.config.log_every == 0 or reason is not None:
                    self._log(bar)
                every = self.config.checkpoint_every
                if self.checkpoint_dir is not None and (
                    reason is not None
                    or validated
                    or (every is not None and self.step % every == 0)
                ):
                    self.save()
            self.history.stopped = reason
            if reason != "paused" and self._best_state is not None:
                self.model.load_state_dict(self._best_state)
        finally:
            self._elapsed, self._session_start = self._elapsed_now(), None
            bar.close()
            self._release()
            self.model.train(was_training)
        return self.history

    def _check_data(self, name: str, data: Sequences) -> None:
        if not isinstance(data, Sequences):
            raise TypeError(f"{name}: expected filterkit.Sequences, got {type(data).__name__}")
        if data.batch_size == 0 or data.steps == 0 or data.states.shape[-1] == 0:
            raise ValueError(
                f"{name}.states: expected ground truth [B, T, D] with B, T, D >= 1, got shape {list(data.states.shape)}"
            )
        if name == "train" and self.config.window is not None and self.config.window > data.steps:
            raise ValueError(
                f"config.window: expected at most the length T={data.steps} of train, got {self.config.window}"
            )

    def _elapsed_now(self) -> float:
        if self._session_start is None:
            return self._elapsed
        return self._session_elapsed + time.perf_counter() - self._session_start

    def _out_of_time(self) -> bool:
        return (
            self.config.max_seconds is not None and self._elapsed_now() >= self.config.max_seconds
        )

    def _any_process(self, flag: bool) -> bool:
        # Every process must stop at the same step, or the others would wait in a collective forever.
        return bool(distributed.all_reduce_sum(torch.tensor([float(flag)]), self.context)[0] > 0)

    def _stop_reason(self, pause_at: int | None) -> str | None:
        if self.step >= self.config.max_steps:
            return "max_steps"
        if self._time_up:
            return "max_seconds"
        if self.config.patience is not None and self._bad_evals >= self.config.patience:
            return "early_stopping"
        if pause_at is not None and self.step >= pause_at:
            return "paused"
        return None

    def _train_step(self, train: Sequences) -> None:
        index, stage = self._stage(self.step)
        if index != self._stage_index or self._loss_module is None:
            self._apply_stage(index, stage)
        options = {} if stage is None else dict(stage.loss_options)
        batch = sample_windows(
            train,
            batch_size=self.config.batch_size,
            window=self.config.window,
            generator=self._window_generator,
        )
        batch = to_device(batch, self.device)
        self.model.train()
        # Every parameter, not only the optimiser's: a frozen part (a pre-trained process model)
        # may carry a stale gradient from its own training, which would join the clipping norm
        # (and be rescaled by it at every step, so that a resumed run would differ).
        self.model.zero_grad(set_to_none=True)
        assert self._loss_module is not None
        loss = self._loss_module(batch, self._loss_generator, options)
        self._check_loss(loss)
        loss.backward()
        # Frozen parameters (and any the loss did not reach) have no gradient and take no part.
        with_grad = [p for p in self.model.parameters() if p.grad is not None]
        if self.config.grad_clip is not None:
            grad_norm = torch.nn.utils.clip_grad_norm_(with_grad, self.config.grad_clip)
        else:
            grad_norm = torch.nn.utils.get_total_norm([p.grad for p in with_grad])
        # One collective per step carries both the loss (for the record) and the time flag.
        flag = torch.tensor(float(self._out_of_time()), dtype=torch.float64)
        local = torch.stack([loss.detach().to("cpu", torch.float64), flag])
        total = distributed.all_reduce_sum(local, self.context)
        mean_loss, self._time_up = float(total[0]) / self.context.world_size, bool(total[1] > 0)
        norm = float(grad_norm)
        if not (math.isfinite(mean_loss) and math.isfinite(norm)):
            raise FloatingPointError(
                f"step {self.step + 1}: expected a finite loss and gradient norm, got loss {mean_loss} and "
                f"gradient norm {norm}; lower config.lr, set config.grad_clip or check the model"
            )
        lr = float(self.optimizer.param_groups[0]["lr"])
        self.optimizer.step()
        self.scheduler.step()
        self.step += 1
        record = self.history
        record.step.append(self.step)
        record.loss.append(mean_loss)
        record.lr.append(lr)
        record.grad_norm.append(norm)
        record.time.append(self._elapsed_now())
        record.stage.append(index)

    def _check_loss(self, loss: object) -> None:
        where = f"{type(self.model).__name__}.training_loss"
        if not isinstance(loss, Tensor) or loss.dim() != 0 or not loss.is_floating_point():
            shape = list(loss.shape) if isinstance(loss, Tensor) else type(loss).__name__
            raise TypeError(f"{where}: expected a scalar floating-point tensor, got {shape}")
        if not loss.requires_grad:
            raise ValueError(
                f"{where}: expected a loss that depends on the trainable parameters, got one without a gradient "
                f"(at step {self.step + 1}, curriculum stage {self._stage_index})"
            )

    def _validation_loss(self, batch: Sequences, *, generator: torch.Generator) -> Tensor:
        # The model's own validation metric when it has one, else its training loss.
        score = getattr(self.model, "validation_loss", None) or self.model.training_loss
        return score(batch, generator=generator)

    def _validate(self, shard: Sequences) -> float:
        sums = torch.zeros(2, dtype=torch.float64)
        if shard.batch_size > 0:
            was_training = self.model.training
            self.model.eval()
            generator = torch.Generator(self.device).manual_seed(
                _stream_seed(self.config.seed, 0, "validation")
            )
            with torch.no_grad():
                for start in range(0, shard.batch_size, self.config.batch_size):
                    chunk = to_device(
                        shard.select(slice(start, start + self.config.batch_size)), self.device
                    )
                    loss = self._validation_loss(chunk, generator=generator)
                    sums[0] += float(loss) * chunk.batch_size
                    sums[1] += chunk.batch_size
            self.model.train(was_training)
        total = distributed.all_reduce_sum(sums, self.context)
        value = float(total[0] / total[1])
        self.history.val_step.append(self.step)
        self.history.val_loss.append(value)
        best = self.history.best_val_loss
        if math.isfinite(value) and (best is None or value < best):
            self.history.best_val_loss, self.history.best_step = value, self.step
            self._best_state = {k: v.detach().clone() for k, v in self.model.state_dict().items()}
            self._bad_evals = 0
        elif self._stage(self.step)[1] is None:
            self._bad_evals += 1
        return value

    def _log(self, bar: tqdm) -> None:
        if not self.context.is_main or not self.history.loss:
            return
        recent = self.history.loss[-self.config.log_every :]
        loss = sum(recent) / len(recent)
        lr = self.history.lr[-1]
        val = self.history.val_loss[-1] if self.history.val_loss else None
        if not bar.disable:
            postfix = {"loss": f"{loss:.4g}", "lr": f"{lr:.3g}"}
            if val is not None:
                postfix["val"] = f"{val:.4g}"
            bar.set_postfix(postfix, refresh=False)
        else:
            logger.info(
                "step %d/%d: loss %.4g, lr %.3g, val %s",
                self.step,
                self.config.max_steps,
                loss,
                lr,
                "-" if val is None else f"{val:.4g}",
            )
