"""Dense reprojection between (keyframe, camera) pairs, with Jacobians (BAMF-SLAM eq. 1).

The paper writes p̂_ij = Π(T_ij Π⁻¹(p_i, d_i)) with T_ij = T_CB T_j⁻¹ T_i T_CB⁻¹ for mono
edges and the extrinsic T_CiCj for cross-camera edges. Here both are one formula,

    T_cj_ci = T_cj_b · T_w_bj⁻¹ · T_w_bi · T_ci_b⁻¹,

which reduces to the extrinsic ``T_cj_b T_ci_b⁻¹`` when the two keyframes are the same.

Points are homogeneous: a pixel with unit bearing ``f`` and inverse range ``d = 1/|p|`` is
``X = [f, d]``, and the transformed direction ``P = R f + t d`` projects like ``p`` (the camera
models are scale-invariant). Points at infinity (``d = 0``) are therefore fine, and so are rays
beyond 90° from the optical axis, where an inverse *z*-depth would not exist.

Jacobians are with respect to right perturbations of the body poses, ``T_w_b ← T_w_b @ exp(ξ)``
with ``ξ = [v, ω]`` (jaxlie's tangent order), and with respect to ``d``. For a homogeneous point
``exp(ξ) [P; d] ≈ [P + ω × P + v d; d]``, hence ``∂/∂ξ = [d I, -[P]×]``.
"""

from __future__ import annotations

import jax.numpy as jnp
import jaxlie

from bamf_jax.geometry._numerics import skew
from bamf_jax.geometry.camera import Camera


def _apply(R: jnp.ndarray, t: jnp.ndarray, f: jnp.ndarray, d: jnp.ndarray) -> jnp.ndarray:
    """Homogeneous transform of ``[f, d]`` (..., 3), (...) -> (..., 3) direction ``R f + t d``
    (unrolled over the contraction, as ``_rows_times``)."""
    lead = (1,) * (f.ndim - 1)
    return sum(R[:, k].reshape(lead + (3,)) * f[..., k : k + 1] for k in range(3)) + d[..., None] * t.reshape(lead + (3,))


def _rows_times(A: jnp.ndarray, M: jnp.ndarray) -> jnp.ndarray:
    """``A @ M`` for (..., 2, 3) rows and a (3, 3) or (..., 3, 3) matrix, unrolled over the
    contraction (elementwise: XLA fuses it)."""
    M = M.reshape((1,) * (A.ndim - M.ndim) + M.shape)
    return sum(A[..., :, k : k + 1] * M[..., None, k, :] for k in range(3))


def _valid_disp(d):
    return jnp.isfinite(d) & (d >= 0)


def reproject(
    cam_i: Camera,
    cam_j: Camera,
    T_w_bi: jaxlie.SE3,
    T_w_bj: jaxlie.SE3,
    T_ci_b: jaxlie.SE3,
    T_cj_b: jaxlie.SE3,
    disps_i: jnp.ndarray,
    uv_i: jnp.ndarray,
) -> tuple[jnp.ndarray, jnp.ndarray]:
    """Pixels ``uv_i`` (..., 2) of camera i with inverse ranges ``disps_i`` (...) -> uv in camera j.

    Returns ``(uv_j (..., 2), valid (...))``; valid means a valid back-projection in i, a
    non-negative finite inverse range, and a valid projection in j.
    """
    uv_j, valid, _ = reproject_inverse_range(cam_i, cam_j, T_w_bi, T_w_bj, T_ci_b, T_cj_b, disps_i, uv_i)
    return uv_j, valid


def reproject_inverse_range(
    cam_i: Camera,
    cam_j: Camera,
    T_w_bi: jaxlie.SE3,
    T_w_bj: jaxlie.SE3,
    T_ci_b: jaxlie.SE3,
    T_cj_b: jaxlie.SE3,
    disps_i: jnp.ndarray,
    uv_i: jnp.ndarray,
) -> tuple[jnp.ndarray, jnp.ndarray, jnp.ndarray]:
    """``reproject`` plus the inverse range of each point seen from camera j, ``d_j = d_i / |P|``
    (the homogeneous direction ``P = R f + t d_i`` is the point scaled by ``d_i``). For depth
    warping (a z-buffer in camera j) and visibility tests."""
    f, ok_i = cam_i.unproject(uv_i)
    T_cj_ci = T_cj_b @ T_w_bj.inverse() @ T_w_bi @ T_ci_b.inverse()
    P = _apply(T_cj_ci.rotation().as_matrix(), T_cj_ci.translation(), f, disps_i)
    uv_j, ok_j = cam_j.project(P)
    d_j = disps_i / jnp.maximum(jnp.linalg.norm(P, axis=-1), jnp.finfo(P.dtype).tiny)
    return uv_j, ok_i & ok_j & _valid_disp(disps_i), d_j


def reproject_jacobians(
    cam_i: Camera,
    cam_j: Camera,
    T_w_bi: jaxlie.SE3,
    T_w_bj: jaxlie.SE3,
    T_ci_b: jaxlie.SE3,
    T_cj_b: jaxlie.SE3,
    disps_i: jnp.ndarray,
    uv_i: jnp.ndarray,
) -> tuple[jnp.ndarray, jnp.ndarray, jnp.ndarray, jnp.ndarray, jnp.ndarray]:
    """``reproject`` plus analytic Jacobians.

    Returns ``uv_j (..., 2), valid (...), J_pose_i (..., 2, 6), J_pose_j (..., 2, 6),
    J_disp (..., 2)``. For ``i == j`` (a cross-camera edge within one keyframe) the two pose
    Jacobians are exact negatives, so their sum, as a solver accumulates it, is zero.
    """
    f, ok_i = cam_i.unproject(uv_i)
    d = disps_i
    T_bi_ci = T_ci_b.inverse()
    T_bj_bi = T_w_bj.inverse() @ T_w_bi
    R_bi_ci, t_bi_ci = T_bi_ci.rotation().as_matrix(), T_bi_ci.translation()
    R_bj_bi, t_bj_bi = T_bj_bi.rotation().as_matrix(), T_bj_bi.translation()
    R_cj_b, t_cj_b = T_cj_b.rotation().as_matrix(), T_cj_b.translation()

    P_bi = _apply(R_bi_ci, t_bi_ci, f, d)  # point in body i (homogeneous, weight d)
    P_bj = _apply(R_bj_bi, t_bj_bi, P_bi, d)  # point in body j
    P_cj = _apply(R_cj_b, t_cj_b, P_bj, d)  # point in camera j
    uv_j, J_proj, ok_j = cam_j.project_jacobian(P_cj)

    # J_pose = J_proj · R · [±d I, ∓[P]×]: the 2×3 row block A = J_proj · R first, then
    # [±d A, ∓A [P]×], each product unrolled over its 3-contraction into elementwise terms that
    # XLA fuses. As einsums these were tiny per-pixel dots with layout copies: 17 ms a call on
    # a Hilti window (96 edges × 768 px) on the 2-core CPU, most of local BA (RESULTS.md).
    R_cj_bi = R_cj_b @ R_bj_bi
    A_i = _rows_times(J_proj, R_cj_bi)
    A_j = _rows_times(J_proj, R_cj_b)
    dd = d[..., None, None]
    J_pose_i = jnp.concatenate([dd * A_i, -_rows_times(A_i, skew(P_bi))], -1)
    J_pose_j = jnp.concatenate([-dd * A_j, _rows_times(A_j, skew(P_bj))], -1)
    t_cj_ci = R_cj_bi @ t_bi_ci + R_cj_b @ t_bj_bi + t_cj_b  # ∂P_cj/∂d
    J_disp = sum(J_proj[..., k] * t_cj_ci[k] for k in range(3))  # a scalar per k: no rank promotion
    return uv_j, ok_i & ok_j & _valid_disp(d), J_pose_i, J_pose_j, J_disp
