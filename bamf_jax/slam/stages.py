"""Pure stages of the SLAM step: ``state = stage(model, ..., state)`` (BAMF-SLAM §System Overview,
DROID frontend droid_spec §e).

Each stage is a pure function over (static model, dynamic state), jittable alone (the stage
tests do) and free of Python branches on traced values: decisions are masks and
``lax.cond``. The order per frame is in :mod:`bamf_jax.slam.pipeline`:

1. ``append_imu``: the frame's IMU samples join the ring (VIO).
2. ``motion_filter``: mean flow of camera 0 against the last keyframe (grid px).
3. non-keyframe: ``predict`` and a record relative to the last keyframe;
   keyframe: ``retire`` the oldest when the window is full (its relative-pose factor and map
   data leave as ``Retired``), ``insert`` (prediction, depths warped from the previous
   keyframe), ``optimize(track=True)`` (window 1), ``check_tracking``, ``optimize(track=False)``
   (local BA with fixed priors), ``cull``, ``imu_init`` (VIO, then local BA again).
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
import jaxlie

from bamf_jax.ba import BAConfig, BAState, Factors, ImuFactors, ReprojFactors, Status, solve
from bamf_jax.ba.relative_pose import relative_pose_factors_to
from bamf_jax.flow.graph import EdgeQuery, KeyframeView
from bamf_jax.geometry import reproject
from bamf_jax.imu import ImuIntervals, InitConfig, InitStatus, initialize_inertial
from bamf_jax.slam import imu_ring, kernels
from bamf_jax.slam.gauge import apply_gauge
from bamf_jax.slam.model import STEREO, SlamModel
from bamf_jax.slam.state import DELTA, EV, FrameIn, Retired, SlamState, seconds_between, fdt

IDENTITY = (1.0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0)
NONFINITE_FLOW = 1 << 16  # status bit of ``optimize`` (beyond ``ba.Status``): a correspondence was NaN/Inf


def _count(st: SlamState, name: str, inc) -> SlamState:
    return st.replace(events=st.events.at[EV[name]].add(jnp.asarray(inc, jnp.int32)))


def _set(x, p, value):
    return x.at[p].set(jnp.asarray(value, x.dtype))


def ba_config(model: SlamModel, E: int | None = None) -> BAConfig:
    """The window BA's settings; ``E``: its edge capacity (default local BA's), which bounds the
    Schur complement's edge pairs."""
    cfg = model.cfg
    pairs = model.dims.pair_capacity
    if E is not None and pairs is not None:
        pairs = min(pairs, E * E)
    return BAConfig(iters=cfg.local_iters, inertial=model.vio, weight_scale=(cfg.stride / cfg.pixel_sigma) ** 2,
                    huber_delta=cfg.huber_px, robust=cfg.robust, pair_capacity=pairs)


def window_view(st: SlamState) -> KeyframeView:
    return KeyframeView(key=st.key, images=st.images, feats=st.feats, T_w_b=st.T_w_b)


def keyframe_view(st: SlamState, p) -> KeyframeView:
    return jax.tree.map(lambda x: x[p], window_view(st))


# ------------------------------------------------------------------------------------------
# IMU
# ------------------------------------------------------------------------------------------
def append_imu(model: SlamModel, st: SlamState, fr: FrameIn) -> SlamState:
    ts, g, a, count, overflow = imu_ring.append(st.imu_ts, st.imu_gyro, st.imu_accel, st.imu_count, fr.imu_ts,
                                                fr.imu_gyro, fr.imu_accel, fr.imu_count)
    st = st.replace(imu_ts=ts, imu_gyro=g, imu_accel=a, imu_count=count)
    return _count(st, "imu_ring_overflow", overflow)


def preintegrate(model: SlamModel, st: SlamState, t0, t1, bias):
    """(Preintegrated, usable, covered) of the ring over [t0, t1] at ``bias``; ``covered``: the
    ring spans the interval (an uncovered interval is not a rejection, there is just no IMU)."""
    pim, usable = imu_ring.preintegrate_interval(st.imu_ts, st.imu_gyro, st.imu_accel, st.imu_count, t0, t1, bias,
                                                 model.noise, model.dims.imu_interval)
    first = st.imu_ts[0]
    last = st.imu_ts[jnp.maximum(st.imu_count - 1, 0)]
    covered = (st.imu_count >= 2) & (seconds_between(first, t0) >= 0) & (seconds_between(t1, last) >= 0)
    return pim, usable, covered


# ------------------------------------------------------------------------------------------
# motion model and motion filter
# ------------------------------------------------------------------------------------------
def _interp(Ta: jaxlie.SE3, Tb: jaxlie.SE3, alpha) -> jaxlie.SE3:
    """Geodesic interpolation Ta · Exp(α Log(Ta⁻¹ Tb))."""
    return Ta @ jaxlie.SE3.exp(alpha * (Ta.inverse() @ Tb).log())


def predict(model: SlamModel, st: SlamState, ts, pim, usable):
    """Predicted (T_w_b (7,), v (3,)) at ``ts`` from the last keyframe: IMU propagation once
    initialised, else DROID's damped constant-velocity model on the last two keyframes
    (motion_damping 0.5, at most one keyframe interval ahead; §e.3), in VIO with the
    gyroscope's rotation (body-relative, valid before the initialisation too)."""
    last = st.n - 1
    T_last = jaxlie.SE3(st.T_w_b[last])
    prev = jnp.maximum(st.n - 2, 0)
    dt_prev = seconds_between(st.ts[prev], st.ts[last])
    alpha = seconds_between(st.ts[last], ts) / jnp.maximum(dt_prev, 1e-6)
    T_cv = _interp(jaxlie.SE3(st.T_w_b[prev]), T_last, 1.0 + 0.5 * jnp.minimum(alpha, 1.0))
    T = jnp.where(st.n >= 2, T_cv.wxyz_xyz, T_last.wxyz_xyz)
    v = st.v[last]
    if model.vio:
        R = kernels.imu_rotate(pim, T_last, st.bias[last])
        T = jnp.where(usable, jnp.concatenate([R.wxyz, T[4:]]), T)
        g_w = jnp.array([0.0, 0.0, -model.cfg.gravity], fdt())
        T_imu, v_imu = kernels.imu_predict(pim, T_last, st.v[last], st.bias[last], g_w, st.scale)
        use = st.inertial & usable
        T = jnp.where(use, T_imu.wxyz_xyz, T)
        v = jnp.where(use, v_imu, v)
    return T, v


def motion_filter(model: SlamModel, params, st: SlamState, feats_new, fr: FrameIn):
    """(is_keyframe, mean flow): a keyframe when the flow of camera 0 reaches ``filter_thresh``,
    the last keyframe is ``max_keyframe_gap_s`` old, it is the first frame, or it is forced."""
    cfg = model.cfg
    first = st.n == 0
    last = jnp.maximum(st.n - 1, 0)
    flow = jax.lax.cond(first, lambda: jnp.zeros((), fdt()),
                        lambda: model.provider.mean_flow(model, params, keyframe_view(st, last), feats_new, fr).astype(fdt()))
    gap = seconds_between(st.ts[last], fr.ts)
    still = (flow < cfg.filter_thresh) & (gap < cfg.max_keyframe_gap_s) & ~fr.force_keyframe
    return first | ~still, flow


# ------------------------------------------------------------------------------------------
# keyframes
# ------------------------------------------------------------------------------------------
def initial_disps(model: SlamModel, st: SlamState, T_new):
    """Depth maps of a new keyframe: the last keyframe's confident depths warped to the predicted
    pose (``kernels.warp_disps``), one-cell splatting gaps closed by a 3×3 max, the remaining
    cells at the median of what landed (of the previous map if too little did)."""
    last = st.n - 1
    src = st.disps[last]
    C = src.shape[0]
    fallback = jnp.median(src.reshape(C, -1), axis=1)
    warped = kernels.warp_disps(model.rig, jaxlie.SE3(st.T_w_b[last]), jaxlie.SE3(T_new), src, st.conf[last] > 0.5)
    dil = jax.lax.reduce_window(warped, -jnp.inf, jax.lax.max, (1, 3, 3), (1, 1, 1), "SAME")
    m = jnp.where(warped > 0, warped, dil)
    landed = m > 0
    med = jnp.nanmedian(jnp.where(landed, m, jnp.nan).reshape(C, -1), axis=1)
    frac = jnp.mean(landed.reshape(C, -1), axis=1)
    fill = jnp.where(frac > 0.1, med, fallback)
    return jnp.where(landed, m, fill[:, None, None])


def insert(model: SlamModel, st: SlamState, fr: FrameIn, feats_new, T, v, pim, pim_ok) -> SlamState:
    """Append the frame as keyframe at position ``n`` (the window has room: ``retire`` first)."""
    p = st.n
    first = p == 0
    last = jnp.maximum(p - 1, 0)
    T = jnp.where(first, jnp.asarray(IDENTITY, fdt()), T)
    v = jnp.where(first, 0.0, v)
    bias = jnp.where(first, 0.0, st.bias[last])
    disps = jax.lax.cond(first, lambda: jnp.ones_like(st.disps[0]), lambda: initial_disps(model, st, T))
    st = st.replace(
        key=_set(st.key, p, fr.index), ts=_set(st.ts, p, fr.ts), T_w_b=_set(st.T_w_b, p, T), v=_set(st.v, p, v),
        bias=_set(st.bias, p, bias), images=_set(st.images, p, fr.images), disps=_set(st.disps, p, disps),
        conf=_set(st.conf, p, 0.0), info=_set(st.info, p, 0.0), rel_valid=_set(st.rel_valid, p, False),
        feats=jax.tree.map(lambda s, f: s.at[p].set(f.astype(s.dtype)), st.feats, feats_new),
        pim=jax.tree.map(lambda s, f: s.at[p].set(f), st.pim, pim), pim_valid=_set(st.pim_valid, p, pim_ok & ~first),
        n=p + 1,
    )
    return _count(st, "keyframes", 1)


def remove(model: SlamModel, st: SlamState, r) -> SlamState:
    """Remove position ``r``: later positions move down, the last is reset to padding, and the
    per-row provider state moves with its rows (``model.shift[r]``)."""
    N, T = model.dims.N, model.dims.T
    pos = jnp.arange(N)
    src = jnp.minimum(jnp.where(pos < r, pos, pos + 1), N - 1)
    pad = pos == N - 1

    def move(x, reset=None):
        y = x[src]
        if reset is None:
            return y
        m = pad.reshape((N,) + (1,) * (x.ndim - 1))
        return jnp.where(m, jnp.broadcast_to(jnp.asarray(reset, x.dtype), x.shape[1:])[None], y)

    rows = model.shift[r]
    keep = rows < T
    rows_c = jnp.minimum(rows, T - 1)
    return st.replace(
        n=st.n - 1, key=move(st.key, -1), ts=move(st.ts, 0), T_w_b=move(st.T_w_b, jnp.asarray(IDENTITY)),
        v=move(st.v, 0.0), bias=move(st.bias, 0.0), pim=jax.tree.map(move, st.pim), pim_valid=move(st.pim_valid, False),
        images=move(st.images, 0), disps=move(st.disps, 1.0), conf=move(st.conf, 0.0), info=move(st.info, 0.0),
        feats=jax.tree.map(move, st.feats), rel_valid=move(st.rel_valid, False), rel_key_j=move(st.rel_key_j, -1),
        rel_T=move(st.rel_T, jnp.asarray(IDENTITY)), rel_cov=move(st.rel_cov, 0.0), rel_m=move(st.rel_m, 0),
        edges=jax.tree.map(lambda e: e[rows_c], st.edges), edge_has=st.edge_has[rows_c] & keep,
    )


def empty_retired(model: SlamModel, st: SlamState) -> Retired:
    d = model.dims
    return Retired(
        valid=jnp.zeros((), bool), key=jnp.full((), -1, jnp.int32), T_w_b=jnp.asarray(IDENTITY, fdt()),
        v=jnp.zeros((3,), fdt()), bias=jnp.zeros((6,), fdt()), pim=jax.tree.map(lambda x: x[0], st.pim),
        pim_valid=jnp.zeros((), bool), pim_key_j=jnp.full((), -1, jnp.int32),
        disps=jnp.zeros((d.C, d.h, d.w), fdt()), conf=jnp.zeros((d.C, d.h, d.w), fdt()),
        colors=jnp.zeros((d.C, d.h, d.w), jnp.uint8), images=jnp.zeros_like(st.images[0]), rel_valid=jnp.zeros((d.N - 1,), bool),
        rel_key_j=jnp.full((d.N - 1,), -1, jnp.int32), rel_T=jnp.tile(jnp.asarray(IDENTITY, fdt()), (d.N - 1, 1)),
        rel_cov=jnp.zeros((d.N - 1, 6, 6), fdt()), rel_m=jnp.zeros((d.N - 1,), jnp.int32),
        gauge_scale=st.gauge_scale, gauge_R=st.gauge_R, gauge_t=st.gauge_t,
    )


def colors(model: SlamModel, images) -> jax.Array:
    """(C, h, w) uint8: the depth cameras' images averaged over stride × stride cells (cv2's
    INTER_AREA for an integer factor), the map's point colours."""
    d = model.dims
    s = model.cfg.stride
    x = images[: d.C].astype(fdt()).reshape(d.C, d.h, s, d.w, s).mean((2, 4))
    return jnp.clip(jnp.round(x), 0, 255).astype(jnp.uint8)


def retire(model: SlamModel, st: SlamState) -> tuple[SlamState, Retired]:
    """Position 0 leaves the window: its state, maps and its relative-pose factors to the newer
    keyframes it shared edges with (those still in the window; a culled partner's is dropped)."""
    pos = jnp.arange(model.dims.N)
    in_window = (st.key[None, :] == st.rel_key_j[0][:, None]) & (pos[None, :] >= 1) & (pos[None, :] < st.n)
    rel_ok = st.rel_valid[0] & jnp.any(in_window, axis=1)  # partners culled meanwhile are dropped
    out = Retired(
        valid=jnp.ones((), bool), key=st.key[0], T_w_b=st.T_w_b[0], v=st.v[0], bias=st.bias[0],
        pim=jax.tree.map(lambda x: x[1], st.pim), pim_valid=st.pim_valid[1] & st.inertial & (st.n > 1),
        pim_key_j=st.key[1], disps=st.disps[0], conf=st.conf[0],
        colors=colors(model, st.images[0]), images=st.images[0], rel_valid=rel_ok, rel_key_j=st.rel_key_j[0], rel_T=st.rel_T[0],
        rel_cov=st.rel_cov[0], rel_m=st.rel_m[0], gauge_scale=st.gauge_scale, gauge_R=st.gauge_R, gauge_t=st.gauge_t,
    )
    st = remove(model, st, 0).replace(retired_any=jnp.ones((), bool))
    return _count(st, "keyframes_retired", 1), out


# ------------------------------------------------------------------------------------------
# BA problems
# ------------------------------------------------------------------------------------------
def window_masks(model: SlamModel, st: SlamState, track):
    """(pose_free, disp_free, motion_fixed, scale_fixed) over window positions (``track`` may be
    traced).

    Tracking frees only the newest keyframe; local BA the last ``window`` ones, the older ones
    are fixed priors. While the sequence's first keyframe is in the window (nothing retired) its
    pose is the gauge and stays fixed, but its depth maps stay free (except while tracking
    a later keyframe). In VIO the anchor's velocity and biases are free in local BA."""
    N = model.dims.N
    pos = jnp.arange(N)
    n = st.n
    track = jnp.asarray(track, bool)
    free = jnp.where(track, pos == n - 1, (pos >= n - model.cfg.window) & (pos < n))
    anchor = ~st.retired_any
    disp_free = free.at[0].set(jnp.where(anchor, ~track | (n == 1), free[0]))
    free = free.at[0].set(jnp.where(anchor, False, free[0]))
    if model.vio:
        motion_fixed = jnp.where(st.inertial, ~free, True)
        motion_fixed = motion_fixed.at[0].set(jnp.where(st.inertial & anchor & ~track, False, motion_fixed[0]))
    else:
        motion_fixed = jnp.ones((N,), bool)
    scale_fixed = ~(st.inertial & ~track & model.metric)
    return free, disp_free, motion_fixed, scale_fixed


def select_edges(model: SlamModel, st: SlamState, free, disp_free, track, E: int):
    """The first ``E`` active template rows -> (rows (E,), valid (E,), dropped ()).

    Active: both keyframes in the window, touching a free pose or depth map; in tracking also
    touching the new keyframe; stereo rows only for free depth maps."""
    ti, tj, kind = model.tmpl_ii, model.tmpl_jj, model.tmpl_kind
    n = st.n
    inwin = (ti < n) & (tj < n)
    touch = free[ti] | free[tj] | disp_free[ti] | disp_free[tj]
    touch = touch & (~jnp.asarray(track, bool) | (ti == n - 1) | (tj == n - 1))
    active = inwin & jnp.where(kind == STEREO, disp_free[ti], touch)
    count = jnp.sum(active)
    (rows,) = jnp.nonzero(active, size=E, fill_value=model.dims.T)
    valid = jnp.arange(E) < count
    return rows.astype(jnp.int32), valid, jnp.maximum(count - E, 0)


def imu_factors(model: SlamModel, st: SlamState) -> ImuFactors:
    """IMU factors between consecutive window positions (invalid before the initialisation)."""
    K = model.dims.N - 1
    i = jnp.arange(K, dtype=jnp.int32)
    valid = st.pim_valid[1:] & st.inertial & (i + 1 < st.n)
    pim = jax.tree.map(lambda x: x[1:], st.pim)
    return ImuFactors(i=i, j=i + 1, pim=pim, valid=valid,
                      gravity_w=jnp.array([0.0, 0.0, -model.cfg.gravity], fdt()))


def optimize(model: SlamModel, params, st: SlamState, track: bool):
    """Tracking (``track``: window 1) or local BA -> (state, BA status bits of every call);
    ``track`` is static: each is its own BA program.

    ``max(1, iters // local_iters) · rounds`` provider/BA alternations (RFT: a network update at
    the current reprojection before each BA call; DIS and the oracle answer from their cache or
    exactly); each BA call is ``local_iters`` Gauss-Newton iterations. Afterwards the free depth
    maps get their confidence (the best weight of the edges leaving them) and information, and
    local BA stashes the relative-pose factor of its oldest free keyframe to its successor.

    Tracking has its own edge capacity (``Dims.E_track``: the new keyframe's edges only, 10
    instead of 96 on the TUM-VI rig), so its BA costs a fraction of local BA's; the price is a
    second BA program to compile (XLA compiles every call site anew). The Schur complement's
    cost stays linear in the edges (``pair_capacity``)."""
    cfg, dims = model.cfg, model.dims
    track = bool(track)
    E = dims.E_track if track else dims.E
    free, disp_free, motion_fixed, scale_fixed = window_masks(model, st, track)
    rows, valid, dropped = select_edges(model, st, free, disp_free, track, E)
    rc = jnp.minimum(rows, dims.T - 1)
    ii, jj, ca, cb = model.tmpl_ii[rc], model.tmpl_jj[rc], model.tmpl_ca[rc], model.tmpl_cb[rc]
    bcfg = ba_config(model, E)
    bst = BAState(T_w_b=jaxlie.SE3(st.T_w_b), v=st.v, bias=st.bias, disps=st.disps, scale=st.scale, pose_fixed=~free,
                  motion_fixed=motion_fixed, disp_fixed=~disp_free, scale_fixed=scale_fixed)
    imu = imu_factors(model, st) if model.vio else None
    win = window_view(st)
    calls_track = max(1, cfg.track_iters // cfg.local_iters) * cfg.rounds
    calls_local = cfg.rounds
    calls = calls_track if track else calls_local
    conf_scale = params.get("conf_scale") if isinstance(params, dict) else None
    conf_scale = jnp.ones((dims.num_cameras,), fdt()) if conf_scale is None else conf_scale
    zero_w = jnp.zeros((E, dims.h, dims.w, 2), fdt())

    def body(carry, k):
        def one(carry):
            bst, edges, has, _, _, status = carry
            coords, cvalid = kernels.reproject_edges(model.rig, bst.T_w_b, bst.disps, ii, jj, ca, cb)
            q = EdgeQuery(rows=rows, ii=ii, jj=jj, ca=ca, cb=cb, valid=valid, coords=coords, cvalid=cvalid, new=~has[rc])
            target, weight, eta_e, edges = model.provider.correspond(model, params, win, edges, q)
            has = has.at[jnp.where(valid, rows, dims.T)].set(True, mode="drop")
            weight = weight * conf_scale[cb][:, None, None, None]  # per target camera (a differentiable knob)
            reproj = ReprojFactors(ii=ii, jj=jj, ca=ca, cb=cb, target=target, weight=weight, valid=valid)
            eta = None
            if eta_e is not None:
                eta = jnp.zeros_like(st.disps).at[jnp.where(valid, ii, dims.N), ca].set(eta_e, mode="drop")
            bad = jnp.any(valid[:, None, None, None] & ~(jnp.isfinite(target) & jnp.isfinite(weight)))
            # A non-finite correspondence (a NaN weight in a checkpoint) is reported, not solved with.
            weight = jnp.where(jnp.isfinite(weight) & jnp.isfinite(target), weight, 0.0)
            target = jnp.where(jnp.isfinite(target), target, 0.0)
            reproj = reproj.replace(target=target, weight=weight)
            bst, stats = solve(model.rig, bst, Factors(reproj=reproj, imu=imu, eta=eta, disp_info=st.info), bcfg)
            status = status | stats.status | jnp.where(bad, NONFINITE_FLOW, 0)
            return bst, edges, has, (target, weight), stats.disp_information, status

        return jax.lax.cond(k < calls, one, lambda c: c, carry), None

    init = (bst, st.edges, st.edge_has, (zero_w, zero_w), jnp.zeros_like(st.disps), jnp.zeros((), jnp.int32))
    (bst, edges, has, (target, weight), info, status), _ = jax.lax.scan(body, init, jnp.arange(calls))
    reproj = ReprojFactors(ii=ii, jj=jj, ca=ca, cb=cb, target=target, weight=weight, valid=valid)
    w0 = weight[..., 0]
    src = jnp.where(valid & disp_free[ii], ii, dims.N)
    conf_acc = jnp.zeros_like(st.conf).at[src, ca].max(w0, mode="drop")
    df4 = disp_free[:, None, None, None]
    st = st.replace(
        T_w_b=bst.T_w_b.wxyz_xyz, v=bst.v, bias=bst.bias, disps=bst.disps, edges=edges, edge_has=has,
        conf=jnp.where(df4, conf_acc, st.conf), info=jnp.where(df4, info, st.info),
        scale=jnp.where(st.inertial, bst.scale, st.scale),
    )
    st = _count(st, "edges_dropped", dropped)
    st = _count(st, "ba_non_finite", (status & int(Status.NON_FINITE)) != 0)
    st = _count(st, "flow_non_finite", (status & NONFINITE_FLOW) != 0)
    status = status & ~NONFINITE_FLOW
    if not track:
        st = stash_relative_pose(model, st, bst, reproj, free, bcfg.weight_scale)
    return st, status


def stash_relative_pose(model: SlamModel, st: SlamState, bst: BAState, reproj, free, weight_scale) -> SlamState:
    """The relative-pose factors of the oldest free keyframe p to every newer keyframe of the
    window it shares edges with, from this problem's edges, depths held fixed (BAMF §Semi-Pose-
    Graph BA converts all of a leaving keyframe's reprojection factors), stored at p (partner
    slot k: position p + 1 + k) until p leaves the window."""
    N = model.dims.N
    p = jnp.argmax(free)
    ok = jnp.any(free) & (p + 1 < st.n)
    js = p + 1 + jnp.arange(N - 1)
    live = ok & (js < st.n)
    jc = jnp.minimum(js, N - 1)

    def compute():
        T_ij, cov, m = relative_pose_factors_to(model.rig, bst, reproj, p, jc, weight_scale,
                                                step=model.cfg.relative_pose_mean == "step")
        return T_ij.wxyz_xyz.astype(fdt()), cov.astype(fdt()), m.astype(jnp.int32)

    def skip():
        return (jnp.tile(jnp.asarray(IDENTITY, fdt()), (N - 1, 1)), jnp.zeros((N - 1, 6, 6), fdt()),
                jnp.zeros((N - 1,), jnp.int32))

    T_ij, cov, m = jax.lax.cond(ok, compute, skip)
    valid = live & (m > 6)
    q = jnp.where(ok, p, N)  # out of range: dropped
    return st.replace(
        rel_valid=st.rel_valid.at[q].set(valid, mode="drop"),
        rel_key_j=st.rel_key_j.at[q].set(jnp.where(live, st.key[jc], -1), mode="drop"),
        rel_T=st.rel_T.at[q].set(T_ij, mode="drop"), rel_cov=st.rel_cov.at[q].set(cov, mode="drop"),
        rel_m=st.rel_m.at[q].set(m, mode="drop"),
    )


def check_tracking(model: SlamModel, st: SlamState, status) -> SlamState:
    """A weak tracking (few confident residuals, or a BA status) is counted; three in a row
    before the IMU is initialised restart the new keyframe's depth (documented VO
    re-initialisation: keep the predicted pose, rebuild the depth from its stereo edges)."""
    new = st.n - 1
    frac = jnp.mean(st.conf[new] > 0.5)
    weak = (frac < model.cfg.min_confident) | (status != 0)
    lost = jnp.where(weak, st.lost_streak + 1, 0)
    reinit = weak & (lost >= 3) & ~st.inertial
    st = st.replace(disps=st.disps.at[new].set(jnp.where(reinit, 1.0, st.disps[new])), lost_streak=jnp.where(reinit, 0, lost))
    st = _count(st, "tracking_weak", weak)
    return _count(st, "reinitialized", reinit)


def mean_induced_flow(rig, T_i, T_j, disp_i, min_valid: float | None = None):
    """Mean flow (grid px) that moving from pose ``T_i`` to ``T_j`` (wxyz_xyz) induces on depth
    camera 0's grid with inverse ranges ``disp_i`` (h, w), over the pixels that reproject
    validly (DROID ``frame_distance_kernel``, full flow); 1000 when none does, or (with
    ``min_valid``) when fewer than that fraction of the grid does."""
    cam, X = rig.camera(0), rig.extrinsic(0)
    grid = cam.pixel_grid()
    uv, ok = reproject(cam, cam, jaxlie.SE3(T_i), jaxlie.SE3(T_j), X, X, disp_i, grid)
    f = jnp.linalg.norm(jnp.where(ok[..., None], uv - grid, 0.0), axis=-1)
    enough = ok.any() if min_valid is None else jnp.sum(ok) >= min_valid * ok.size
    return jnp.where(enough, jnp.sum(f) / jnp.maximum(jnp.sum(ok), 1), 1e3)


def frame_distance(model: SlamModel, st: SlamState, a, b):
    """Mean induced flow (grid px) of depth camera 0 between positions a and b, both directions
    averaged (DROID ``depth_video.distance``, bidirectional, β = 1: full flow only)."""
    def one(i, j):
        return mean_induced_flow(model.rig, st.T_w_b[i], st.T_w_b[j], st.disps[i, 0])

    return 0.5 * (one(a, b) + one(b, a))


def cull(model: SlamModel, st: SlamState):
    """Remove the middle of the last three keyframes when its neighbours are close (DROID §e.3)
    -> (state, (valid, m key, a key, T_a_m (7,), Δ_am (DELTA,), Δ valid)). The host re-refers
    every record of m to a; b's IMU interval now starts at a."""
    cfg = model.cfg
    n = st.n
    a, m, b = jnp.maximum(n - 3, 0), jnp.maximum(n - 2, 0), jnp.maximum(n - 1, 0)
    d = frame_distance(model, st, a, b)
    gap = seconds_between(st.ts[a], st.ts[b])
    do = (n >= 4) & (d < cfg.keyframe_thresh) & (gap <= cfg.max_keyframe_gap_s)

    def apply(st):
        T_a_m = (jaxlie.SE3(st.T_w_b[a]).inverse() @ jaxlie.SE3(st.T_w_b[m])).wxyz_xyz
        if model.vio:
            pims, oks, _ = jax.vmap(lambda t1: preintegrate(model, st, st.ts[a], t1, st.bias[b]))(st.ts[jnp.stack([m, b])])
            pim_ab, ok_am, ok_ab = jax.tree.map(lambda x: x[1], pims), oks[0], oks[1]
            d_am = imu_ring.delta(jax.tree.map(lambda x: x[0], pims))
            st = st.replace(pim=jax.tree.map(lambda s, f: s.at[b].set(f), st.pim, pim_ab),
                            pim_valid=st.pim_valid.at[b].set(st.pim_valid[b] & ok_ab))
        else:
            d_am, ok_am = jnp.zeros((DELTA,), fdt()), jnp.zeros((), bool)
        rec = (jnp.ones((), bool), st.key[m], st.key[a], T_a_m, d_am, ok_am)
        st = _count(remove(model, st, m), "keyframes_culled", 1)
        return st, rec

    def keep(st):
        return st, (jnp.zeros((), bool), jnp.full((), -1, jnp.int32), jnp.full((), -1, jnp.int32),
                    jnp.asarray(IDENTITY, fdt()), jnp.zeros((DELTA,), fdt()), jnp.zeros((), bool))

    return jax.lax.cond(do, apply, keep, st)


# ------------------------------------------------------------------------------------------
# IMU initialisation (BAMF §IMU Initialization)
# ------------------------------------------------------------------------------------------
IMPLAUSIBLE = 100


def imu_init(model: SlamModel, st: SlamState):
    """Steps 2–4 of the IMU initialisation over the last K keyframes, once K are in the window
    -> (state, done, code). ``code``: -1 not attempted, ``InitStatus``, or ``IMPLAUSIBLE``
    (accepted by the optimiser but not believable: |b_a| > ``max_init_accel_bias``, |b_g| >
    ``max_init_gyro_bias``, or on a metric rig a scale off 1 by more than
    ``max_init_scale_change``; retried at the next keyframe). On success the world moves into
    the gravity-aligned metric frame through ``apply_gauge``, every window interval is
    preintegrated again at the estimated bias and the IMU factors join every BA."""
    cfg, dims = model.cfg, model.dims
    K = cfg.imu_init_keyframes
    attempt = ~st.inertial & (st.n >= K)

    def run(st):
        idx = st.n - K + jnp.arange(K)
        stamps = st.ts[idx]
        first = st.imu_ts[0]
        last = st.imu_ts[jnp.maximum(st.imu_count - 1, 0)]
        covered = (st.imu_count >= 2) & (seconds_between(first, stamps[0]) >= 0) & (seconds_between(stamps[-1], last) >= 0)
        cut = jax.vmap(lambda t0, t1: imu_ring.interval(st.imu_ts, st.imu_gyro, st.imu_accel, st.imu_count, t0, t1,
                                                        dims.imu_interval))
        t_rel, g, a, mask, dur, usable = cut(stamps[:-1], stamps[1:])
        z = jnp.zeros((K - 1,), fdt())
        iv = ImuIntervals(ts=t_rel, gyro=g, accel=a, mask=mask, t0=z, t1=dur, t0_s=z, valid=usable)
        res = initialize_inertial(jaxlie.SE3(st.T_w_b[idx]), iv, model.noise,
                                  config=InitConfig(gravity=cfg.gravity, known_scale=model.metric))
        s = res.scale.astype(fdt())
        bias = res.bias.astype(fdt())
        implausible = (jnp.linalg.norm(bias[:3]) > cfg.max_init_accel_bias) | (jnp.linalg.norm(bias[3:]) > cfg.max_init_gyro_bias)
        if model.metric:
            implausible = implausible | (jnp.abs(jnp.log(jnp.maximum(s, 1e-9))) > jnp.log(1.0 + cfg.max_init_scale_change))
        ok_status = res.status == int(InitStatus.OK)
        ok = covered & ok_status & ~implausible
        code = jnp.where(ok_status & implausible, IMPLAUSIBLE, res.status).astype(jnp.int32)
        code = jnp.where(covered, code, -2)
        st = _count(st, "imu_init_no_data", ~covered)
        st = _count(st, "imu_init_implausible", covered & ok_status & implausible)
        for status in InitStatus:
            hit = covered & (res.status == int(status)) & ~(ok_status & implausible)
            st = _count(st, f"imu_init_{status.name.lower()}", hit)
        st = st.replace(init_attempts=st.init_attempts + 1)

        def accept(st):
            st = apply_gauge(st, s, res.R_w_g, jnp.zeros(3, fdt()))
            live = jnp.arange(dims.N) >= st.n - K
            vel = res.velocities.astype(fdt())[jnp.clip(jnp.arange(dims.N) - (st.n - K), 0, K - 1)]
            in_init = live & (jnp.arange(dims.N) < st.n)
            st = st.replace(v=jnp.where(in_init[:, None], vel, st.v),
                            bias=jnp.where((jnp.arange(dims.N) < st.n)[:, None], bias[None, :], st.bias))
            # Every window interval again at the estimated bias.
            prev = jnp.maximum(jnp.arange(dims.N) - 1, 0)
            pims, oks, _ = jax.vmap(lambda t0, t1: preintegrate(model, st, t0, t1, bias))(st.ts[prev], st.ts)
            has = (jnp.arange(dims.N) >= 1) & (jnp.arange(dims.N) < st.n)
            st = st.replace(pim=jax.tree.map(lambda new, old: jnp.where(has.reshape((-1,) + (1,) * (new.ndim - 1)), new, old),
                                             pims, st.pim),
                            pim_valid=jnp.where(has, oks, st.pim_valid))
            return st.replace(inertial=jnp.ones((), bool), scale=jnp.ones((), fdt()), init_scale=s,
                              init_R_w_g=res.R_w_g.wxyz.astype(fdt()), init_bias=bias,
                              init_key=st.key[st.n - 1], init_static=res.static_start)

        st = jax.lax.cond(ok, accept, lambda st: st, st)
        return st, ok, code

    return jax.lax.cond(attempt, run, lambda st: (st, jnp.zeros((), bool), jnp.full((), -1, jnp.int32)), st)
