"""ProtocolConfig's budgets: a step budget alone has no wall-clock cap (a seeded run repeats on
any load); a wall-clock default applies only where no step budget is given."""

from __future__ import annotations

import pytest

from filterkit.cli import build_parser
from filterkit.cli.options import protocol_config
from filterkit.protocol import (
    DEFAULT_PRETRAIN_SECONDS,
    DEFAULT_TRAIN_SECONDS,
    UNBOUNDED_STEPS,
    ProtocolConfig,
    learned_train_config,
)


@pytest.mark.parametrize(
    ("options", "steps", "cap", "pretrain_cap"),
    [
        ({}, UNBOUNDED_STEPS, DEFAULT_TRAIN_SECONDS, DEFAULT_PRETRAIN_SECONDS),
        ({"train_steps": 300}, 300, None, None),
        ({"pretrain_steps": 50}, UNBOUNDED_STEPS, DEFAULT_TRAIN_SECONDS, None),
        ({"train_steps": 300, "train_seconds": 20.0}, 300, 20.0, None),
        ({"train_seconds": 20.0, "pretrain_seconds": 5.0}, UNBOUNDED_STEPS, 20.0, 5.0),
    ],
)
def test_a_step_budget_alone_is_never_cut_by_the_clock(options, steps, cap, pretrain_cap):
    cfg = ProtocolConfig(**options)
    assert (cfg.step_budget, cfg.seconds_cap, cfg.pretrain_seconds_cap) == (
        steps,
        cap,
        pretrain_cap,
    )
    train = learned_train_config("dekf", cfg)
    assert (train.max_steps, train.max_seconds) == (steps, cap)


def test_the_command_line_and_the_library_resolve_the_same_budget():
    parser = build_parser()
    for argv, expected in [
        (
            ["compare", "--task", "linear", "--filters", "dekf", "--train-steps", "40"],
            ProtocolConfig(train_steps=40),
        ),
        (["compare", "--task", "linear", "--filters", "dekf"], ProtocolConfig()),
        (
            ["compare", "--task", "linear", "--filters", "dekf", "--train-seconds", "9"],
            ProtocolConfig(train_seconds=9.0),
        ),
    ]:
        cfg = protocol_config(parser.parse_args(argv))
        assert (cfg.step_budget, cfg.seconds_cap, cfg.pretrain_seconds_cap) == (
            expected.step_budget,
            expected.seconds_cap,
            expected.pretrain_seconds_cap,
        )


@pytest.mark.parametrize(
    ("name", "value", "expected"),
    [
        ("train_steps", 0, "train_steps: expected a positive integer, got 0"),
        ("pretrain_steps", -3, "pretrain_steps: expected a positive integer, got -3"),
        ("train_seconds", 0.0, "train_seconds: expected a finite positive number, got 0.0"),
        ("pretrain_seconds", "30", "pretrain_seconds: expected a finite positive number, got '30'"),
    ],
)
def test_bad_budgets_are_refused_by_name(name, value, expected):
    with pytest.raises(ValueError, match=expected):
        ProtocolConfig(**{name: value})
