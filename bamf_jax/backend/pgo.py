"""Semi-pose-graph BA (BAMF-SLAM §Semi-Pose-Graph BA) over the keyframe store.

Variables: every stored keyframe pose; the depth maps of the keyframes that take part in loop
edges (the others are held and cost nothing: their Schur terms are exactly zero). Factors:

* every relative-pose factor (odometry ones from the frontend, and the older loops as their
  refined T_ab with covariance), information Σ⁻¹;
* the reprojection factors of the newest loops (``loop_edge_capacity`` edges), weights
  divided by the loop's σ̂², so that they are in the same statistical units as the
  relative-pose factors (whose information is H / σ̂²);
* VIO: a prior on each keyframe's roll and pitch (information λ(I − u uᵀ) on the rotation,
  u the gravity axis in the body frame), so a loop corrects yaw and position only; and the
  IMU preintegration factors between consecutive stored keyframes that have them (after the
  IMU initialisation) that the caller passes (``BackendConfig.imu_factors``), with the
  velocities and biases they touch free or held (``hold_motion``); the metric scale is fixed
  (it is 1 after the initialisation), except in the backend's final call
  (``BackendConfig.final_scale``): IMU factors on every link, the scale free, its marginal σ
  returned so the caller applies it only where the IMU observes it.

Gauge: the oldest stored keyframe's pose is fixed. One ``ba.solve`` call: the depths of the
loop edges eliminated by the Schur complement, the reduced 6K × 6K system solved by
block-Jacobi preconditioned conjugate gradients on the factor blocks (``BAConfig(linear_solver=
"pcg")``: memory and each iteration linear in K; the dense Cholesky is cubic: 4.8 s per
Gauss-Newton iteration at K = 980 on this CPU). Capacities (keyframes, factors, loop edges) are padded to powers of
two, so a growing store recompiles a logarithmic number of times.
"""

from __future__ import annotations

import functools

import jax
import jax.numpy as jnp
import jaxlie
import numpy as np

from bamf_jax.backend.loops import next_pow2
from bamf_jax.ba import (BAConfig, BAState, Factors, ImuFactors, PosePriors, ReprojFactors, RelPoseFactors,
                         marginal_variance, solve)
from bamf_jax.geometry import Rig, host_se3


@functools.partial(jax.jit, static_argnames=("iters", "dense", "linear_solver"))
def _solve(rig: Rig, T, disps, pose_fixed, disp_fixed, rel: RelPoseFactors, priors: PosePriors, edges: ReprojFactors,
           iters: int, dense: bool = False, linear_solver: str = "pcg", imu: ImuFactors | None = None, v=None,
           bias=None, motion_fixed=None, free_scale=False, scale=1.0, want_var=False):
    """``free_scale`` and ``want_var`` (the scale's marginal variance, under a ``cond``) are
    traced: the final optimisation and the online calls are one program (see ``optimize``)."""
    cfg = BAConfig(iters=iters, lm=1e-5, ep=1e-6, linear_solver=linear_solver, cg_iters=500, cg_tol=1e-7,
                   inertial=imu is not None)
    st = BAState.create(jaxlie.SE3(T), disps, v=v, bias=bias, scale=scale, pose_fixed=pose_fixed,
                        disp_fixed=disp_fixed, motion_fixed=motion_fixed, scale_fixed=jnp.logical_not(free_scale))
    factors = Factors(reproj=edges, relpose=rel, priors=priors, imu=imu)
    out, stats = solve(rig, st, factors, cfg, dense)
    var = jnp.zeros((), T.dtype)
    if imu is not None:  # the scale is free only with IMU factors
        var = jax.lax.cond(jnp.logical_and(want_var, free_scale),
                           lambda: marginal_variance(rig, out, factors, cfg, T.shape[0] * 15).astype(T.dtype),
                           lambda: var)
    return out.T_w_b.wxyz_xyz, out.disps, out.v, out.bias, out.scale, var, stats.cost, stats.status


def optimize(rig: Rig, T_w_b: np.ndarray, disps: np.ndarray, rel: list, loop_edges: dict | None, iters: int,
             gravity_information: float | None = None, dense: bool = False, linear_solver: str = "pcg",
             imu: dict | None = None, free_scale: bool = False, scale: float = 1.0, edge_capacity: int = 8,
             chunk_iters: int | None = None) -> dict:
    """The semi-pose-graph BA of K keyframes.

    ``T_w_b`` (K, 7); ``disps`` (K, C, h, w); ``rel``: (i, j, T_ij (7,), Σ (6, 6)) with store
    indices; ``loop_edges``: dict(ii, jj, ca, cb, target, weight) with store indices (or None);
    ``gravity_information``: VIO roll/pitch prior (None in VO); ``imu``: dict(links [(i, j,
    Preintegrated)], v (K, 3), bias (K, 6), gravity m/s², hold_motion: velocities and biases
    held at ``v``/``bias``, so that isolated factors constrain the poses) for IMU factors
    (None: none); ``free_scale``: with IMU factors, the global metric scale ``s`` is a variable
    (it enters the IMU factors only, ``s · (p_j − p_i)``, so the relative-pose factors hold the
    shape and the IMU over the whole store sets its size); ``scale``: its value (held unless
    ``free_scale``; the start if free). Returns dict(T_w_b (in the input's
    units: ``s ·`` positions are metric), disps, v, bias, scale, scale_sigma (its marginal
    standard deviation at the solution, ``ba.marginal_variance``; 0 when held), cost (iters + 1,),
    status).

    Shapes: the keyframes padded to a power of two (≥ 64), the relative-pose factors to
    ``max(pow2, 4 ×`` that), the loop edges to ``edge_capacity`` (the backend's bound), so that
    a growing store changes the program only when the keyframe capacity doubles: each new
    program costs about 7 s on this CPU even from the persistent cache (tracing 1.9 s,
    lowering 0.8 s, loading 4.4 s, Hilti 4 cameras), against 0.2–1 s for a call.

    ``chunk_iters``: the Gauss-Newton iterations of one compiled program; ``iters`` (a multiple
    of it) run as ``iters / chunk_iters`` calls of that program, each starting where the last
    ended (an iteration depends only on the state it starts from, so this is the same
    solution). The backend passes its online calls' ``iters``, and ``free_scale`` and the
    marginal variance are traced: its final optimisation (8 iterations, the scale free) runs
    the program its online calls compiled, instead of a program of its own (26.6 s to compile
    cold on the 2-core CPU, TUM-VI 128², 37 keyframes: ``benchmarks/bench_final_compile.py``)."""
    K = T_w_b.shape[0]
    Kc = next_pow2(K, 64)
    T = np.zeros((Kc, 7), np.float32)
    T[:, 0] = 1.0
    T[:K] = T_w_b
    D = np.ones((Kc,) + disps.shape[1:], np.float32)
    D[:K] = disps
    pose_fixed = np.ones((Kc,), bool)
    pose_fixed[1:K] = False
    disp_fixed = np.ones((Kc,), bool)

    R = max(next_pow2(len(rel), 64), 4 * Kc)
    ri, rj = np.zeros((R,), np.int32), np.zeros((R,), np.int32)
    rT = np.zeros((R, 7), np.float32)
    rT[:, 0] = 1.0
    rinfo = np.zeros((R, 6, 6), np.float32)
    rvalid = np.zeros((R,), bool)
    for k, (i, j, T_ij, cov) in enumerate(rel):
        info = np.linalg.inv(0.5 * (cov + cov.T))
        if not np.all(np.isfinite(info)):
            continue
        ri[k], rj[k], rT[k], rinfo[k], rvalid[k] = i, j, T_ij, 0.5 * (info + info.T), True

    pi = np.arange(Kc, dtype=np.int32)
    pinfo = np.zeros((Kc, 6, 6), np.float32)
    if gravity_information:
        ez = np.array([0.0, 0.0, 1.0])
        for k in range(K):
            u = host_se3.quat_to_matrix(T_w_b[k, :4]).T @ ez
            pinfo[k, 3:, 3:] = gravity_information * (np.eye(3) - np.outer(u, u))
    priors = PosePriors.create(pi, jaxlie.SE3(jnp.asarray(T)), jnp.asarray(pinfo), np.arange(Kc) < K)

    C, h, w = disps.shape[1:]
    if loop_edges is not None and len(loop_edges["ii"]):
        n = len(loop_edges["ii"])
        E = next_pow2(max(n, edge_capacity), 8)
        pad = lambda x, v=0: np.concatenate([np.asarray(x), np.full((E - n,) + np.asarray(x).shape[1:], v, np.asarray(x).dtype)])
        edges = ReprojFactors.create(pad(loop_edges["ii"]), pad(loop_edges["jj"]), pad(loop_edges["ca"]),
                                     pad(loop_edges["cb"]), pad(loop_edges["target"].astype(np.float32)),
                                     pad(loop_edges["weight"].astype(np.float32)), np.arange(E) < n)
        disp_fixed[np.unique(np.concatenate([loop_edges["ii"]]))] = False
    else:
        E = next_pow2(edge_capacity, 8)
        edges = ReprojFactors.create(np.zeros(E, np.int32), np.zeros(E, np.int32), np.zeros(E, np.int32),
                                     np.zeros(E, np.int32), np.zeros((E, h, w, 2), np.float32),
                                     np.zeros((E, h, w, 2), np.float32), np.zeros(E, bool))
    rel_f = RelPoseFactors.create(ri, rj, jaxlie.SE3(jnp.asarray(rT)), jnp.asarray(rinfo), rvalid)
    inertial = {}
    if imu is not None and imu["links"]:
        links = imu["links"]
        M = next_pow2(len(links), 64)
        pims = [p for _, _, p in links] + [links[0][2]] * (M - len(links))
        pim = jax.tree.map(lambda *xs: jnp.asarray(np.stack([np.asarray(x) for x in xs])), *pims)
        pim = jax.tree.map(lambda x: x.astype(jnp.float32) if jnp.issubdtype(x.dtype, jnp.floating) else x, pim)
        ii = np.zeros((M,), np.int32)
        jj = np.zeros((M,), np.int32)
        ii[: len(links)] = [i for i, _, _ in links]
        jj[: len(links)] = [j for _, j, _ in links]
        v = np.zeros((Kc, 3), np.float32)
        v[:K] = imu["v"]
        b = np.zeros((Kc, 6), np.float32)
        b[:K] = imu["bias"]
        motion_fixed = np.ones((Kc,), bool)  # free where an IMU factor constrains them (the oldest
        if not imu.get("hold_motion", False):  # keyframe's too: only its pose is the gauge)
            motion_fixed[ii[: len(links)]] = False
            motion_fixed[jj[: len(links)]] = False
        inertial = dict(imu=ImuFactors.create(ii, jj, pim, np.arange(M) < len(links), (0.0, 0.0, -float(imu["gravity"]))),
                        v=jnp.asarray(v), bias=jnp.asarray(b), motion_fixed=jnp.asarray(motion_fixed),
                        scale=jnp.asarray(scale, jnp.float32))
    if free_scale and not inertial:
        raise ValueError("pgo.optimize: free_scale needs IMU factors (the scale enters only them)")
    chunk = chunk_iters if chunk_iters and iters % chunk_iters == 0 else iters
    T_d, D_d = jnp.asarray(T), jnp.asarray(D)
    costs, status = [], 0
    for c in range(iters // chunk):
        T_d, D_d, v_d, b_d, s_d, s_var, cost, st = _solve(
            rig, T_d, D_d, jnp.asarray(pose_fixed), jnp.asarray(disp_fixed), rel_f, priors, edges,
            iters=chunk, dense=dense, linear_solver=linear_solver, free_scale=jnp.asarray(free_scale),
            want_var=jnp.asarray(c == iters // chunk - 1), **inertial)
        if inertial:  # the next chunk starts from this one's motion and scale
            inertial = {**inertial, "v": v_d, "bias": b_d, "scale": s_d}
        costs.append(cost if c == 0 else cost[1:])  # a chunk's first cost is the last one's final cost
        status = status | st
    T_out, D_out, v_out, b_out, s_out, s_var, cost, status = jax.device_get(
        (T_d, D_d, v_d, b_d, s_d, s_var, jnp.concatenate(costs), status))
    return dict(T_w_b=np.asarray(T_out[:K], np.float64), disps=np.asarray(D_out[:K], np.float32),
                v=np.asarray(v_out[:K], np.float64), bias=np.asarray(b_out[:K], np.float64), scale=float(s_out),
                scale_sigma=float(np.sqrt(s_var)) if free_scale and s_var >= 0 else (np.nan if free_scale else 0.0),
                cost=np.asarray(cost), status=int(status))
