"""The simulated soft arm: model dimensions, determinism, physics at rest, rendering, drift, files."""

from __future__ import annotations

import importlib.util

import numpy as np
import pytest

# Not importorskip: importing mujoco here, before filterkit.apps.softrobot picks MUJOCO_GL, would fix
# its OpenGL backend to the default (GLFW, which needs a display).
if importlib.util.find_spec("mujoco") is None:
    pytest.skip("mujoco is not installed (pip install mujoco==3.14.0)", allow_module_level=True)

from filterkit.apps.softrobot import (  # noqa: E402
    STATE_NAMES,
    ArmConfig,
    NoiseConfig,
    SoftArmSimulator,
    action_names,
    default_dataset,
    generate,
    gl_backend_info,
    imu_names,
    main_generate,
    quaternion_xyzw,
    rendering_available,
)
from filterkit.data import load_dataset  # noqa: E402

needs_rendering = pytest.mark.skipif(
    not rendering_available(),
    reason=f"no offscreen OpenGL for MuJoCo: {gl_backend_info().describe()}",
)

SIZE = 32
WALL_DEPTH = 1.6  # camera at y = -1.0 looking along +y, wall plane at y = +0.6


@pytest.fixture(scope="module")
def physics() -> SoftArmSimulator:
    """No camera, no noise: the arm's physics alone."""
    return SoftArmSimulator(render=False, noise=NoiseConfig.none())


@pytest.fixture(scope="module")
def camera():
    if not rendering_available():
        pytest.skip(f"no offscreen OpenGL for MuJoCo: {gl_backend_info().describe()}")
    simulator = SoftArmSimulator(image_size=SIZE, noise=NoiseConfig.none())
    simulator.reset(simulator.sample_pressures(np.random.default_rng(5)))
    yield simulator
    simulator.close()


def test_model_dimensions(physics):
    model = physics.model
    assert model.nu == 40 and model.na == 40  # one pressure state per actuator
    assert model.nsensordata == 30
    assert physics.config.timestep == pytest.approx(1 / 600)
    assert len(action_names()) == 40 and len(set(action_names())) == 40
    assert len(imu_names()) == 30 and imu_names()[:6] == (
        "imu0_ax",
        "imu0_ay",
        "imu0_az",
        "imu0_gx",
        "imu0_gy",
        "imu0_gz",
    )
    assert STATE_NAMES == ("x", "y", "z", "qx", "qy", "qz", "qw")


def test_quaternion_convention():
    np.testing.assert_allclose(quaternion_xyzw(np.eye(3)), [0, 0, 0, 1])
    # 270 degrees about z is -90 degrees: MuJoCo's w < 0 is flipped to keep w >= 0.
    angle = np.radians(270)
    rotation = np.array(
        [[np.cos(angle), -np.sin(angle), 0], [np.sin(angle), np.cos(angle), 0], [0, 0, 1]]
    )
    q = quaternion_xyzw(rotation)
    assert q[3] >= 0
    np.testing.assert_allclose(q, [0, 0, -np.sqrt(0.5), np.sqrt(0.5)], atol=1e-12)


def test_rest_reads_gravity_and_settles(physics):
    rng = np.random.default_rng(0)
    physics.reset(physics.sample_pressures(rng))
    assert physics.is_at_rest()
    trial = physics.run_trial(rng, 90)
    imu = trial.imu.reshape(90, 5, 6)
    # Frame 0 is at rest: specific force of magnitude g in every IMU, no rotation.
    np.testing.assert_allclose(np.linalg.norm(imu[0, :, :3], axis=-1), 9.81, atol=0.01)
    np.testing.assert_allclose(imu[0, :, 3:], 0.0, atol=2e-3)  # well below the gyro noise (5e-3)
    # The arm does move, and comes to rest again within the 3 s trial.
    assert np.linalg.norm(trial.state[-1, :3] - trial.state[0, :3]) > 0.005
    assert np.abs(imu[:, :, 3:]).max() > 0.05
    assert trial.final_joint_speed < 0.02 and trial.final_tip_speed < 0.02
    assert physics.is_at_rest()  # after the unrecorded settling
    # Pose: unit quaternions with qw >= 0; the first action is the previous pressures.
    np.testing.assert_allclose(np.linalg.norm(trial.state[:, 3:], axis=1), 1.0, atol=1e-9)
    assert (trial.state[:, 6] >= 0).all()
    np.testing.assert_array_equal(trial.action[1:], np.broadcast_to(trial.action[1], (89, 40)))
    assert not np.array_equal(trial.action[0], trial.action[1])


def test_imu_noise_and_bias_at_rest():
    noise = NoiseConfig()
    with SoftArmSimulator(render=False, noise=noise) as simulator:
        rng = np.random.default_rng(1)
        simulator.reset(simulator.sample_pressures(rng))
        clean = simulator.imu_clean()
        trial = simulator.run_trial(rng, 4)
    bias_std, noise_std = noise.imu_std(5)
    error = trial.imu[0] - clean
    total = np.sqrt(bias_std**2 + noise_std**2)
    assert (np.abs(error) < 5 * total).all() and np.abs(error).max() > 0
    np.testing.assert_allclose(
        np.linalg.norm(trial.imu[0].reshape(5, 6)[:, :3], axis=1),
        9.81,
        atol=5 * np.sqrt(3) * total[0],
    )
    assert trial.imu.dtype == np.float32


@needs_rendering
def test_same_seed_same_arrays():
    def run(seed):
        with SoftArmSimulator(image_size=16) as simulator:
            rng = np.random.default_rng(seed)
            simulator.reset(simulator.sample_pressures(rng))
            return [simulator.run_trial(rng, 6) for _ in range(2)]

    first, second, other = run(3), run(3), run(4)
    for a, b in zip(first, second):
        for key in ("state", "action", "imu", "rgb", "depth"):
            np.testing.assert_array_equal(getattr(a, key), getattr(b, key), err_msg=key)
    assert not np.array_equal(first[0].action, other[0].action)


@needs_rendering
def test_render_shapes_dtypes_ranges(camera):
    rgb, depth = camera.render()
    assert rgb.shape == (SIZE, SIZE, 3) and rgb.dtype == np.uint8
    assert depth.shape == (SIZE, SIZE) and depth.dtype == np.float32
    assert rgb.std() > 10
    near, far = camera.renderer.near, camera.renderer.far
    assert (depth >= near).all() and (depth <= far).all()
    arm = depth < WALL_DEPTH - 0.1
    assert 0.02 < arm.mean() < 0.5  # the arm fills part of the view, the wall the rest
    assert (depth[arm] > 0.5).all()
    np.testing.assert_allclose(depth[~arm], WALL_DEPTH, atol=0.01)


@needs_rendering
def test_background_blend_changes_only_background(camera):
    rgb0, depth = camera.render()
    try:
        camera.set_background(1.0, seed=7)
        rgb1, depth1 = camera.render()
        camera.set_background(0.5, seed=7)
        rgb_half, _ = camera.render()
    finally:
        camera.set_background(0.0)
    np.testing.assert_array_equal(depth, depth1)
    arm = depth < WALL_DEPTH - 0.1
    change = np.abs(rgb1.astype(int) - rgb0.astype(int)).mean(axis=-1)
    assert change[~arm].mean() > 20
    assert change[arm].mean() < 2
    half = np.abs(rgb_half.astype(int) - rgb0.astype(int)).mean(axis=-1)
    assert 0.25 * change[~arm].mean() < half[~arm].mean() < 0.75 * change[~arm].mean()
    np.testing.assert_array_equal(camera.render()[0], rgb0)  # back to the default wall


@needs_rendering
def test_generate_writes_a_loadable_dataset(tmp_path):
    path = generate(
        3, 16, 11, tmp_path / "arm.h5", steps_per_trial=8, trials_per_chain=2, progress=False
    )
    dataset = load_dataset(path)
    meta = dataset.metadata
    assert meta.rate_hz == 30.0 and meta.state_names == STATE_NAMES
    assert meta.action_names == action_names() and meta.modalities["imu"].names == imu_names()
    assert sorted(meta.modalities) == ["depth", "imu", "rgb"]
    assert len(dataset.records) == 3
    record = dataset.records[0]
    assert record.state.shape == (8, 7) and record.action.shape == (8, 40)
    assert record.obs["imu"].shape == (8, 30) and record.obs["imu"].dtype == np.float32
    assert record.obs["rgb"].shape == (8, 16, 16, 3) and record.obs["rgb"].dtype == np.uint8
    assert record.obs["depth"].shape == (8, 16, 16) and record.obs["depth"].dtype == np.float32
    # The first trials do not depend on how many follow.
    again = load_dataset(
        generate(
            2, 16, 11, tmp_path / "two.h5", steps_per_trial=8, trials_per_chain=2, progress=False
        )
    )
    for a, b in zip(dataset.records, again.records):
        np.testing.assert_array_equal(a.obs["rgb"], b.obs["rgb"])
        np.testing.assert_array_equal(a.state, b.state)


def test_cli_without_images(tmp_path, capsys):
    out = tmp_path / "imu.h5"
    argv = [
        "--trials",
        "2",
        "--steps",
        "5",
        "--seed",
        "2",
        "--out",
        str(out),
        "--no-images",
        "--quiet",
    ]
    assert main_generate(argv) == 0
    assert "frames/s" in capsys.readouterr().out
    dataset = load_dataset(out)
    assert sorted(dataset.metadata.modalities) == ["imu"] and dataset.records[0].state.shape == (
        5,
        7,
    )
    assert main_generate(argv) == 2  # exists, no --overwrite
    assert "exists" in capsys.readouterr().err


def test_arguments_are_checked(tmp_path):
    with pytest.raises(ValueError, match="background_blend"):
        generate(1, 16, 0, tmp_path / "x.h5", background_blend=1.5, images=False, progress=False)
    with pytest.raises(ValueError, match="preset"):
        generate(1, 16, 0, tmp_path / "x.h5", preset="gpu", images=False, progress=False)
    with pytest.raises(ValueError, match="pressures"):
        SoftArmSimulator(render=False).command(np.full(40, ArmConfig().max_pressure + 1))


@needs_rendering
def test_default_dataset_is_cached(tmp_path):
    path = default_dataset(tmp_path, trials=2, size=16, steps_per_trial=5, progress=False)
    stamp = path.stat().st_mtime_ns
    assert default_dataset(tmp_path, trials=2, size=16, steps_per_trial=5, progress=False) == path
    assert path.stat().st_mtime_ns == stamp
    assert (
        default_dataset(tmp_path, trials=2, size=16, steps_per_trial=5, seed=1, progress=False)
        != path
    )
    assert len(load_dataset(path).records) == 2


@pytest.mark.slow
@needs_rendering
def test_workers_do_not_change_the_file(tmp_path):
    options = dict(steps_per_trial=6, trials_per_chain=2, progress=False)
    serial = load_dataset(generate(4, 16, 5, tmp_path / "serial.h5", **options))
    parallel = load_dataset(generate(4, 16, 5, tmp_path / "parallel.h5", workers=2, **options))
    for a, b in zip(serial.records, parallel.records, strict=True):
        np.testing.assert_array_equal(a.state, b.state)
        for name in ("imu", "rgb", "depth"):
            np.testing.assert_array_equal(a.obs[name], b.obs[name])
