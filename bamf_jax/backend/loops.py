"""Loop candidates by frame distance, loop edges, and their verification.

* :func:`frame_distances`: DROID's bidirectional frame distance (droid_spec §e.5, β = 1) of
  one keyframe against a batch of stored ones under the current estimates, jitted, padded to a
  power of two so the number of compiles is logarithmic in the store.
* :func:`refine_loop`: the loop's relative pose from its own edges (depths held, the older
  keyframe fixed), its median confident residual, and its relative-pose factor σ̂²H⁻¹
  (``ba.relative_pose_factor``) with σ̂².
* :func:`chain_covariance` and :func:`gate`: the χ² test of the loop's relative pose against
  the pose graph's, ``d² = eᵀ (κ(Σ_graph + Σ_loop))⁻¹ e`` with ``e = Log(T̂_ab⁻¹ T_ab^loop)``,
  Σ_graph the covariance of T̂_ab composed along the chain of relative-pose factors from a to b.
"""

from __future__ import annotations

import functools

import jax
import jax.numpy as jnp
import jaxlie
import numpy as np

from bamf_jax.ba import BAConfig, BAState, Factors, ReprojFactors, relative_pose_factor, solve
from bamf_jax.geometry import Rig, host_se3
from bamf_jax.geometry.reproject import reproject
from bamf_jax.slam.stages import mean_induced_flow


def next_pow2(n: int, minimum: int = 16) -> int:
    return max(minimum, 1 << max(int(n) - 1, 0).bit_length())


@functools.partial(jax.jit, static_argnames=("min_valid",))
def _distances(rig: Rig, T_a, disp_a, T_c, disp_c, min_valid: float):
    def pair(Tc, dc):
        return 0.5 * (mean_induced_flow(rig, T_a, Tc, disp_a, min_valid) + mean_induced_flow(rig, Tc, T_a, dc, min_valid))

    return jax.vmap(pair)(T_c, disp_c)


def frame_distances(rig: Rig, T_a: np.ndarray, disp_a: np.ndarray, T_c: np.ndarray, disp_c: np.ndarray,
                    min_valid: float = 0.5) -> np.ndarray:
    """(K,) mean induced flow (grid px, camera 0, both directions averaged) between keyframe a
    (pose (7,), depth map (h, w)) and K others; 1000 where too little of the grid is visible."""
    K = T_c.shape[0]
    if K == 0:
        return np.zeros((0,))
    cap = next_pow2(K)
    Tp = np.zeros((cap, 7), np.float32)
    Tp[:, 0] = 1.0
    Tp[:K] = T_c
    dp = np.ones((cap,) + disp_c.shape[1:], np.float32)
    dp[:K] = disp_c
    d = _distances(rig, jnp.asarray(T_a, jnp.float32), jnp.asarray(disp_a, jnp.float32), jnp.asarray(Tp), jnp.asarray(dp),
                   min_valid=float(min_valid))
    return np.asarray(d)[:K]


_REFINE = BAConfig(iters=4, lm=1e-4, ep=1e-4, huber_delta=1.0)


@jax.jit
def _refine(rig: Rig, T, disps, edges: ReprojFactors):
    st = BAState.create(jaxlie.SE3(T), disps, pose_fixed=jnp.array([True, False]), disp_fixed=jnp.ones((2,), bool))
    out, stats = solve(rig, st, Factors(reproj=edges), _REFINE)
    T_ab, cov, m = relative_pose_factor(rig, out, edges, 0, 1, _REFINE.weight_scale)

    def resid(i, j, a, b, tgt):
        uv, ok = reproject(rig.camera(a), rig.camera(b), jaxlie.SE3(out.T_w_b.wxyz_xyz[i]), jaxlie.SE3(out.T_w_b.wxyz_xyz[j]),
                           rig.extrinsic(a), rig.extrinsic(b), disps[i, a], rig.camera(a).pixel_grid())
        return jnp.linalg.norm(uv - tgt, axis=-1), ok

    r, ok = jax.vmap(resid)(edges.ii, edges.jj, edges.ca, edges.cb, edges.target)
    return out.T_w_b.wxyz_xyz, T_ab.wxyz_xyz, cov, m, r, ok, stats.status


def refine_loop(rig: Rig, T_a, T_b, disps_a, disps_b, ii, jj, ca, cb, target, weight):
    """The loop's relative pose from its edges (a at slot 0 fixed, b at slot 1 free; depths held)
    -> dict(T_b, T_ab, cov, m, sigma2, median_px, status)."""
    T = np.stack([T_a, T_b]).astype(np.float32)
    disps = np.stack([disps_a, disps_b]).astype(np.float32)
    edges = ReprojFactors.create(ii, jj, ca, cb, jnp.asarray(target, jnp.float32), jnp.asarray(weight, jnp.float32))
    T_out, T_ab, cov, m, r, ok, status = jax.device_get(_refine(rig, jnp.asarray(T), jnp.asarray(disps), edges))
    w = np.asarray(weight)[..., 0]
    good = ok & (w > 0.5)
    median = float(np.median(r[good])) if good.any() else float("inf")
    # σ̂² of the refined fit (whitened units of the BA: weights · weight_scale), for the loop's
    # reprojection factors in the semi-pose-graph BA.
    res2 = np.where(ok, r, 0.0) ** 2
    wsum = float(np.sum(np.where(ok, w, 0.0) * res2) * _REFINE.weight_scale)
    sigma2 = wsum / max(int(m) - 6, 1)
    return dict(T_b=np.asarray(T_out[1], np.float64), T_ab=np.asarray(T_ab, np.float64), cov=np.asarray(cov, np.float64),
                m=int(m), sigma2=sigma2, median_px=median, status=int(status))


# ------------------------------------------------------------------------------------------
# the χ² gate
# ------------------------------------------------------------------------------------------
def chain_covariance(chain: list[tuple[np.ndarray, np.ndarray]]) -> np.ndarray:
    """Covariance (right perturbation of the product, [v, ω]) of T_0 ∘ T_1 ∘ … ∘ T_{n−1} from
    the factors' (T_k, Σ_k): δ = Σ_k Ad(T_{k+1} ∘ … ∘ T_{n−1})⁻¹ δ_k, to first order."""
    cov = np.zeros((6, 6))
    tail = np.array([1.0, 0, 0, 0, 0, 0, 0])  # product of the factors after k
    for T_k, S_k in reversed(chain):
        A = host_se3.adjoint(host_se3.inverse(tail))
        cov += A @ S_k @ A.T
        tail = host_se3.compose(T_k, tail)
    return cov


def imu_relative_pose(T_i: np.ndarray, v_i: np.ndarray, pim, gravity: float, sigma_v: float, sigma_ba: float,
                      sigma_bg: float) -> tuple[np.ndarray, np.ndarray]:
    """T_ij (wxyz_xyz) predicted by the IMU from keyframe i's pose and velocity, and its
    covariance in jaxlie's [v, ω] right perturbation: the preintegration's own (``cov_nav``,
    [rot, pos, vel] in body i) plus what the state at i contributes over Δt (velocity σ_v·Δt,
    accelerometer bias σ_ba·Δt²/2 on the position, gyroscope bias σ_bg·Δt on the rotation).
    For a chain link where the frontend left no relative-pose factor (a camera blackout
    bridged by the IMU: no keyframe shared edges across it)."""
    dt = float(np.asarray(pim.dt))
    R_i = host_se3.quat_to_matrix(T_i[:4])
    g = np.array([0.0, 0.0, -gravity])
    R_ij = host_se3.quat_to_matrix(np.asarray(pim.dR.wxyz))
    p_ij = R_i.T @ (np.asarray(v_i, np.float64) * dt + 0.5 * g * dt * dt) + np.asarray(pim.dp, np.float64)
    S = np.asarray(pim.cov_nav, np.float64)
    S_rr, S_pp, S_pr = S[0:3, 0:3], S[3:6, 3:6], S[3:6, 0:3]
    S_pp = S_pp + ((sigma_v * dt) ** 2 + (0.5 * sigma_ba * dt * dt) ** 2) * np.eye(3)
    S_rr = S_rr + (sigma_bg * dt) ** 2 * np.eye(3)
    cov = np.block([[R_ij.T @ S_pp @ R_ij, R_ij.T @ S_pr], [S_pr.T @ R_ij, S_rr]])
    return np.concatenate([host_se3.matrix_to_quat(R_ij), p_ij]), 0.5 * (cov + cov.T)


def chi2_quantile(prob: float, dof: int = 6) -> float:
    """The χ² quantile (Wilson–Hilferty; within 1% for dof = 6 above p = 0.9)."""
    from statistics import NormalDist

    z = NormalDist().inv_cdf(prob)
    k = float(dof)
    return k * (1 - 2 / (9 * k) + z * np.sqrt(2 / (9 * k))) ** 3


def chain_length(chain: list[tuple[np.ndarray, np.ndarray]]) -> float:
    """The path length (m) of a chain of relative poses: the sum of their translations' norms."""
    return float(sum(np.linalg.norm(np.asarray(T)[4:]) for T, _ in chain))


def drift_covariance(length_m: float, trans_per_m: float, rot_per_m: float) -> np.ndarray:
    """([v, ω]) covariance of a drift that grows linearly with the distance travelled (a VO
    scale or heading drift is systematic, not a random walk): standard deviations
    ``trans_per_m · L`` (m) and ``rot_per_m · L`` (rad) per axis after ``L`` metres."""
    return np.diag([(trans_per_m * length_m) ** 2] * 3 + [(rot_per_m * length_m) ** 2] * 3)


def gate(T_ab_graph: np.ndarray, T_ab_loop: np.ndarray, cov_graph: np.ndarray, cov_loop: np.ndarray,
         cov_scale: float, prob: float, cov_drift: np.ndarray | None = None) -> tuple[bool, float, float]:
    """(accepted, d², threshold) of the χ² gate on the loop's relative pose: ``d² = eᵀ S⁻¹ e``
    with ``S = cov_scale · (Σ_graph + Σ_loop) + Σ_drift``."""
    e = host_se3.log(host_se3.compose(host_se3.inverse(T_ab_graph), T_ab_loop))
    S = cov_scale * (cov_graph + cov_loop) + (0.0 if cov_drift is None else cov_drift)
    S = 0.5 * (S + S.T) + 1e-18 * np.eye(6)
    d2 = float(e @ np.linalg.solve(S, e))
    thr = chi2_quantile(prob)
    return bool(np.isfinite(d2) and d2 <= thr), d2, thr


