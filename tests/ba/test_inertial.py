"""VI-BA: with IMU factors the metric scale and the velocities are recovered from mono edges."""

from __future__ import annotations

import jax
import jax.numpy as jnp
import jaxlie
import numpy as np

from bamf_jax.ba import BAConfig, BAState, Factors, ImuFactors, solve, status_names
from bamf_jax.imu import Preintegrated
from . import scene

G = jnp.array([0.0, 0.0, -9.81])


def exact_preintegration(T_i, v_i, T_j, v_j, dt):
    """Noise-free deltas consistent with the two states (zero bias): Forster eq. 33 inverted."""
    R_i = T_i.rotation()
    z3 = jnp.zeros((3, 3))
    cov = jnp.diag(jnp.asarray([1e-4] * 9 + [1e-2] * 6))
    return Preintegrated(
        dR=R_i.inverse() @ T_j.rotation(),
        dv=R_i.inverse() @ (v_j - v_i - G * dt),
        dp=R_i.inverse() @ (T_j.translation() - T_i.translation() - v_i * dt - 0.5 * G * dt * dt),
        dt=jnp.asarray(dt), cov=cov, cov_nav=cov[:9, :9],
        J_R_bg=z3, J_v_ba=z3, J_v_bg=z3, J_p_ba=z3, J_p_bg=z3,
        bias_hat=jnp.zeros(6), num_samples=jnp.asarray(10, jnp.int32),
    )


def test_imu_factors_recover_scale_and_velocity():
    n, c, s_true, dt = 3, 3, 2.0, 0.5
    rig = scene.make_rig(c)
    T = scene.poses(n, seed=3)
    d = scene.true_disps(rig, T, c)
    v = jnp.asarray(np.random.default_rng(0).uniform(-1, 1, (n, 3)), jnp.float32)
    pims = [exact_preintegration(jaxlie.SE3(T.wxyz_xyz[k]), v[k], jaxlie.SE3(T.wxyz_xyz[k + 1]), v[k + 1], dt)
            for k in range(n - 1)]
    pim = jax.tree.map(lambda *x: jnp.stack(x), *pims)
    imu = ImuFactors.create(jnp.arange(n - 1), jnp.arange(1, n), pim)
    f = scene.edges_for(rig, T, d, scene.default_pairs(n, c, stereo=False))  # mono only: scale-free
    # visual frame: positions / s, inverse ranges · s; scale free, velocities unknown (zero)
    t_vis = T.translation() / s_true
    T_vis = jax.vmap(jaxlie.SE3.from_rotation_and_translation)(T.rotation(), t_vis)
    cfg = BAConfig(iters=10, inertial=True, lm=1e-4, ep=1e-6, weight_scale=1.0)
    fac = Factors(reproj=f, imu=imu)
    # (a) inertial-only step (poses and depths from vision held, scale and velocities free)
    st = BAState.create(T_vis, d * s_true, pose_fixed=jnp.ones(n, bool), disp_fixed=jnp.ones(n, bool),
                        scale=1.0, scale_fixed=False)
    out, stats = solve(rig, st, fac, cfg)
    assert int(stats.status) == 0, status_names(stats.status)
    assert abs(float(out.scale) - s_true) < 1e-3, float(out.scale)
    np.testing.assert_allclose(np.asarray(out.v), np.asarray(v), atol=1e-3)
    # (b) full VI-BA with the scale fixed (with free poses, scale and map scale are one gauge
    # direction): the visual map, initialised at the wrong scale and perturbed, becomes metric.
    st = BAState.create(T_vis, d * s_true, pose_fixed=jnp.array([True, False, False]))
    st = st.replace(T_w_b=jax.vmap(jaxlie.SE3.from_rotation_and_translation)(
        T.rotation(), T.translation()[0:1] + (T.translation() - T.translation()[0:1]) / s_true))
    st0 = scene.perturb(st, seed=4, rot=0.01, trans=0.02, disp=0.05)
    out, stats = solve(rig, st0, fac, cfg)
    assert int(stats.status) == 0, status_names(stats.status)
    np.testing.assert_allclose(np.asarray(out.T_w_b.translation()), np.asarray(T.translation()), atol=1e-3)
    np.testing.assert_allclose(np.asarray(out.v), np.asarray(v), atol=1e-3)


def test_inertial_pcg_step_equals_dense_normal_equations():
    """Block-Jacobi PCG with pose + velocity + bias blocks (and the scale slot padded into a
    block of its own) takes the dense normal equations' step, scale free or fixed."""
    from bamf_jax.ba import gn_step

    with jax.enable_x64(True):
        n, c, dt = 4, 2, 0.5
        rig = scene.make_rig(c)
        T = scene.poses(n, seed=5)
        d = scene.true_disps(rig, T, c)
        v = jnp.asarray(np.random.default_rng(1).uniform(-1, 1, (n, 3)))
        pims = [exact_preintegration(jaxlie.SE3(T.wxyz_xyz[k]), v[k], jaxlie.SE3(T.wxyz_xyz[k + 1]), v[k + 1], dt)
                for k in range(n - 1)]
        pim = jax.tree.map(lambda *x: jnp.stack(x), *pims)
        fac = Factors(reproj=scene.edges_for(rig, T, d, scene.default_pairs(n, c)), imu=ImuFactors.create(
            jnp.arange(n - 1), jnp.arange(1, n), pim))
        cast = lambda x: x.astype(jnp.float64) if jnp.issubdtype(x.dtype, jnp.floating) else x  # noqa: E731
        rig, fac = jax.tree.map(cast, (rig, fac))
        for scale_fixed in (True, False):
            st = BAState.create(T, d, v=v + 0.1, bias=jnp.full((n, 6), 0.01), pose_fixed=jnp.arange(n) == 0,
                                scale=1.1, scale_fixed=scale_fixed)
            st = jax.tree.map(cast, scene.perturb(st, seed=6, rot=0.01, trans=0.02, disp=0.05))
            base = dict(iters=1, inertial=True, lm=1e-3, ep=1e-3, weight_scale=1.0)
            s_d, _ = gn_step(rig, st, fac, BAConfig(**base), dense=True)
            s_p, _ = gn_step(rig, st, fac, BAConfig(**base, linear_solver="pcg", cg_iters=400, cg_tol=1e-13))

            def flat(s):
                return np.concatenate([np.asarray(s.T_w_b.wxyz_xyz).ravel(), np.asarray(s.v).ravel(),
                                       np.asarray(s.bias).ravel(), np.asarray(s.disps).ravel(), [float(s.scale)]])

            step_d, step_p = flat(s_d) - flat(st), flat(s_p) - flat(st)
            assert np.linalg.norm(step_d) > 1e-3
            assert np.linalg.norm(step_p - step_d) <= 1e-6 * np.linalg.norm(step_d), scale_fixed
