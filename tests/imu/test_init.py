"""Inertial initialization on closed-form synthetic sequences (float32, one compiled shape)."""

from __future__ import annotations

import jax
import jax.numpy as jnp
import jaxlie
import numpy as np
import pytest

from bamf_jax.imu import ImuNoise, InitConfig, InitStatus, initialize_inertial, slice_intervals, static_gravity_and_accel_bias

from ._synth import Trajectory, imu_stream, vision_poses

NOISE = ImuNoise(1.6968e-4, 2.0e-3, 1.9393e-5, 3.0e-3)  # EuRoC densities
BIAS = np.array([0.05, -0.03, 0.08, 0.01, -0.02, 0.015])  # [b_a, b_g]
K, CAPACITY, WRONG_SCALE = 20, 64, 0.6
_init = jax.jit(initialize_inertial)
_init_cfg = jax.jit(initialize_inertial, static_argnames=("config",))


def _sequence(static_s, seed, amp=1.5, rot_amp=1.0, vision_scale=WRONG_SCALE):
    rng = np.random.default_rng(seed)
    tr = Trajectory(static_s=static_s, amp=amp, rot_amp=rot_amp)
    ts, g, a = imu_stream(tr, 5.5, bias=BIAS, noise=NOISE, rng=rng)
    kf = (np.arange(K) * 250_000_000 + 100_000_000).astype(np.int64)  # 4 Hz keyframes, off-sample
    iv = slice_intervals(ts, g, a, kf, CAPACITY)
    R_v, p_v, R_vw = vision_poses(tr, kf, vision_scale, rot_noise=1e-3, pos_noise=3e-3, rng=rng)
    T = jaxlie.SE3.from_rotation_and_translation(
        jaxlie.SO3.from_matrix(jnp.asarray(R_v, jnp.float32)), jnp.asarray(p_v, jnp.float32)
    )
    iv = jax.tree.map(lambda x: jnp.asarray(x, jnp.float32) if x.dtype == np.float64 else jnp.asarray(x), iv)
    return T, iv, R_vw


def _gravity_error_deg(out, R_vw):
    up_true = R_vw @ np.array([0.0, 0.0, 1.0])  # world up seen in the vision frame
    up_est = np.asarray(out.R_w_g.inverse() @ jnp.array([0.0, 0.0, 1.0]))
    return np.degrees(np.arccos(np.clip(up_true @ up_est, -1.0, 1.0)))


@pytest.mark.parametrize("static_s", [0.0, 1.0], ids=["moving_start", "static_start"])
def test_recovers_scale_gravity_gyro_bias(static_s):
    T, iv, R_vw = _sequence(static_s, seed=0)
    out = _init(T, iv, NOISE)
    assert int(out.status) == InitStatus.OK
    assert bool(out.static_start) == (static_s > 0)
    assert abs(float(out.scale) * WRONG_SCALE - 1.0) < 0.01
    assert _gravity_error_deg(out, R_vw) < 0.5
    assert np.linalg.norm(np.asarray(out.bias[3:]) - BIAS[3:]) < 0.1 * np.linalg.norm(BIAS[3:])
    # hand-over: metric poses in the z-up world, gravity (0, 0, -9.81)
    np.testing.assert_allclose(np.asarray(out.gravity_w), [0, 0, -9.81], rtol=1e-6)
    assert out.T_w_b.wxyz_xyz.shape == (K, 7) and out.velocities.shape == (K, 3)
    assert all(bool(jnp.all(jnp.isfinite(x))) for x in jax.tree.leaves(out))


def test_no_motion_is_a_status():
    """Static the whole time: the scale is unobservable -> NO_MOTION (no garbage scale)."""
    T, iv, _ = _sequence(static_s=100.0, seed=1)
    out = _init(T, iv, NOISE)
    assert int(out.status) == InitStatus.NO_MOTION
    assert bool(out.static_start)


@pytest.mark.parametrize("static_s", [1.0, 100.0], ids=["static_start", "static_throughout"])
def test_known_scale_initialises_without_motion(static_s):
    """Metric (stereo) vision: the scale stays 1 and gravity comes from the static accelerometer
    mean, so a rig that stands still the whole window still initialises (where the monocular
    problem is NO_MOTION, test above)."""
    T, iv, R_vw = _sequence(static_s, seed=1, vision_scale=1.0)
    out = _init_cfg(T, iv, NOISE, config=InitConfig(known_scale=True))
    assert int(out.status) == InitStatus.OK
    assert float(out.scale) == 1.0 and float(out.scale_sigma) == 0.0
    assert bool(out.static_start)
    assert _gravity_error_deg(out, R_vw) < 0.5
    assert np.linalg.norm(np.asarray(out.bias[3:]) - BIAS[3:]) < 0.1 * np.linalg.norm(BIAS[3:])
    if static_s > 10:
        assert float(np.max(np.linalg.norm(np.asarray(out.velocities), axis=1))) < 0.05


def test_too_few_keyframes_is_a_status():
    """Only 3 valid intervals (others masked by the host slicer): TOO_FEW_KEYFRAMES."""
    T, iv, _ = _sequence(static_s=0.0, seed=2)
    iv = iv.replace(valid=jnp.arange(K - 1) < 3)
    out = _init(T, iv, NOISE)
    assert int(out.status) == InitStatus.TOO_FEW_KEYFRAMES


def test_static_least_squares_observability():
    """Only b_a along gravity is observed from one static orientation; the rest stays at the prior."""
    up = np.array([0.3, -0.2, 0.93])
    up /= np.linalg.norm(up)
    ba_true = np.array([0.05, -0.04, 0.1])
    a_mean = 9.81 * up + ba_true
    u, ba = static_gravity_and_accel_bias(jnp.asarray(a_mean), 2.0, NOISE, jnp.zeros(3), 0.1, 9.81)
    u, ba = np.asarray(u), np.asarray(ba)
    along = ba_true @ up
    # with a tight static mean, b_a ≈ (b_a·u) u: its gravity component is recovered ...
    np.testing.assert_allclose(ba @ u, along, rtol=2e-3)
    # ... the orthogonal part is not (it is absorbed as a tilt of the gravity direction)
    assert np.linalg.norm(ba - (ba @ u) * u) < 1e-6
    np.testing.assert_allclose(np.linalg.norm(a_mean - ba), 9.81, rtol=1e-4)
