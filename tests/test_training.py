"""The trainer on toy Trainable models: convergence, stopping, curriculum, schedules, checkpoints."""

from __future__ import annotations

import json
import math
import time
from pathlib import Path

import pytest
import torch
from torch import nn

from filterkit.sequences import Sequences
from filterkit.training import (
    CurriculumStage,
    TrainConfig,
    Trainer,
    TrainHistory,
    gaussian_nll_loss,
    load_checkpoint,
    lr_factor,
    mse_loss,
    sample_windows,
)
from filterkit.training import checkpoint as checkpoint_module

DOUBLE = torch.float64


def ar1_sequences(
    batch: int, steps: int, *, coef: float, noise: float = 0.5, seed: int = 0, scale: float = 1.0
) -> Sequences:
    """Scalar AR(1) trajectories x_t = coef x_{t-1} + noise e_t, observed with extra noise."""
    generator = torch.Generator().manual_seed(seed)
    x = torch.zeros(batch, steps, 1, dtype=DOUBLE)
    x[:, 0] = torch.randn(batch, 1, generator=generator, dtype=DOUBLE)
    for t in range(1, steps):
        x[:, t] = coef * x[:, t - 1] + noise * torch.randn(
            batch, 1, generator=generator, dtype=DOUBLE
        )
    y = x + 0.1 * torch.randn(x.shape, generator=generator, dtype=DOUBLE)
    return Sequences(states=scale * x, observations={"y": scale * y})


class AR1(nn.Module):
    """Learns the AR(1) coefficient (and an offset) by one-step prediction MSE on true states.

    ``jitter`` perturbs the targets with noise from ``generator`` and weights the loss by a
    draw from the global torch generator, so that resuming must restore both random states.
    """

    def __init__(self, *, init: float = 0.0, jitter: float = 0.0, sleep: float = 0.0) -> None:
        super().__init__()
        self.init, self.jitter, self.sleep = init, jitter, sleep
        self.coef = nn.Parameter(torch.tensor(init, dtype=DOUBLE))
        self.offset = nn.Parameter(torch.tensor(0.0, dtype=DOUBLE))

    def training_loss(
        self, batch: Sequences, *, generator: torch.Generator | None = None, **options: object
    ) -> torch.Tensor:
        if self.sleep:
            time.sleep(self.sleep)
        x = batch.states[..., 0]
        prediction = self.coef * x[:, :-1] + self.offset
        target = x[:, 1:]
        weight = 1.0
        if self.jitter:
            target = target + self.jitter * torch.randn(
                target.shape, generator=generator, dtype=DOUBLE
            )
            weight = 1.0 + 0.1 * float(torch.rand(()))
        return weight * mse_loss(prediction.unsqueeze(-1), target.unsqueeze(-1))

    def config(self) -> dict:
        return {"init": self.init, "jitter": self.jitter, "sleep": self.sleep}


class TwoPart(nn.Module):
    """An 'encoder' (affine map of the state) feeding a 'dynamics' coefficient; records loss options."""

    def __init__(self) -> None:
        super().__init__()
        self.encoder = nn.Linear(1, 1, dtype=DOUBLE)
        self.dynamics = nn.Module()
        self.dynamics.coef = nn.Parameter(torch.tensor(0.1, dtype=DOUBLE))
        self.seen_options: list[dict] = []

    def training_loss(
        self, batch: Sequences, *, generator: torch.Generator | None = None, **options: object
    ) -> torch.Tensor:
        self.seen_options.append(dict(options))
        x = batch.states
        encoded = self.encoder(x)
        prediction = self.dynamics.coef * encoded[:, :-1]
        return mse_loss(prediction, x[:, 1:]) + float(
            options.get("encoder_weight", 0.0)
        ) * mse_loss(encoded, x)

    def config(self) -> dict:
        return {}


def quiet(**options: object) -> TrainConfig:
    return TrainConfig(progress=False, **options)  # type: ignore[arg-type]


def parameters(model: nn.Module) -> dict[str, torch.Tensor]:
    return {k: v.detach().clone() for k, v in model.state_dict().items()}


def test_learns_the_ar1_coefficient() -> None:
    train = ar1_sequences(64, 100, coef=0.8, seed=1)
    model = AR1()
    config = quiet(
        lr=0.05, schedule="cosine", warmup_steps=10, max_steps=300, batch_size=16, window=20
    )
    history = Trainer(model, config).fit(train)

    assert history.stopped == "max_steps" and len(history.loss) == 300 and history.step[-1] == 300
    # The loss falls from the state variance (~0.7) to the innovation variance noise^2 = 0.25.
    assert sum(history.loss[:5]) / 5 > 0.5
    assert sum(history.loss[-50:]) / 50 == pytest.approx(0.25, rel=0.1)
    # The least-squares AR(1) fit of the same data, with intercept, is what MSE training converges to.
    x = train.states[..., 0]
    past, future = x[:, :-1].reshape(-1), x[:, 1:].reshape(-1)
    design = torch.stack([past, torch.ones_like(past)], dim=1)
    least_squares = torch.linalg.lstsq(design, future.unsqueeze(1)).solution[0, 0]
    assert abs(model.coef.item() - least_squares.item()) < 0.01
    assert abs(model.coef.item() - 0.8) < 0.03


def test_same_seed_same_run_other_seed_other_windows() -> None:
    train = ar1_sequences(16, 40, coef=0.8)
    runs = []
    for seed in (3, 3, 4):
        torch.manual_seed(0)
        runs.append(
            Trainer(AR1(), quiet(lr=0.01, max_steps=15, batch_size=4, window=8, seed=seed))
            .fit(train)
            .loss
        )
    assert runs[0] == runs[1]
    assert runs[0] != runs[2]


def test_early_stopping_restores_the_best_weights() -> None:
    # Training data pull the coefficient to 0.9, validation data prefer 0.3: the validation
    # loss falls, then rises, and training must stop and go back to the best point.
    train = ar1_sequences(32, 50, coef=0.9, seed=1)
    val = ar1_sequences(8, 50, coef=0.3, seed=2)
    model = AR1()
    config = quiet(lr=0.02, max_steps=500, batch_size=8, window=10, val_every=1, patience=5)
    history = Trainer(model, config).fit(train, val)

    assert history.stopped == "early_stopping"
    assert len(history.loss) < 500
    assert history.best_val_loss == min(history.val_loss)
    assert history.val_step[-1] - history.best_step == 5
    assert history.val_loss[-1] > history.best_val_loss
    with torch.no_grad():
        restored = model.training_loss(val).item()
    assert restored == pytest.approx(history.best_val_loss, abs=1e-12)
    assert abs(model.coef.item() - 0.3) < 0.1


def test_curriculum_freezes_parameters_outside_the_stage() -> None:
    torch.manual_seed(0)
    train = ar1_sequences(16, 30, coef=0.7)
    model = TwoPart()
    stages = [{"steps": 6, "trainable": ["encoder"], "loss_options": {"encoder_weight": 2.0}}]
    config = quiet(lr=0.05, max_steps=12, batch_size=4, window=6, curriculum=stages)
    assert config.curriculum == (CurriculumStage(6, ("encoder",), {"encoder_weight": 2.0}),)
    trainer = Trainer(model, config)
    start = parameters(model)

    history = trainer.fit(train, stop_after=6)
    assert history.stopped == "paused" and trainer.step == 6
    after_stage = parameters(model)
    assert torch.equal(after_stage["dynamics.coef"], start["dynamics.coef"])  # bitwise: frozen
    assert not torch.equal(after_stage["encoder.weight"], start["encoder.weight"])
    assert not torch.equal(after_stage["encoder.bias"], start["encoder.bias"])
    assert all(p.requires_grad for p in model.parameters())  # restored after fit
    assert model.seen_options == [{"encoder_weight": 2.0}] * 6

    history = trainer.fit(train)
    assert history.stopped == "max_steps" and history.stage == [0] * 6 + [1] * 6
    assert not torch.equal(model.dynamics.coef, after_stage["dynamics.coef"])
    assert model.seen_options[6:] == [{}] * 6


def test_curriculum_prefix_must_name_parameters() -> None:
    config = quiet(curriculum=[{"steps": 2, "trainable": ["encoders"]}])
    with pytest.raises(ValueError, match="curriculum\\[0\\].trainable.*'encoders'"):
        Trainer(TwoPart(), config)
    with pytest.raises(ValueError, match="curriculum stage"):
        quiet(curriculum=[{"steps": 2, "trainable": ["encoder"], "typo": 1}])


def test_max_seconds_stops_the_run() -> None:
    train = ar1_sequences(8, 20, coef=0.8)
    start = time.perf_counter()
    history = Trainer(AR1(sleep=0.02), quiet(max_steps=100_000, max_seconds=0.3, batch_size=4)).fit(
        train
    )
    wall = time.perf_counter() - start
    assert history.stopped == "max_seconds"
    assert 2 <= len(history.loss) < 100
    assert 0.3 <= history.time[-1] < 0.3 + 0.5 and wall < 3.0


def test_gradient_clipping_bounds_the_applied_gradient() -> None:
    train = ar1_sequences(16, 30, coef=0.8, scale=100.0)  # large states: gradients in the thousands
    model = AR1()
    trainer = Trainer(model, quiet(lr=0.01, max_steps=20, batch_size=8, window=10, grad_clip=0.5))
    applied: list[float] = []

    def record(optimizer: torch.optim.Optimizer, args: object, kwargs: object) -> None:
        grads = [
            p.grad
            for group in optimizer.param_groups
            for p in group["params"]
            if p.grad is not None
        ]
        applied.append(torch.linalg.vector_norm(torch.stack([g.norm() for g in grads])).item())

    trainer.optimizer.register_step_pre_hook(record)
    history = trainer.fit(train)
    assert len(applied) == 20
    assert max(applied) <= 0.5 * (1 + 1e-6)
    assert min(history.grad_norm) > 0.5  # the clip was active: the recorded norms are before it
    for before, after in zip(history.grad_norm, applied):
        assert after == pytest.approx(min(before, 0.5), rel=1e-5)


def cosine(step: int, *, lr: float, warmup: int, total: int, floor: float) -> float:
    if step < warmup:
        return lr * (step + 1) / warmup
    p = (step - warmup) / (total - warmup)
    return lr * (floor + (1 - floor) * 0.5 * (1 + math.cos(math.pi * p)))


def polynomial(
    step: int, *, lr: float, warmup: int, total: int, floor: float, power: float
) -> float:
    if step < warmup:
        return lr * (step + 1) / warmup
    p = (step - warmup) / (total - warmup)
    return lr * (floor + (1 - floor) * (1 - p) ** power)


def test_schedules_follow_their_closed_forms() -> None:
    train = ar1_sequences(8, 20, coef=0.8)
    config = quiet(
        lr=0.1, schedule="cosine", warmup_steps=4, max_steps=12, min_lr_factor=0.1, batch_size=4
    )
    history = Trainer(AR1(), config).fit(train)
    expected = [cosine(s, lr=0.1, warmup=4, total=12, floor=0.1) for s in range(12)]
    assert history.lr == pytest.approx(expected, abs=1e-15)
    assert history.lr[3] == pytest.approx(0.1) and history.lr[8] == pytest.approx(
        0.1 * (0.1 + 0.9 * 0.5)
    )

    config = quiet(
        lr=0.1, schedule="polynomial", warmup_steps=3, max_steps=10, power=2.0, batch_size=4
    )
    history = Trainer(AR1(), config).fit(train)
    expected = [polynomial(s, lr=0.1, warmup=3, total=10, floor=0.0, power=2.0) for s in range(10)]
    assert history.lr == pytest.approx(expected, abs=1e-15)

    assert lr_factor(7, schedule="constant", total_steps=10, warmup_steps=2) == 1.0
    assert lr_factor(0, schedule="constant", total_steps=10, warmup_steps=2) == 0.5
    with pytest.raises(ValueError, match="schedule"):
        TrainConfig(schedule="linear")


def test_checkpoint_files_are_complete_and_rebuild_the_model(tmp_path: Path) -> None:
    train, val = ar1_sequences(16, 30, coef=0.8, seed=1), ar1_sequences(4, 30, coef=0.8, seed=2)
    directory = tmp_path / "models" / "ar1"
    model = AR1(init=0.2)
    trainer = Trainer(
        model,
        quiet(lr=0.05, max_steps=20, val_every=5, batch_size=4, window=10),
        checkpoint_dir=directory,
        data_fingerprint="abc123",
    )
    history = trainer.fit(train, val)

    assert sorted(p.name for p in directory.iterdir()) == [
        "checkpoint.pt",
        "config.json",
        "history.json",
    ]
    config = json.loads((directory / "config.json").read_text())
    assert config["model"] == {"init": 0.2, "jitter": 0.0, "sleep": 0.0}
    assert config["model_class"].endswith("AR1")
    assert config["train"]["max_steps"] == 20 and config["seed"] == 0
    assert config["data_fingerprint"] == "abc123"
    assert (
        config["torch_version"] == torch.__version__
        and config["world_size"] == 1
        and config["date"]
    )
    assert TrainConfig.from_dict(config["train"]) == trainer.config
    saved_history = json.loads((directory / "history.json").read_text())
    assert (
        saved_history == history.to_dict()
        and TrainHistory.from_dict(saved_history).loss == history.loss
    )
    state = torch.load(directory / "checkpoint.pt", weights_only=True)
    assert state["step"] == 20 and state["history"]["stopped"] == "max_steps"
    assert set(state) >= {"model", "best_model", "optimizer", "scheduler", "rng", "best_val_loss"}

    best = load_checkpoint(directory, lambda options: AR1(**options))
    assert isinstance(best, AR1) and not best.training
    assert torch.equal(best.coef, model.coef)  # the trainer restored the best weights too
    assert history.val_loss[history.val_step.index(history.best_step)] == history.best_val_loss
    last = load_checkpoint(
        directory / "checkpoint.pt", lambda options: AR1(**options), which="last"
    )
    assert torch.equal(last.coef, state["model"]["coef"])


def test_a_failed_write_keeps_the_previous_checkpoint(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    train = ar1_sequences(8, 20, coef=0.8)
    trainer = Trainer(AR1(), quiet(max_steps=3, batch_size=4), checkpoint_dir=tmp_path)
    trainer.fit(train)
    before = (tmp_path / "checkpoint.pt").read_bytes()

    def broken_save(obj: object, target: object) -> None:
        Path(target).write_bytes(b"half a checkpoint")  # type: ignore[arg-type]
        raise OSError("disk full")

    monkeypatch.setattr(checkpoint_module.torch, "save", broken_save)
    with pytest.raises(OSError, match="disk full"):
        trainer.save()
    monkeypatch.undo()
    assert (tmp_path / "checkpoint.pt").read_bytes() == before
    assert sorted(p.name for p in tmp_path.iterdir()) == [
        "checkpoint.pt",
        "config.json",
        "history.json",
    ]


def test_resume_continues_exactly(tmp_path: Path) -> None:
    train, val = ar1_sequences(16, 40, coef=0.8, seed=1), ar1_sequences(4, 40, coef=0.8, seed=2)
    config = quiet(
        lr=0.05,
        schedule="cosine",
        warmup_steps=3,
        max_steps=16,
        batch_size=4,
        window=8,
        grad_clip=1.0,
        val_every=3,
        patience=50,
    )

    torch.manual_seed(0)
    straight_model = AR1(jitter=0.3)
    straight = Trainer(straight_model, config).fit(train, val)

    torch.manual_seed(0)
    first = Trainer(AR1(jitter=0.3), config, checkpoint_dir=tmp_path)
    paused = first.fit(train, val, stop_after=8)
    assert paused.stopped == "paused" and first.step == 8
    torch.rand(5)  # whatever the process does in between must not matter

    resumed_model = AR1(jitter=0.3)
    with torch.no_grad():
        resumed_model.coef.fill_(0.7)  # other initial weights: everything must come from the file
    second = Trainer(resumed_model, config, checkpoint_dir=tmp_path)
    resumed = second.fit(train, val, resume=True)

    assert resumed.stopped == "max_steps" and second.step == 16
    for name, value in straight_model.state_dict().items():
        assert torch.equal(value, resumed_model.state_dict()[name]), name
    assert (
        resumed.loss == straight.loss
        and resumed.lr == straight.lr
        and resumed.val_loss == straight.val_loss
    )
    assert resumed.best_step == straight.best_step


def test_resume_refuses_other_data_or_model(tmp_path: Path) -> None:
    train = ar1_sequences(8, 20, coef=0.8)
    Trainer(
        AR1(), quiet(max_steps=2, batch_size=4), checkpoint_dir=tmp_path, data_fingerprint="a"
    ).fit(train)
    with pytest.raises(ValueError, match="data_fingerprint"):
        Trainer(
            AR1(), quiet(max_steps=4, batch_size=4), checkpoint_dir=tmp_path, data_fingerprint="b"
        ).resume()
    with pytest.raises(ValueError, match="config"):
        Trainer(AR1(init=1.0), quiet(max_steps=4, batch_size=4), checkpoint_dir=tmp_path).resume()
    with pytest.warns(UserWarning, match="max_steps"):
        assert (
            Trainer(AR1(), quiet(max_steps=4, batch_size=4), checkpoint_dir=tmp_path).resume() == 2
        )
    fresh = Trainer(AR1(), quiet(max_steps=2, batch_size=4), checkpoint_dir=tmp_path / "empty")
    assert fresh.fit(train, resume=True).step == [1, 2]  # nothing to resume: a fresh start


def test_progress_bar_and_errors(capsys: pytest.CaptureFixture[str]) -> None:
    train = ar1_sequences(8, 20, coef=0.8)
    Trainer(AR1(), TrainConfig(max_steps=5, batch_size=4, log_every=2)).fit(train)
    assert "training" in capsys.readouterr().err

    with pytest.raises(TypeError, match="training_loss"):
        Trainer(nn.Linear(1, 1), quiet())  # type: ignore[arg-type]
    with pytest.raises(ValueError, match="window"):
        Trainer(AR1(), quiet(window=50)).fit(train)

    class Diverging(AR1):
        def training_loss(
            self, batch: Sequences, *, generator: torch.Generator | None = None, **options: object
        ) -> torch.Tensor:
            return self.coef * math.inf

    with pytest.raises(FloatingPointError, match="step 1"):
        Trainer(Diverging(init=1.0), quiet(batch_size=4)).fit(train)


def test_sample_windows_cuts_aligned_windows() -> None:
    data = ar1_sequences(5, 12, coef=0.8)
    data.masks["y"][1, 3] = False
    batch = sample_windows(data, batch_size=3, window=4, generator=torch.Generator().manual_seed(0))
    assert batch.states.shape == (3, 4, 1) and batch.masks["y"].shape == (3, 4)
    for b in range(3):
        # Each window is some contiguous piece of one sequence, the same piece in every field.
        matches = [
            (s, t)
            for s in range(5)
            for t in range(9)
            if torch.equal(data.states[s, t : t + 4], batch.states[b])
        ]
        assert len(matches) == 1
        s, t = matches[0]
        assert torch.equal(data.observations["y"][s, t : t + 4], batch.observations["y"][b])
        assert torch.equal(data.masks["y"][s, t : t + 4], batch.masks["y"][b])
    rows = sample_windows(
        data, batch_size=5, window=None, generator=torch.Generator().manual_seed(1)
    )
    assert sorted(rows.states[:, 0, 0].tolist()) == sorted(
        data.states[:, 0, 0].tolist()
    )  # no repeats
    with pytest.raises(ValueError, match="window"):
        sample_windows(data, batch_size=2, window=13, generator=torch.Generator())


def test_losses() -> None:
    generator = torch.Generator().manual_seed(0)
    mean = torch.randn(4, 3, 2, generator=generator, dtype=DOUBLE, requires_grad=True)
    truth = torch.randn(4, 3, 2, generator=generator, dtype=DOUBLE)
    root = torch.randn(4, 3, 2, 2, generator=generator, dtype=DOUBLE)
    covariance = root @ root.mT + 0.5 * torch.eye(2, dtype=DOUBLE)

    assert mse_loss(mean, truth).item() == pytest.approx(
        ((mean - truth) ** 2).mean().item(), rel=1e-14
    )
    reference = -torch.distributions.MultivariateNormal(mean, covariance).log_prob(truth).mean()
    nll = gaussian_nll_loss(mean, covariance, truth)
    assert nll.item() == pytest.approx(reference.item(), rel=1e-12)
    nll.backward()
    assert mean.grad is not None and torch.isfinite(mean.grad).all()
    with pytest.raises(ValueError, match="positive-definite"):
        gaussian_nll_loss(mean, -covariance, truth)
    with pytest.raises(ValueError, match="covariance: expected shape"):
        gaussian_nll_loss(mean, covariance[..., :1], truth)
    with pytest.raises(ValueError, match="truth"):
        mse_loss(mean, truth[..., :1])


class AR1WithValidationMetric(AR1):
    """AR1 whose validation metric differs from its training loss (a penalty only in training)."""

    def training_loss(self, batch, *, generator=None, **options):
        return super().training_loss(batch, generator=generator) + 10.0 * self.offset.square()

    def validation_loss(self, batch, *, generator=None):
        return super().training_loss(batch, generator=generator)


def test_validation_uses_the_models_metric_at_the_requested_steps():
    train = ar1_sequences(8, 20, coef=0.8, seed=1)
    val = ar1_sequences(4, 20, coef=0.8, seed=2)
    model = AR1WithValidationMetric()
    config = TrainConfig(
        max_steps=12, val_every=100, val_at=(3, 7), batch_size=4, lr=0.05, progress=False
    )
    history = Trainer(model, config).fit(train, val)
    assert history.val_step == [3, 7, 12]  # the requested steps and the end
    with torch.no_grad():  # the best weights are restored: their metric, without the penalty
        expected = AR1.training_loss(model, val)
    assert history.best_val_loss == pytest.approx(float(expected), rel=1e-12)
    penalised = float(expected + 10.0 * model.offset.detach().square())
    assert model.offset.abs() > 0 and history.best_val_loss < penalised
    with pytest.raises(ValueError, match="val_at"):
        TrainConfig(val_at=(0,))
