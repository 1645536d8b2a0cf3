"""The jitted kernels the frontend calls (everything else in ``slam`` is host bookkeeping).

Each kernel is compiled once per static configuration (rig size, window capacity, edge
capacity, grid size, IMU capacity); indices, masks and values are traced, so moving the
window never recompiles.
"""

from __future__ import annotations

import functools

import jax
import jax.numpy as jnp
import jaxlie

from bamf_jax.geometry import Rig, reproject, reproject_inverse_range
from bamf_jax.imu import ImuNoise, Preintegrated, bias_corrected, preintegrate


@jax.jit
def reproject_edges(rig: Rig, T_w_b: jaxlie.SE3, disps, ii, jj, ca, cb):
    """Current reprojection of every edge's source grid -> (coords (E, h, w, 2), valid (E, h, w)).

    ``rig`` at the feature-grid resolution, ``T_w_b`` (N,), ``disps`` (N, C, h, w), edges (E,).
    """
    grid = rig.camera(0).pixel_grid()

    def one(i, j, a, b):
        return reproject(
            rig.camera(a), rig.camera(b), jaxlie.SE3(T_w_b.wxyz_xyz[i]), jaxlie.SE3(T_w_b.wxyz_xyz[j]),
            rig.extrinsic(a), rig.extrinsic(b), disps[i, a], grid,
        )

    return jax.vmap(one)(ii, jj, ca, cb)


@functools.partial(jax.jit, static_argnames=("rule",))
def preintegrate_intervals(ts, gyro, accel, mask, t0, t1, bias_hat, noise: ImuNoise, rule: str = "midpoint") -> Preintegrated:
    """``preintegrate`` vmapped over K intervals (arrays with a leading K axis).

    Midpoint rule (as ORB-SLAM3 and our IMU initialisation): with the left rule (GTSAM's) the
    IMU factors disagreed with exact motion at Hilti exp06's turn rates (up to 264°/s, 1.3° per
    200 Hz sample); noise-free oracle VIO, 4 cameras, 20 s: 7.3 mm → 3.1 mm ATE."""
    return jax.vmap(lambda a, b, c, d, e, f, g: preintegrate(a, b, c, d, e, f, g, noise, rule=rule))(
        ts, gyro, accel, mask, t0, t1, bias_hat
    )


@jax.jit
def imu_predict(pim: Preintegrated, T_w_bi: jaxlie.SE3, v_i, bias_i, gravity_w, scale):
    """Forster et al. 2017 eq. 33–35 with the first-order bias correction: the state at j.

    Positions are in the (possibly up-to-scale) visual frame, ``p_metric = scale · p``.
    """
    dR, dv, dp = bias_corrected(pim, bias_i)
    R_i = T_w_bi.rotation()
    p_i = T_w_bi.translation() * scale
    dt = pim.dt
    R_j = R_i @ dR
    v_j = v_i + gravity_w * dt + R_i @ dv
    p_j = p_i + v_i * dt + 0.5 * gravity_w * dt * dt + R_i @ dp
    return jaxlie.SE3.from_rotation_and_translation(R_j, p_j / scale), v_j


@jax.jit
def imu_rotate(pim: Preintegrated, T_w_bi: jaxlie.SE3, bias_i) -> jaxlie.SO3:
    """The gyroscope-only part of ``imu_predict``: R_w_bj = R_w_bi ΔR_ij(b_g)."""
    dR, _, _ = bias_corrected(pim, bias_i)
    return T_w_bi.rotation() @ dR


@jax.jit
def warp_disps(rig: Rig, T_w_src: jaxlie.SE3, T_w_dst: jaxlie.SE3, disps_src, mask_src):
    """Forward-warp a keyframe's inverse-range maps into another keyframe -> (C, h, w).

    Every source cell of every depth camera a (where ``mask_src`` (C, h, w) is set) is moved as
    a homogeneous point ``[f, d]`` into each depth camera b of the destination keyframe and
    splatted to the nearest cell; the largest inverse range per cell wins (the nearest surface,
    a z-buffer). Cells nothing lands on are 0. Cross-camera splats let a side camera inherit
    what the front camera saw a turn earlier. Used to initialise a new keyframe's depth maps
    from the previous keyframe's instead of from a constant.
    """
    C, h, w = disps_src.shape
    grid = rig.camera(0).pixel_grid()
    out = [jnp.zeros(h * w + 1, disps_src.dtype) for _ in range(C)]
    for a in range(C):
        d = disps_src[a]
        for b in range(C):
            uv, ok, inv_range = reproject_inverse_range(rig.camera(a), rig.camera(b), T_w_src, T_w_dst, rig.extrinsic(a),
                                                        rig.extrinsic(b), d, grid)
            u, v = jnp.round(uv[..., 0]).astype(jnp.int32), jnp.round(uv[..., 1]).astype(jnp.int32)
            ok = ok & mask_src[a] & (d > 0) & (u >= 0) & (u < w) & (v >= 0) & (v < h)
            idx = jnp.where(ok, v * w + u, h * w)  # the last entry collects the rejects
            out[b] = out[b].at[idx.reshape(-1)].max(jnp.where(ok, inv_range, 0.0).reshape(-1))
    return jnp.stack([o[: h * w].reshape(h, w) for o in out])
