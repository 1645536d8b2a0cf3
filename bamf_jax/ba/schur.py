"""Normal equations by scatter-add, Schur elimination of the per-pixel inverse depths, Cholesky.

Unknowns: the reduced block ``x`` (D = N·nb [+1], poses/velocities/biases/scale) and the inverse
depths ``z`` (N·C·P, P = h·w). The damped normal equations (DROID ``geom/ba.py`` L45–91,
``geom/chol.py`` L46–73) are

    [B + (ep + lm·diag B)   E          ] [Δx]   [g_x]
    [Eᵀ                     C + η + ε  ] [Δz] = [g_z]

with C diagonal (one scalar per pixel), so ``S = B' − E C'⁻¹ Eᵀ``, ``S Δx = g_x − E C'⁻¹ g_z``
and ``Δz = C'⁻¹ (g_z − Eᵀ Δx)``. Damping is applied to B before elimination (as DROID's
differentiable training BA; its CUDA BA damps S instead).

E couples pose k with depth map m. For depth map m = (i, a) the entries are its own keyframe
(``E_own[m] = Σ_{edges from m} J_iᵀ W J_z``) and, per edge e from m, the target keyframe
(``E_tgt[e] = J_jᵀ W J_z``). E C⁻¹ Eᵀ therefore splits into own–own (per depth map),
own–target (per edge) and target–target (per *pair* of edges from the same depth map) terms;
the pairs are either all E² (``pair_capacity=None``, one matmul) or a list of fixed capacity
found on the device (``jnp.nonzero(size=)``), flagged when it overflows.
Fixed variables: their rows and columns are replaced by the identity and their right-hand
side by zero (Δ = 0 exactly); fixed depth maps get ``C'⁻¹ = 0``.
"""

from __future__ import annotations

import flax.struct
import jax
import jax.numpy as jnp
import jax.scipy.linalg as jsl

from bamf_jax.ba.reprojection import EdgeTerms


@flax.struct.dataclass
class BlockTerms:
    """Small dense factor blocks: ``H`` (F, K, K) and ``g`` (F, K) at system indices ``idx`` (F, K)."""

    idx: jax.Array
    H: jax.Array
    g: jax.Array


@flax.struct.dataclass
class DepthTerms:
    """What back-substitution needs: Q = C'⁻¹ (S, P) per depth slot, g_z (S, P), E_own (S, P, 6), E_tgt (E, P, 6)."""

    Q: jax.Array
    gz: jax.Array
    E_own: jax.Array
    E_tgt: jax.Array


def pose_index(k: jax.Array, nb: int) -> jax.Array:
    """(…,) keyframe slots -> (…, 6) system indices of their pose tangent [v, ω]."""
    return k[..., None] * nb + jnp.arange(6, dtype=k.dtype).reshape((1,) * k.ndim + (6,))


def scatter_blocks(S: jax.Array, g: jax.Array, terms: BlockTerms) -> tuple[jax.Array, jax.Array]:
    """S[idx, idx] += H and g[idx] += g for every block."""
    S = S.at[terms.idx[:, :, None], terms.idx[:, None, :]].add(terms.H)
    g = g.at[terms.idx].add(terms.g)
    return S, g


def edge_pose_blocks(t: EdgeTerms, nb: int) -> BlockTerms:
    """The pose–pose part B of the reprojection edges as 12×12 blocks over (ii, jj)."""
    J = jnp.concatenate([t.Ji, t.Jj], -1)  # (E, P, 2, 12)
    H = jnp.einsum("epca,epc,epcb->eab", J, t.w, J)
    g = jnp.einsum("epca,epc,epc->ea", J, t.w, t.r)
    idx = jnp.concatenate([pose_index(t.ii, nb), pose_index(t.jj, nb)], -1)
    return BlockTerms(idx=idx, H=H, g=g)


def depth_terms(t: EdgeTerms, num_slots: int, eta: jax.Array, slot_fixed: jax.Array) -> DepthTerms:
    """C' = Σ w J_z² + η per pixel, g_z, the E blocks, with Q = 0 for fixed depth maps.

    ``eta`` (S, P) already includes ε; ``slot_fixed`` (S,) bool.
    """
    Cz = jnp.einsum("epc,epc,epc->ep", t.w, t.Jz, t.Jz)
    bz = jnp.einsum("epc,epc,epc->ep", t.w, t.Jz, t.r)
    C = eta.at[t.slot].add(Cz)
    gz = jnp.zeros_like(eta).at[t.slot].add(bz)
    free = ~slot_fixed[:, None]
    Q = jnp.where(free, 1.0 / jnp.where(free, C, 1.0), 0.0)
    Ei = jnp.einsum("epca,epc,epc->epa", t.Ji, t.w, t.Jz)
    E_tgt = jnp.einsum("epca,epc,epc->epa", t.Jj, t.w, t.Jz)
    E_own = jnp.zeros(eta.shape + (6,), eta.dtype).at[t.slot].add(Ei)
    return DepthTerms(Q=Q, gz=gz, E_own=E_own, E_tgt=E_tgt)


def schur_terms(
    t: EdgeTerms, d: DepthTerms, num_depth_cameras: int, nb: int, pair_capacity: int | None
) -> tuple[BlockTerms, BlockTerms, BlockTerms, jax.Array]:
    """−E C'⁻¹ Eᵀ and −E C'⁻¹ g_z as blocks (own–own, own–target, target–target) + pair count."""
    c = num_depth_cameras
    n_slots = d.Q.shape[0]
    k_own = jnp.arange(n_slots, dtype=t.ii.dtype) // c
    QE_own = d.Q[..., None] * d.E_own  # (S, P, 6)
    # own–own, per depth map; the gradient part is carried here.
    H_oo = -jnp.einsum("spa,spb->sab", QE_own, d.E_own)
    g_oo = -jnp.einsum("spa,sp->sa", QE_own, d.gz)
    own = BlockTerms(idx=pose_index(k_own, nb), H=H_oo, g=g_oo)
    # own–target, per edge (both off-diagonal orders, plus the target gradient part).
    X = -jnp.einsum("epa,epb->eab", QE_own[t.slot], d.E_tgt)  # rows own k(m), cols jj
    g_t = -jnp.einsum("epa,ep->ea", d.E_tgt, (d.Q * d.gz)[t.slot])
    zero = jnp.zeros_like(X)
    H_ot = jnp.concatenate(
        [jnp.concatenate([zero, X], -1), jnp.concatenate([jnp.swapaxes(X, -1, -2), zero], -1)], -2
    )
    g_ot = jnp.concatenate([jnp.zeros_like(g_t), g_t], -1)
    idx_ot = jnp.concatenate([pose_index(t.ii, nb), pose_index(t.jj, nb)], -1)
    ot = BlockTerms(idx=idx_ot, H=H_ot, g=g_ot)
    # target–target, per pair of edges from the same depth map (including a == b).
    live = jnp.any(t.w > 0, axis=(1, 2))
    same = (t.slot[:, None] == t.slot[None, :]) & live[:, None] & live[None, :]
    n_pairs = jnp.sum(same)
    QE_tgt = d.Q[t.slot][..., None] * d.E_tgt
    if pair_capacity is None:
        Y = -jnp.einsum("apk,bpl->abkl", QE_tgt, d.E_tgt)
        Y = jnp.where(same[:, :, None, None], Y, 0.0)
        e = t.ii.shape[0]
        rows = jnp.broadcast_to(pose_index(t.jj, nb)[:, None, :], (e, e, 6)).reshape(e * e, 6)
        cols = jnp.broadcast_to(pose_index(t.jj, nb)[None, :, :], (e, e, 6)).reshape(e * e, 6)
        Y = Y.reshape(e * e, 6, 6)
    else:
        a, b = jnp.nonzero(same, size=pair_capacity, fill_value=0)
        ok = jnp.arange(pair_capacity) < n_pairs
        Y = -jnp.einsum("qpk,qpl->qkl", QE_tgt[a], d.E_tgt[b])
        Y = jnp.where(ok[:, None, None], Y, 0.0)
        rows, cols = pose_index(t.jj[a], nb), pose_index(t.jj[b], nb)
    return own, ot, (rows, cols, Y), n_pairs


def assemble_reduced(
    dim: int,
    blocks: list[BlockTerms],
    t: EdgeTerms | None,
    d: DepthTerms | None,
    num_depth_cameras: int,
    nb: int,
    pair_capacity: int | None,
    lm: float,
    ep: float,
    dtype,
) -> tuple[jax.Array, jax.Array, jax.Array]:
    """The damped Schur complement S (D, D), its right-hand side (D,) and the pair count."""
    S = jnp.zeros((dim, dim), dtype)
    g = jnp.zeros((dim,), dtype)
    for b in blocks:
        S, g = scatter_blocks(S, g, b)
    diag = jnp.diagonal(S)
    S = S + jnp.diag(ep + lm * diag)  # DROID geom/chol.py L55–56, on B before elimination
    n_pairs = jnp.zeros((), jnp.int32)
    if t is not None:
        own, ot, (rows, cols, Y), n_pairs = schur_terms(t, d, num_depth_cameras, nb, pair_capacity)
        S, g = scatter_blocks(S, g, own)
        S, g = scatter_blocks(S, g, ot)
        S = S.at[rows[:, :, None], cols[:, None, :]].add(Y)
    return S, g, n_pairs


def solve_reduced(S: jax.Array, g: jax.Array, fixed: jax.Array) -> tuple[jax.Array, jax.Array]:
    """Δx from ``S Δx = g`` by Cholesky with fixed rows/cols -> identity; (Δx, finite flag).

    A non-finite system or factor gives Δx = 0 (double-where: gradients stay finite).
    """
    dim = S.shape[0]
    eye = jnp.eye(dim, dtype=S.dtype)
    keep = ~fixed[:, None] & ~fixed[None, :]
    S = jnp.where(keep, S, eye)
    g = jnp.where(fixed, 0.0, g)
    S = 0.5 * (S + S.T)
    finite_in = jnp.all(jnp.isfinite(S)) & jnp.all(jnp.isfinite(g))
    S = jnp.where(finite_in, S, eye)
    g = jnp.where(finite_in, g, 0.0)
    cf = jsl.cho_factor(S, lower=True)
    finite_f = jnp.all(jnp.isfinite(cf[0]))
    L = jnp.where(finite_f, cf[0], eye)
    dx = jsl.cho_solve((L, True), g)
    ok = finite_in & finite_f & jnp.all(jnp.isfinite(dx))
    dx = jnp.where(ok & ~fixed, dx, 0.0)
    return dx, ok


def solve_reduced_pcg(
    dim: int,
    nb: int,
    blocks: list[BlockTerms],
    t: EdgeTerms | None,
    d: DepthTerms | None,
    num_depth_cameras: int,
    pair_capacity: int | None,
    lm: float,
    ep: float,
    fixed: jax.Array,
    iters: int,
    tol: float,
    dtype,
    rhs: jax.Array | None = None,
) -> tuple[jax.Array, jax.Array, jax.Array]:
    """Δx of the same damped reduced system as ``assemble_reduced`` + ``solve_reduced`` (or, with
    ``rhs`` (D,), the solution of that system for this right-hand side instead of the factors'), by
    block-Jacobi preconditioned conjugate gradients on the factor blocks, never forming S:
    memory and each iteration's cost are linear in the number of blocks (pose graphs with
    thousands of keyframes, where the dense (D × D) Cholesky is cubic). ``iters`` CG
    iterations at most, stopping (as data) once ‖r‖ ≤ tol‖g‖. -> (Δx, finite flag, pairs).

    Blocks of size ``nb`` along the system index are the preconditioner's (keyframes: pose, or
    pose + velocity + biases in VIO); a remainder (the VIO scale slot) is padded into one more
    block whose padding entries are fixed."""
    out_dim = dim
    nblk = -(-dim // nb)
    dim = nblk * nb
    fixed = jnp.concatenate([fixed, jnp.ones((dim - out_dim,), bool)])
    parts = [(b.idx, b.idx, b.H) for b in blocks]
    g = jnp.zeros((dim,), dtype)
    diag_b = jnp.zeros((dim,), dtype)
    for b in blocks:
        g = g.at[b.idx].add(b.g)
        # the diagonal of B: entries of a block that land on it (a stereo edge's block maps both
        # of its halves onto one keyframe, so its off-diagonal half lands there too)
        on_diag = b.idx[:, :, None] == b.idx[:, None, :]
        diag_b = diag_b.at[b.idx].add(jnp.sum(jnp.where(on_diag, b.H, 0.0), axis=2))
    damp = ep + lm * diag_b  # DROID geom/chol.py L55–56, on B before elimination (as assemble_reduced)
    n_pairs = jnp.zeros((), jnp.int32)
    if t is not None:
        own, ot, (rows, cols, Y), n_pairs = schur_terms(t, d, num_depth_cameras, nb, pair_capacity)
        parts += [(own.idx, own.idx, own.H), (ot.idx, ot.idx, ot.H), (rows, cols, Y)]
        g = g.at[own.idx].add(own.g).at[ot.idx].add(ot.g)
    if rhs is not None:
        g = jnp.zeros((dim,), dtype).at[:out_dim].set(rhs.astype(dtype))
    free = ~fixed
    g = jnp.where(free, g, 0.0)

    def matvec(x):
        x = jnp.where(free, x, 0.0)
        y = damp * x
        for r, c, H in parts:
            y = y.at[r].add(jnp.einsum("fab,fb->fa", H, x[c]))
        return jnp.where(free, y, 0.0)

    P = jnp.zeros((nblk, nb, nb), dtype)
    for r, c, H in parts:
        rb, cb = r // nb, c // nb
        same = rb[:, :, None] == cb[:, None, :]
        P = P.at[jnp.broadcast_to(rb[:, :, None], H.shape), jnp.broadcast_to((r % nb)[:, :, None], H.shape),
                 jnp.broadcast_to((c % nb)[:, None, :], H.shape)].add(jnp.where(same, H, 0.0))
    eye = jnp.eye(nb, dtype=dtype)[None]
    fb = free.reshape(nblk, nb)
    P = P + damp.reshape(nblk, nb)[:, :, None] * eye
    keep = fb[:, :, None] & fb[:, None, :]
    P = jnp.where(keep, 0.5 * (P + jnp.swapaxes(P, 1, 2)), jnp.broadcast_to(eye, P.shape))
    Pinv = jnp.linalg.inv(P)

    def precond(r):
        return jnp.where(free, jnp.einsum("kab,kb->ka", Pinv, r.reshape(nblk, nb)).reshape(dim), 0.0)

    gg = jnp.dot(g, g)
    thresh = (tol * tol) * gg
    z = precond(g)

    def body(_, c):
        x, r, z, p, rz = c
        Ap = matvec(p)
        pAp = jnp.dot(p, Ap)
        live = (jnp.dot(r, r) > thresh) & (pAp > 0)
        alpha = jnp.where(live, rz / jnp.where(live, pAp, 1.0), 0.0)
        x = x + alpha * p
        r = r - alpha * Ap
        z = precond(r)
        rz_new = jnp.dot(r, z)
        beta = jnp.where(live, rz_new / jnp.where(rz > 0, rz, 1.0), 0.0)
        p = jnp.where(live, z + beta * p, p)
        return x, r, z, p, jnp.where(live, rz_new, rz)

    x0 = jnp.zeros((dim,), dtype)
    x, *_ = jax.lax.fori_loop(0, iters, body, (x0, g, z, z, jnp.dot(g, z)))
    ok = jnp.all(jnp.isfinite(x))
    return jnp.where(ok & free, x, 0.0)[:out_dim], ok, n_pairs


def back_substitute(t: EdgeTerms, d: DepthTerms, dx: jax.Array, num_depth_cameras: int, nb: int) -> jax.Array:
    """Δz = C'⁻¹ (g_z − Eᵀ Δx), (S, P); exactly zero for fixed depth maps (Q = 0)."""
    c = num_depth_cameras
    n_slots = d.Q.shape[0]
    k_own = jnp.arange(n_slots) // c
    xi = dx[pose_index(k_own, nb)]  # (S, 6)
    rhs = d.gz - jnp.einsum("spa,sa->sp", d.E_own, xi)
    xj = dx[pose_index(t.jj, nb)]  # (E, 6)
    rhs = rhs.at[t.slot].add(-jnp.einsum("epa,ea->ep", d.E_tgt, xj))
    return d.Q * rhs


def dense_normal_step(
    dim: int,
    nb: int,
    blocks: list[BlockTerms],
    t: EdgeTerms,
    eta: jax.Array,
    slot_fixed: jax.Array,
    fixed: jax.Array,
    lm: float,
    ep: float,
) -> tuple[jax.Array, jax.Array]:
    """Baseline: the same damped step from the full (D + S·P)² normal equations, no Schur.

    Builds the dense Jacobian-free normal matrix by scatter-add (memory (D + S·P)²) and solves
    it by one Cholesky. For tests and the benchmark only.
    """
    n_slots, p = eta.shape
    nz = n_slots * p
    S = jnp.zeros((dim, dim), eta.dtype)
    g = jnp.zeros((dim,), eta.dtype)
    for b in blocks:
        S, g = scatter_blocks(S, g, b)
    S = S + jnp.diag(ep + lm * jnp.diagonal(S))
    zi = t.slot[:, None] * p + jnp.arange(p)[None, :]  # (E, P) depth indices
    Cz = jnp.einsum("epc,epc,epc->ep", t.w, t.Jz, t.Jz)
    bz = jnp.einsum("epc,epc,epc->ep", t.w, t.Jz, t.r)
    Ei = jnp.einsum("epca,epc,epc->epa", t.Ji, t.w, t.Jz)
    Ej = jnp.einsum("epca,epc,epc->epa", t.Jj, t.w, t.Jz)
    H = jnp.zeros((dim + nz, dim + nz), eta.dtype)
    H = H.at[:dim, :dim].set(S)
    Hzz = eta.reshape(-1).at[zi.reshape(-1)].add(Cz.reshape(-1))
    H = H.at[dim + jnp.arange(nz), dim + jnp.arange(nz)].add(Hzz)
    for E_, k in ((Ei, t.ii), (Ej, t.jj)):
        rows = pose_index(k, nb)[:, None, :] + jnp.zeros_like(zi)[..., None]
        cols = dim + jnp.broadcast_to(zi[..., None], E_.shape)
        H = H.at[rows, cols].add(E_)
        H = H.at[cols, rows].add(E_)
    rhs = jnp.concatenate([g, jnp.zeros((nz,), eta.dtype).at[zi.reshape(-1)].add(bz.reshape(-1))])
    fixed_all = jnp.concatenate([fixed, jnp.repeat(slot_fixed, p)])
    sol, ok = solve_reduced(H, rhs, fixed_all)
    return sol[:dim], sol[dim:].reshape(n_slots, p)
