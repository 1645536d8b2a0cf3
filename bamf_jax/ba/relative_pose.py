"""Relative pose factors and pose priors, and building a relative pose factor from reprojection edges.

Residuals (jaxlie tangent order [v, ω], right perturbations ``T ← T @ exp(ξ)``):

* relative pose ``r = Log(T_ij⁻¹ · T_w_bi⁻¹ T_w_bj)`` — GTSAM ``BetweenFactorPose3`` (refs.md §3.7);
* pose prior ``r = Log(T⁻¹ · T_w_bi)`` — GTSAM ``PriorFactorPose3``.

Jacobians by ``jax.jacfwd`` through the retraction (exact, and ``Log`` is NaN-safe at identity).

``relative_pose_factor`` implements BAMF-SLAM §Semi-Pose-Graph BA: with the depths of the
edges between keyframes i and j held fixed, one Gauss-Newton step on the relative pose
``T_ij = T_w_bi⁻¹ T_w_bj`` (right perturbation of T_ij), and the covariance

    Cov = σ̂² H⁻¹,   σ̂² = (JΔx − r)ᵀ W (JΔx − r) / (m − 6),

with H = Jᵀ W J at the linearisation point and m the number of scalar residuals with positive
weight. The paper writes (JΔx − r)ᵀ W (JΔx − r) H⁻¹; without the division by the degrees of
freedom m − 6 that overstates the covariance by a factor ≈ m. The division makes σ̂² the
usual unbiased residual-variance estimate (weights known up to a common factor), which the
Monte-Carlo test (tests/ba/test_relative_pose.py) confirms. The covariance is in the tangent
of T_ij for right perturbations, i.e. exactly the inverse information of the factor above.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
import jaxlie

from bamf_jax.ba.factors import PosePriors, ReprojFactors, RelPoseFactors
from bamf_jax.ba.reprojection import linearize_edges
from bamf_jax.ba.schur import BlockTerms, pose_index
from bamf_jax.ba.variables import BAState
from bamf_jax.geometry import Rig


def relpose_residual(T_ij: jaxlie.SE3, T_w_bi: jaxlie.SE3, T_w_bj: jaxlie.SE3) -> jax.Array:
    """(6,) ``Log(T_ij⁻¹ T_w_bi⁻¹ T_w_bj)`` in [v, ω]."""
    return (T_ij.inverse() @ T_w_bi.inverse() @ T_w_bj).log()


def prior_residual(T: jaxlie.SE3, T_w_bi: jaxlie.SE3) -> jax.Array:
    """(6,) ``Log(T⁻¹ T_w_bi)`` in [v, ω]."""
    return (T.inverse() @ T_w_bi).log()


def linearize_relpose(state: BAState, fac: RelPoseFactors, nb: int) -> tuple[BlockTerms, jax.Array]:
    """12×12 blocks over (i, j) of every relative pose factor, and the total cost ½ Σ rᵀ Λ r."""
    T = state.T_w_b.wxyz_xyz

    def one(i, j, T_ij, info, valid):
        Ti, Tj = jaxlie.SE3(T[i]), jaxlie.SE3(T[j])

        def f(xi):
            return relpose_residual(T_ij, Ti @ jaxlie.SE3.exp(xi[:6]), Tj @ jaxlie.SE3.exp(xi[6:]))

        x0 = jnp.zeros((12,), T.dtype)
        r, J = f(x0), jax.jacfwd(f)(x0)
        info = jnp.where(valid, info, 0.0)
        H = J.T @ info @ J
        g = -J.T @ (info @ r)
        return H, g, 0.5 * r @ info @ r

    H, g, cost = jax.vmap(one)(fac.i, fac.j, fac.T_ij, fac.information, fac.valid)
    idx = jnp.concatenate([pose_index(fac.i, nb), pose_index(fac.j, nb)], -1)
    return BlockTerms(idx=idx, H=H, g=g), jnp.sum(cost)


def linearize_priors(state: BAState, fac: PosePriors, nb: int) -> tuple[BlockTerms, jax.Array]:
    """6×6 blocks of every pose prior, and the total cost."""
    T = state.T_w_b.wxyz_xyz

    def one(i, Tp, info, valid):
        Ti = jaxlie.SE3(T[i])

        def f(xi):
            return prior_residual(Tp, Ti @ jaxlie.SE3.exp(xi))

        x0 = jnp.zeros((6,), T.dtype)
        r, J = f(x0), jax.jacfwd(f)(x0)
        info = jnp.where(valid, info, 0.0)
        return J.T @ info @ J, -J.T @ (info @ r), 0.5 * r @ info @ r

    H, g, cost = jax.vmap(one)(fac.i, fac.T, fac.information, fac.valid)
    return BlockTerms(idx=pose_index(fac.i, nb), H=H, g=g), jnp.sum(cost)


def relpose_cost(state: BAState, fac: RelPoseFactors) -> jax.Array:
    T = state.T_w_b.wxyz_xyz

    def one(i, j, T_ij, info, valid):
        r = relpose_residual(T_ij, jaxlie.SE3(T[i]), jaxlie.SE3(T[j]))
        return jnp.where(valid, 0.5 * r @ info @ r, 0.0)

    return jnp.sum(jax.vmap(one)(fac.i, fac.j, fac.T_ij, fac.information, fac.valid))


def prior_cost(state: BAState, fac: PosePriors) -> jax.Array:
    T = state.T_w_b.wxyz_xyz

    def one(i, Tp, info, valid):
        r = prior_residual(Tp, jaxlie.SE3(T[i]))
        return jnp.where(valid, 0.5 * r @ info @ r, 0.0)

    return jnp.sum(jax.vmap(one)(fac.i, fac.T, fac.information, fac.valid))


def relative_pose_factor(
    rig: Rig,
    state: BAState,
    edges: ReprojFactors,
    i: jax.Array | int,
    j: jax.Array | int,
    weight_scale: float = 1e-3,
    damping: float = 0.0,
) -> tuple[jaxlie.SE3, jax.Array, jax.Array]:
    """Relative pose ``T_ij`` (body j in body i) and its 6×6 covariance from the edges i↔j.

    Uses every valid edge of ``edges`` with ``(ii, jj) = (i, j)`` or ``(j, i)`` (both
    directions; cross-camera edges within one keyframe carry no relative-pose information and
    are ignored); depths held fixed. One Gauss-Newton step from the current estimate
    ``T_w_bi⁻¹ T_w_bj`` (BAMF-SLAM §Semi-Pose-Graph BA). Returns ``(T_ij, cov (6, 6) in [v, ω],
    n_residuals)``; the information of the factor is ``inv(cov)``. ``weight_scale`` cancels in
    the covariance (σ̂² absorbs it). With fewer than 7 weighted residuals the covariance is a
    large multiple of the identity (1e6).
    """
    T_ij, cov, m = relative_pose_factors_to(rig, state, edges, i, jnp.asarray(j)[None], weight_scale, damping)
    return jaxlie.SE3(T_ij.wxyz_xyz[0]), cov[0], m[0]


def relative_pose_factors_to(
    rig: Rig,
    state: BAState,
    edges: ReprojFactors,
    i: jax.Array | int,
    js: jax.Array,
    weight_scale: float = 1e-3,
    damping: float = 0.0,
    step: bool = True,
) -> tuple[jaxlie.SE3, jax.Array, jax.Array]:
    """``relative_pose_factor`` of keyframe ``i`` to each of ``js`` (K,) at once: the edges
    touching i are linearised once, each partner takes its own (BAMF-SLAM converts all of a
    leaving keyframe's reprojection factors, not only the consecutive pair). ``step=False``:
    the mean is the current estimate ``T_w_bi⁻¹ T_w_bj`` (no Gauss-Newton step), the covariance
    unchanged. Returns ``(T_ij`` SE3 (K,), ``cov`` (K, 6, 6), ``m`` (K,))."""
    touch = edges.valid & (edges.ii != edges.jj) & ((edges.ii == i) | (edges.jj == i))
    t = linearize_edges(rig, state, edges.replace(valid=touch), weight_scale, None)
    T = state.T_w_b.wxyz_xyz
    eye = jnp.eye(6, dtype=T.dtype)

    # Each touching edge has one partner: its end that is not i. Right perturbation ξ of T_ij
    # with T_w_bi held: T_w_bj ← T_w_bj exp(ξ), so an edge i→j takes its target Jacobian and
    # an edge j→i its source one. Reduce every edge to its 6×6 normal equations once, then sum
    # the edges of each partner (a K×E selection): the cost is one pass over the edges, not K.
    js = jnp.asarray(js, jnp.int32)
    w = t.w * touch[:, None, None].astype(t.w.dtype)
    other = jnp.where(t.ii == i, t.jj, t.ii)
    J = jnp.where((t.ii == i)[:, None, None, None], t.Jj, t.Ji)  # (E, P, 2, 6)
    He = jnp.einsum("epca,epc,epcb->eab", J, w, J)
    ge = jnp.einsum("epca,epc,epc->ea", J, w, t.r)
    me = jnp.sum(w > 0, axis=(1, 2))
    S = touch[None, :] & (other[None, :] == js[:, None])  # (K, E)
    Sf = S.astype(He.dtype)
    H = jnp.einsum("ke,eab->kab", Sf, He)
    g = Sf @ ge
    m = jnp.sum(jnp.where(S, me[None, :], 0), axis=1)
    enough = m > 6

    def solve_one(H, g, enough):
        Hs = jnp.where(enough, H + damping * eye, eye)
        cf = jax.scipy.linalg.cho_factor(Hs, lower=True)
        return jax.scipy.linalg.cho_solve(cf, jnp.where(enough, g, 0.0)), jax.scipy.linalg.cho_solve(cf, eye)

    dx, Hinv = jax.vmap(solve_one)(H, g, enough)
    # J Δx − r per edge with its partner's Δx (exact, no expansion that cancels in float32);
    # equal partners in ``js`` (padding) share a Δx, so the first match stands for all.
    k_e = jnp.argmax(S, axis=0)
    res = jnp.einsum("epca,ea->epc", J, dx[k_e]) - t.r
    ce = jnp.sum(w * res * res, axis=(1, 2))
    sigma2 = (Sf @ ce) / jnp.maximum(m - 6, 1).astype(H.dtype)
    cov = sigma2[:, None, None] * Hinv
    cov = jnp.where(enough[:, None, None], 0.5 * (cov + jnp.swapaxes(cov, 1, 2)), 1e6 * eye)
    xi = jnp.where((enough & step)[:, None], dx, 0.0)
    T_i_inv = jaxlie.SE3(T[i]).inverse()
    T_ij = jax.vmap(lambda Tj, x: (T_i_inv @ jaxlie.SE3(Tj) @ jaxlie.SE3.exp(x)).wxyz_xyz)(T[js], xi)
    return jaxlie.SE3(T_ij), cov, m
