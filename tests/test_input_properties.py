"""Property tests over the filters' input validation (issue 13, item 6).

Random batch sizes, lengths, dtypes, NaN placements, masks, actions and initial beliefs for
``Filter(...)(observations, initial=..., actions=..., masks=...)``: a valid call gives the values
of an independent numpy Kalman filter (a masked step is the prediction alone), an invalid one a
ValueError or TypeError whose message starts with the name of a defective argument; any other
exception fails. The KF (shared-covariance and general paths), the EKF (autodiff Jacobians) and
the UKF all see the same inputs: on these linear models all three are the Kalman filter.
"""

from __future__ import annotations

import numpy as np
import pytest
import torch
from hypothesis import event, given, settings
from hypothesis import strategies as st

from filterkit import (
    Filter,
    Gaussian,
    KalmanUpdate,
    LinearMeasurementModel,
    LinearProcessModel,
    MerweScaledSigmaPoints,
    UnscentedUpdate,
)
from filterkit.registry import as_nonlinear

A = np.array([[1.0, 0.1], [0.0, 1.0]])
B_CONTROL = np.array([[0.005], [0.1]])
Q = np.array([[1e-3, 2e-4], [2e-4, 1e-2]])
SENSORS = {  # modality: (H, R), fused in this order
    "a": (np.array([[1.0, 0.0]]), np.array([[0.1]])),
    "b": (np.array([[1.0, 0.0], [0.5, 1.0]]), np.array([[0.2, 0.05], [0.05, 0.3]])),
}
M0, P0 = np.array([0.3, -0.2]), np.array([[0.5, 0.1], [0.1, 0.4]])

# The defects an input can have, and the argument name its error message must start with.
DEFECTS = {
    "obs_wrong_width": "observations[",
    "obs_no_time_axis": "observations[",
    "obs_float32": "observations[",
    "obs_nan_where_present": "observations[",
    "obs_unknown_modality": "observations",
    "mask_wrong_shape": "masks[",
    "mask_not_bool": "masks[",
    "mask_unknown_modality": "masks",
    "actions_missing": "actions",
    "actions_wrong_width": "actions",
    "actions_nan": "actions",
    "initial_wrong_dim": "initial",
    "initial_not_positive_definite": "initial.covariance",
    "initial_wrong_batch": "initial",
}


def build(kind: str) -> Filter:
    """KF, EKF or UKF over the float64 models above."""
    t = torch.as_tensor
    process = LinearProcessModel(t(A), noise_covariance=t(Q), control_matrix=t(B_CONTROL))
    sensors = {
        k: LinearMeasurementModel(t(H), noise_covariance=t(R)) for k, (H, R) in SENSORS.items()
    }
    if kind == "ekf":
        process = as_nonlinear(process)
        sensors = {k: as_nonlinear(s) for k, s in sensors.items()}
    update = UnscentedUpdate(MerweScaledSigmaPoints(2)) if kind == "ukf" else KalmanUpdate()
    return Filter(process, sensors, update=update)


FILTERS = {kind: build(kind) for kind in ("kf", "ekf", "ukf")}


def reference(
    obs: dict[str, np.ndarray], masks: dict[str, np.ndarray], actions: np.ndarray, m0, p0
) -> tuple[np.ndarray, np.ndarray]:
    """float64 numpy Kalman filter, one sequence at a time; a masked step only predicts."""
    batch, steps = actions.shape[:2]
    means, covs = np.zeros((batch, steps, 2)), np.zeros((batch, steps, 2, 2))
    for b in range(batch):
        m, P = m0[b].copy(), p0[b].copy()
        for t in range(steps):
            m = A @ m + B_CONTROL @ actions[b, t]
            P = A @ P @ A.T + Q
            for name, (H, R) in SENSORS.items():
                if name not in obs or not masks[name][b, t]:
                    continue
                K = P @ H.T @ np.linalg.inv(H @ P @ H.T + R)
                m = m + K @ (obs[name][b, t] - H @ m)
                P = (np.eye(2) - K @ H) @ P @ (np.eye(2) - K @ H).T + K @ R @ K.T
            means[b, t], covs[b, t] = m, P
    return means, covs


@st.composite
def calls(draw):
    """(kind, defects, keyword arguments of the call, numpy inputs for the reference)."""
    kind = draw(st.sampled_from(sorted(FILTERS)))
    batch, steps = draw(st.integers(1, 3)), draw(st.integers(1, 4))
    seed = draw(st.integers(0, 2**16))
    names = draw(st.sampled_from([("a",), ("b",), ("a", "b")]))
    # Most examples carry no defect or one (each is checked alone); some carry several.
    defects = set(
        draw(st.lists(st.sampled_from(sorted(DEFECTS)), min_size=1, max_size=2))
        if draw(st.booleans())
        else []
    )
    if "initial_wrong_batch" in defects and batch == 1:
        defects.discard("initial_wrong_batch")  # a batch-1 initial belief broadcasts: valid
    shared_masks = draw(st.booleans())  # the same pattern for every sequence: the shared path
    rng = np.random.default_rng(seed)

    obs_np, masks_np, obs, masks = {}, {}, {}, {}
    for name in names:
        width = SENSORS[name][0].shape[0]
        values = rng.normal(size=(batch, steps, width))
        pattern = rng.random((1 if shared_masks else batch, steps)) < 0.7
        mask = np.broadcast_to(pattern, (batch, steps)).copy()
        values[~mask] = np.nan  # placeholders at masked steps are allowed
        obs_np[name], masks_np[name] = values.copy(), mask
        if "obs_nan_where_present" in defects and mask.any():
            b, t = np.argwhere(mask)[rng.integers(mask.sum())]
            values[b, t, rng.integers(width)] = np.nan
        tensor = torch.as_tensor(values)
        if "obs_wrong_width" in defects:
            tensor = torch.cat([tensor, tensor[..., :1]], dim=-1)
        if "obs_no_time_axis" in defects:
            tensor = tensor[:, 0]
        if "obs_float32" in defects:
            tensor = tensor.float()
        obs[name] = tensor
        mask_tensor = torch.as_tensor(mask)
        if "mask_wrong_shape" in defects:
            mask_tensor = torch.cat([mask_tensor, mask_tensor[:, :1]], dim=1)
        if "mask_not_bool" in defects:
            mask_tensor = mask_tensor.to(torch.int64)
        # Without masks every step is present: leave them out when nothing is masked.
        if not mask.all() or draw(st.booleans()) or defects & {"mask_wrong_shape", "mask_not_bool"}:
            masks[name] = mask_tensor
    if "obs_unknown_modality" in defects:
        obs["c"] = torch.zeros(batch, steps, 1, dtype=torch.float64)
    if "mask_unknown_modality" in defects:
        masks["z"] = torch.ones(batch, steps, dtype=torch.bool)

    actions_np = rng.normal(size=(batch, steps, 1))
    actions = torch.as_tensor(actions_np.copy())
    if "actions_nan" in defects:
        actions[rng.integers(batch), rng.integers(steps), 0] = float("nan")
    if "actions_wrong_width" in defects:
        actions = torch.cat([actions, actions], dim=-1)
    if "actions_missing" in defects:
        actions = None

    m0 = M0 + 0.1 * rng.normal(size=(batch, 2))
    p0 = np.broadcast_to(P0, (batch, 2, 2)).copy()
    mean, cov = torch.as_tensor(m0), torch.as_tensor(p0)
    if "initial_wrong_dim" in defects:
        mean, cov = torch.zeros(batch, 3, dtype=torch.float64), torch.eye(3, dtype=torch.float64)
    if "initial_not_positive_definite" in defects:
        cov = cov.clone()
        cov[:, 1, 1] = -0.1
    if "initial_wrong_batch" in defects:
        mean, cov = torch.cat([mean, mean[:1]]), torch.cat([cov, cov[:1]])
    call = {"initial": Gaussian(mean, cov), "actions": actions}
    if masks:
        call["masks"] = masks
    return kind, defects, obs, call, (obs_np, masks_np, actions_np, m0, p0)


@pytest.fixture(autouse=True, scope="module")
def _one_thread():
    """Tiny matrices: one thread is faster on a shared machine."""
    threads = torch.get_num_threads()
    torch.set_num_threads(1)
    yield
    torch.set_num_threads(threads)


@settings(max_examples=150, deadline=None, derandomize=True)
@given(calls())
def test_a_call_gives_the_kalman_filter_or_a_clear_error(case):
    kind, defects, obs, call, numpy_inputs = case
    try:
        with torch.no_grad():
            result = FILTERS[kind](obs, **call)
    except (ValueError, TypeError) as error:
        message = str(error)
        assert defects, f"{kind}: a valid call was refused: {message}"
        starts = {DEFECTS[d] for d in defects}
        assert any(message.startswith(s) for s in starts), (
            f"{kind}: defects {sorted(defects)}, but the error does not name their argument: {message}"
        )
        assert "expected" in message and "got" in message, message
        event(f"refused: {message.split(':')[0]}")
        return
    assert not defects, f"{kind}: defects {sorted(defects)} were accepted"
    means, covs = reference(*numpy_inputs)
    np.testing.assert_allclose(result.means.numpy(), means, rtol=0, atol=1e-10)
    np.testing.assert_allclose(result.covariances.numpy(), covs, rtol=0, atol=1e-10)
    # Directly as well: where every modality is masked (or absent), the step is the prediction.
    obs_np, masks_np, actions_np, m0, p0 = numpy_inputs
    present = np.zeros(actions_np.shape[:2], dtype=bool)
    for name in obs_np:
        present |= masks_np[name]
    means_t, covs_t = result.means.numpy(), result.covariances.numpy()
    for b, t in np.argwhere(~present):
        m, P = (m0[b], p0[b]) if t == 0 else (means_t[b, t - 1], covs_t[b, t - 1])
        np.testing.assert_allclose(means_t[b, t], A @ m + B_CONTROL @ actions_np[b, t], atol=1e-12)
        np.testing.assert_allclose(covs_t[b, t], A @ P @ A.T + Q, atol=1e-12)
    event("valid, some step only predicted" if (~present).any() else "valid")
