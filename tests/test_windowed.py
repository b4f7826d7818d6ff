"""Windowed beliefs in the one Filter: a windowed process model predicts from the N last
posteriors, the update replaces the newest ensemble, and the window moves on by one step."""

from __future__ import annotations

import torch

from filterkit import (
    EnsembleKalmanUpdate,
    Filter,
    LinearMeasurementModel,
    ProcessModel,
    WindowedEnsemble,
    WindowedPrediction,
)


class WindowAverage(ProcessModel):
    """x_{t+1} = a * mean of the window + b * action (a deterministic windowed model)."""

    def __init__(self) -> None:
        super().__init__(state_dim=2, action_dim=1)

    def predict(self, window, action):
        return 0.9 * window.mean(dim=1) + 0.1 * action.unsqueeze(1)

    def forward(self, state, action=None):
        return state

    def noise_covariance(self, state, action=None):
        return torch.zeros(1, 2, 2, dtype=state.dtype)


def test_window_moves_on_and_keeps_its_history():
    g = torch.Generator().manual_seed(0)
    window = torch.randn(3, 4, 5, 2, generator=g)
    belief = WindowedEnsemble.from_window(window)
    assert belief.length == 4 and torch.equal(belief.window, window)
    new = torch.randn(3, 5, 2, generator=g)
    pushed = belief.push(new)
    torch.testing.assert_close(pushed.window, torch.cat([window[:, 1:], new[:, None]], dim=1))
    updated = pushed.after_update(WindowedEnsemble(new + 1, pushed.history).latest())
    torch.testing.assert_close(updated.window[:, :-1], pushed.window[:, :-1])
    torch.testing.assert_close(updated.members, new + 1)
    mask = torch.tensor([True, False, True])
    mixed = updated.where(mask, belief)
    torch.testing.assert_close(mixed.window[1], belief.window[1])
    torch.testing.assert_close(mixed.window[0], updated.window[0])
    assert WindowedEnsemble.repeat(new, 3).window.shape == (3, 3, 5, 2)


def test_filter_with_a_windowed_prediction_matches_a_hand_written_loop():
    g = torch.Generator().manual_seed(1)
    eye = torch.eye(2, dtype=torch.float64)
    process = WindowAverage().double()
    sensor = LinearMeasurementModel(eye[:1], noise_covariance=0.2 * eye[:1, :1])
    flt = Filter(
        process,
        sensor,
        update=EnsembleKalmanUpdate(ensemble_size=6),
        prediction=WindowedPrediction(),
    )
    start = torch.randn(2, 3, 6, 2, generator=g, dtype=torch.float64)
    y = torch.randn(2, 5, 1, generator=g, dtype=torch.float64)
    actions = torch.randn(2, 5, 1, generator=g, dtype=torch.float64)
    masks = {"y": torch.rand(2, 5, generator=g) > 0.3}
    out = flt(
        {"y": y},
        initial=WindowedEnsemble.from_window(start),
        actions=actions,
        masks=masks,
        generator=torch.Generator().manual_seed(7),
        keep_samples=True,
    )
    # The same recursion by hand: predict from the window, EnKF-update the newest, push.
    draws = torch.Generator().manual_seed(7)
    window = start
    for t in range(5):
        prior = process.predict(window, actions[:, t])
        upd = flt.update(
            WindowedEnsemble(prior, window[:, 1:]).latest(),
            {"y": y[:, t]},
            {"y": masks["y"][:, t]},
            dict(flt.sensors),
            generator=draws,
        )
        window = torch.cat([window[:, 1:], upd.belief.members[:, None]], dim=1)
        torch.testing.assert_close(out.members[:, t], window[:, -1], rtol=1e-12, atol=1e-12)
