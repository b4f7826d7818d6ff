"""The curriculum of a training run: :class:`TrainerCurriculum`, the part of
:class:`~filterkit.training.Trainer` that trains each stage's parameters (and checks the stages)."""

from __future__ import annotations

from . import distributed
from .train_config import CurriculumStage


def _matches(name: str, prefix: str) -> bool:
    prefix = prefix.rstrip(".")
    return name == prefix or name.startswith(prefix + ".")


class TrainerCurriculum:
    """A base class of :class:`~filterkit.training.Trainer`: its curriculum stages, which set the
    trainer's parameters that require gradients and wrap its loss for each stage."""

    def _check_curriculum(self, stages: tuple[CurriculumStage, ...]) -> None:
        trainable = [name for name, flag in self._trainable.items() if flag]
        for index, stage in enumerate(stages):
            for prefix in stage.trainable or ():
                if not any(_matches(name, prefix) for name in trainable):
                    shown = ", ".join(trainable[:8]) + (", ..." if len(trainable) > 8 else "")
                    raise ValueError(
                        f"config.curriculum[{index}].trainable: expected prefixes of trainable parameter names "
                        f"({shown}), got {prefix!r}, which matches none"
                    )

    def _stage(self, step: int) -> tuple[int, CurriculumStage | None]:
        """The curriculum stage that optimiser step ``step`` (0-based) belongs to; None after the last."""
        boundary = 0
        for index, stage in enumerate(self.config.curriculum):
            boundary += stage.steps
            if step < boundary:
                return index, stage
        return len(self.config.curriculum), None

    def _apply_stage(self, index: int, stage: CurriculumStage | None) -> None:
        prefixes = None if stage is None else stage.trainable
        for name, parameter in self.model.named_parameters():
            chosen = prefixes is None or any(_matches(name, prefix) for prefix in prefixes)
            parameter.requires_grad_(self._trainable[name] and chosen)
        # Drop the previous DDP wrapper first so that its gradient hooks are gone before the new
        # one registers hooks for the new set of trainable parameters.
        self._loss_module = None
        self._loss_module = distributed.wrap(self._adapter, self.context)
        self._stage_index = index

    def _release(self) -> None:
        for name, parameter in self.model.named_parameters():
            parameter.requires_grad_(self._trainable[name])
        self._loss_module = None
        self._stage_index = None
