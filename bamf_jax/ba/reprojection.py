"""Per-edge dense reprojection residuals, Jacobians and weights (BAMF-SLAM eq. 1–2; DROID ``geom/ba.py`` L39–43).

Residual per pixel and edge ``r = target − π_b(T_cb_ca · [f_a, d])`` (2,), weighted by
``w = weight_scale · weight · valid · ω`` per component, where ``ω`` is the optional robust
IRLS weight on the pixel error norm s (Huber: min(1, δ/s); Cauchy: 1/(1 + (s/δ)²)). Jacobians are those of the *prediction* ``π(·)``, so the
Gauss-Newton step solves ``(Jᵀ W J) Δ = Jᵀ W r`` and is added (DROID's sign convention).
Only per-edge (h·w) blocks are ever formed.
"""

from __future__ import annotations

import flax.struct
import jax
import jax.numpy as jnp
import jaxlie

from bamf_jax.ba.factors import ReprojFactors
from bamf_jax.ba.variables import BAState
from bamf_jax.geometry import Rig, reproject, reproject_jacobians


@flax.struct.dataclass
class EdgeTerms:
    """Linearised reprojection edges, P = h·w pixels per edge.

    ``slot`` (E,) depth-map index ``ii·C + ca``; ``Ji, Jj`` (E, P, 2, 6) ∂uv/∂ξ of poses ii, jj;
    ``Jz`` (E, P, 2) ∂uv/∂d; ``r`` (E, P, 2) residual target − uv; ``w`` (E, P, 2) weights,
    exactly zero (with zero ``J`` and ``r``) where a pixel or edge is invalid.
    """

    ii: jax.Array
    jj: jax.Array
    slot: jax.Array
    Ji: jax.Array
    Jj: jax.Array
    Jz: jax.Array
    r: jax.Array
    w: jax.Array
    n_valid: jax.Array  # () number of pixels with a valid projection and positive weight
    n_invalid: jax.Array  # () weighted pixels of valid edges whose projection is invalid


def check_shapes(rig: Rig, state: BAState, edges: ReprojFactors) -> None:
    """Trace-time shape checks (static), raising ``ValueError`` naming the mismatch."""
    n, c, h, w = state.disps.shape
    if (rig.width, rig.height) != (w, h):
        raise ValueError(
            f"ba: rig image size {rig.width}x{rig.height} != depth-map grid {w}x{h}; pass rig.resized(w, h)"
        )
    if c > rig.num_cameras:
        raise ValueError(f"ba: {c} depth cameras but the rig has {rig.num_cameras} cameras")
    if edges.target.shape[1:3] != (h, w):
        raise ValueError(f"ba: reprojection targets are {edges.target.shape[1:3]}, depth maps ({h}, {w})")


def _edge_inputs(rig: Rig, state: BAState, edges: ReprojFactors):
    T_w_b = state.T_w_b.wxyz_xyz
    c = state.disps.shape[1]
    ca = jnp.clip(edges.ca, 0, max(c - 1, 0))
    return (
        jax.tree.map(lambda x: x[ca], rig.cameras),
        jax.tree.map(lambda x: x[edges.cb], rig.cameras),
        jaxlie.SE3(T_w_b[edges.ii]),
        jaxlie.SE3(T_w_b[edges.jj]),
        jaxlie.SE3(rig.T_c_b.wxyz_xyz[ca]),
        jaxlie.SE3(rig.T_c_b.wxyz_xyz[edges.cb]),
        state.disps[edges.ii, ca],
    )


def _weights(edges: ReprojFactors, r, ok, weight_scale, huber_delta, robust: str = "huber"):
    """Per-component weights and the sanitised residual; zero wherever anything is invalid."""
    ok = ok & edges.valid[:, None, None] & jnp.all(jnp.isfinite(edges.target), -1)
    ok = ok & jnp.all(jnp.isfinite(r), -1)
    r = jnp.where(ok[..., None], r, 0.0)
    w = jnp.where(ok[..., None] & jnp.isfinite(edges.weight), edges.weight, 0.0) * weight_scale
    if huber_delta is not None:
        # IRLS weight ψ(s)/s = min(1, δ/s) on the pixel error norm (double-where: no NaN at s = 0).
        s2 = jnp.sum(r * r, -1)
        big = s2 > huber_delta**2
        s = jnp.sqrt(jnp.where(big, s2, 1.0))
        if robust == "cauchy":  # ψ(s)/s = 1 / (1 + (s/δ)²): redescending, outliers lose their pull
            w = w / (1.0 + s2 / huber_delta**2)[..., None]
        else:
            w = w * jnp.where(big, huber_delta / s, 1.0)[..., None]
    return r, w, ok


def _fixed_depth_scale(state: BAState, edges: ReprojFactors, wt, Jz, disp_info):
    """(E, h, w, 1) factor I / (I + Σ_c w_c J_z,c²) for edges from fixed depth maps (1 elsewhere)."""
    c = state.disps.shape[1]
    ca = jnp.clip(edges.ca, 0, max(c - 1, 0))
    info = jnp.maximum(disp_info[edges.ii, ca], 0.0)  # (E, h, w)
    fixed = state.disp_fixed[edges.ii][:, None, None]
    wj = jnp.sum(wt * Jz * Jz, -1)
    scale = jnp.where(wj > 0, info / jnp.where(wj > 0, info + wj, 1.0), 1.0)
    return jnp.where(fixed, scale, 1.0)[..., None]


def linearize_edges(
    rig: Rig, state: BAState, edges: ReprojFactors, weight_scale: float, huber_delta: float | None, disp_info=None,
    robust: str = "huber",
) -> EdgeTerms:
    """Residuals, Jacobians and weights of every edge at ``state`` (per-edge h×w blocks).

    ``disp_info``: see ``Factors.disp_info`` (uncertain fixed depths)."""
    check_shapes(rig, state, edges)
    e = edges.capacity
    n, c, h, w_ = state.disps.shape
    uv_i = rig.camera(0).pixel_grid()  # (h, w, 2) depth-map pixel centres
    inputs = _edge_inputs(rig, state, edges)
    uv_j, ok, Ji, Jj, Jz = jax.vmap(reproject_jacobians, in_axes=(0, 0, 0, 0, 0, 0, 0, None))(*inputs, uv_i)
    r, wt, ok = _weights(edges, edges.target - uv_j, ok, weight_scale, huber_delta, robust)
    if disp_info is not None:
        wt = wt * _fixed_depth_scale(state, edges, wt, jnp.where(ok[..., None], Jz, 0.0), disp_info)
    m = ok[..., None]
    Ji = jnp.where(m[..., None], Ji, 0.0)
    Jj = jnp.where(m[..., None], Jj, 0.0)
    Jz = jnp.where(m, Jz, 0.0)
    weighted = edges.valid[:, None, None] & jnp.any(edges.weight > 0, -1)
    p = h * w_
    return EdgeTerms(
        ii=edges.ii,
        jj=edges.jj,
        slot=edges.ii * c + jnp.clip(edges.ca, 0, max(c - 1, 0)),
        Ji=Ji.reshape(e, p, 2, 6),
        Jj=Jj.reshape(e, p, 2, 6),
        Jz=Jz.reshape(e, p, 2),
        r=r.reshape(e, p, 2),
        w=wt.reshape(e, p, 2),
        n_valid=jnp.sum(ok & jnp.any(wt > 0, -1)),
        n_invalid=jnp.sum(weighted & ~ok),
    )


def edge_cost(
    rig: Rig, state: BAState, edges: ReprojFactors, weight_scale: float, huber_delta: float | None, disp_info=None,
    robust: str = "huber",
) -> jax.Array:
    """½ Σ w r² over all edges at ``state`` (IRLS weights evaluated at ``state``), no Jacobians
    (except for the depth-uncertainty weights when ``disp_info`` is given)."""
    if disp_info is not None:
        return terms_cost(linearize_edges(rig, state, edges, weight_scale, huber_delta, disp_info, robust))
    uv_i = rig.camera(0).pixel_grid()
    uv_j, ok = jax.vmap(reproject, in_axes=(0, 0, 0, 0, 0, 0, 0, None))(*_edge_inputs(rig, state, edges), uv_i)
    r, w, _ = _weights(edges, edges.target - uv_j, ok, weight_scale, huber_delta, robust)
    return 0.5 * jnp.sum(w * r * r)


def terms_cost(t: EdgeTerms) -> jax.Array:
    return 0.5 * jnp.sum(t.w * t.r * t.r)
