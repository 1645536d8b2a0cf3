"""``state, out = step(model, params, state, frame)``: one frame through the system, pure.

The per-frame pipeline of :mod:`bamf_jax.slam.stages`, with every decision a ``lax.cond``:

    valid frame?                       (padding at the end of the last chunk: identity)
      append_imu                       (VIO)
      motion_filter ─┬─ no keyframe:   predict, record relative to the last keyframe
                     └─ keyframe:      retire (window full) → insert → track → [first keyframe: done]
                                       check_tracking → local BA → cull → imu_init → local BA (if initialised)

``scan_frames(model, params, state, frames)`` runs a chunk of frames (leading axis) with
``lax.scan``; it is what the drivers jit. ``params`` is a dict: ``"rft"`` the network params
(RFT provider), ``"conf_scale"`` a factor on every provider confidence (a continuous knob to
differentiate against), per target camera; both traced.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
import jaxlie

from bamf_jax.slam import imu_ring, stages
from bamf_jax.slam.model import SlamModel
from bamf_jax.slam.state import DELTA, EVENTS, FrameIn, FrameOut, SlamState, fdt

IDENTITY = stages.IDENTITY


def init_state(model: SlamModel, params, frame: FrameIn) -> SlamState:
    """The empty state for a model; ``frame`` is any frame of the sequence (for the shapes of
    the provider's per-keyframe data)."""
    d = model.dims
    N, C, h, w = d.N, d.C, d.h, d.w
    feats_shape = jax.eval_shape(lambda f: model.provider.encode(model, params, f), frame)
    feats = jax.tree.map(lambda s: jnp.zeros((N,) + s.shape, s.dtype), feats_shape)
    noise = model.noise
    if noise is None:  # VO: a shape-only placeholder for the pim slots (never used)
        from bamf_jax.imu import ImuNoise

        noise = ImuNoise(1e-3, 1e-2, 1e-5, 1e-4)
    pim = jax.tree.map(lambda x: jnp.broadcast_to(x, (N,) + x.shape), imu_ring.empty_pim(d.imu_interval, noise))
    R = d.imu_ring
    return SlamState(
        n=jnp.zeros((), jnp.int32), key=jnp.full((N,), -1, jnp.int32), ts=jnp.zeros((N, 2), jnp.int32),
        T_w_b=jnp.tile(jnp.asarray(IDENTITY, fdt()), (N, 1)), v=jnp.zeros((N, 3), fdt()),
        bias=jnp.zeros((N, 6), fdt()), pim=pim, pim_valid=jnp.zeros((N,), bool),
        images=jnp.zeros((N, d.num_cameras, d.H, d.W), jnp.uint8), disps=jnp.ones((N, C, h, w), fdt()),
        conf=jnp.zeros((N, C, h, w), fdt()), info=jnp.zeros((N, C, h, w), fdt()), feats=feats,
        edges=model.provider.init_edges(d), edge_has=jnp.zeros((d.T,), bool), rel_valid=jnp.zeros((N, N - 1), bool),
        rel_key_j=jnp.full((N, N - 1), -1, jnp.int32), rel_T=jnp.tile(jnp.asarray(IDENTITY, fdt()), (N, N - 1, 1)),
        rel_cov=jnp.zeros((N, N - 1, 6, 6), fdt()), rel_m=jnp.zeros((N, N - 1), jnp.int32), retired_any=jnp.zeros((), bool),
        inertial=jnp.zeros((), bool), scale=jnp.ones((), fdt()), init_attempts=jnp.zeros((), jnp.int32),
        init_scale=jnp.ones((), fdt()), init_R_w_g=jnp.asarray([1.0, 0, 0, 0], fdt()),
        init_bias=jnp.zeros((6,), fdt()), init_key=jnp.full((), -1, jnp.int32), init_static=jnp.zeros((), bool),
        lost_streak=jnp.zeros((), jnp.int32), imu_ts=jnp.zeros((R, 2), jnp.int32), imu_gyro=jnp.zeros((R, 3), fdt()),
        imu_accel=jnp.zeros((R, 3), fdt()), imu_count=jnp.zeros((), jnp.int32), gauge_scale=jnp.ones((), fdt()),
        gauge_R=jnp.asarray([1.0, 0, 0, 0], fdt()), gauge_t=jnp.zeros((3,), fdt()),
        events=jnp.zeros((len(EVENTS),), jnp.int32), rng=jnp.zeros((2,), jnp.uint32),
    )


def _no_cull():
    return (jnp.zeros((), bool), jnp.full((), -1, jnp.int32), jnp.full((), -1, jnp.int32), jnp.asarray(IDENTITY, fdt()),
            jnp.zeros((DELTA,), fdt()), jnp.zeros((), bool))


def _out(fr, st, is_kf, ref_key, T_ref, imu_pred, delta, delta_ok, cull_rec, retired, status, init_code, rejected, flow):
    cv, ck, cr, cT, cd, cdv = cull_rec
    return FrameOut(
        valid=fr.valid, index=fr.index, is_keyframe=jnp.asarray(is_kf, bool), ref_key=ref_key, T_ref_frame=T_ref,
        imu_predicted=imu_pred, imu_delta=delta, imu_delta_valid=delta_ok, gauge_scale=st.gauge_scale, cull_valid=cv,
        cull_key=ck, cull_ref=cr, cull_T_ref_m=cT, cull_delta=cd, cull_delta_valid=cdv, retired=retired,
        status=jnp.asarray(status, jnp.int32), init_status=jnp.asarray(init_code, jnp.int32),
        imu_rejected=jnp.asarray(rejected, bool), mean_flow=jnp.asarray(flow, fdt()),
    )


def _prediction(model: SlamModel, st: SlamState, fr: FrameIn):
    """The IMU interval from the last keyframe and the predicted state (zeros on the first frame)."""
    last = jnp.maximum(st.n - 1, 0)
    if model.vio:
        pim, usable, covered = stages.preintegrate(model, st, st.ts[last], fr.ts, st.bias[last])
        usable = usable & (st.n > 0)
        rejected = covered & ~usable & (st.n > 0)
        delta = imu_ring.delta(pim)
    else:
        pim = jax.tree.map(lambda x: x[0], st.pim)
        usable = rejected = jnp.zeros((), bool)
        delta = jnp.zeros((DELTA,), fdt())
    T, v = stages.predict(model, st, fr.ts, pim, usable)
    return pim, usable, rejected, delta, T, v


def _non_keyframe(model, params, st, fr, feats_new, flow):
    pim, usable, rejected, delta, T, v = _prediction(model, st, fr)
    last = st.n - 1
    T_ref = (jaxlie.SE3(st.T_w_b[last]).inverse() @ jaxlie.SE3(T)).wxyz_xyz
    st = stages._count(st, "imu_interval_rejected", rejected)
    out = _out(fr, st, False, st.key[last], T_ref, st.inertial & usable, delta, usable, _no_cull(),
               stages.empty_retired(model, st), 0, -1, rejected, flow)
    return st, out


def _phases(model, params, st, first):
    """The BA phases of a keyframe: tracking (its own BA program, with the new keyframe's edges
    only) → ``check_tracking``; then local BA as a two-step ``scan`` so that its program is
    compiled once (and stays differentiable): 0 local BA → ``cull`` → ``imu_init``; 1 local BA
    again, only when step 0 initialised the IMU. The first keyframe is tracked only (its stereo
    depths; its pose is the gauge)."""
    st, tstatus = stages.optimize(model, params, st, track=True)
    st = jax.lax.cond(first, lambda s: s, lambda s: stages.check_tracking(model, s, tstatus), st)

    def body(carry, p):
        st, did, cull_rec, code = carry
        run = ((p == 0) & ~first) | ((p == 1) & did)
        st, _ = jax.lax.cond(run, lambda s: stages.optimize(model, params, s, track=False),
                             lambda s: (s, jnp.zeros((), jnp.int32)), st)

        def after_local(st):
            st, rec = stages.cull(model, st)
            if model.vio:
                st, ok, c = stages.imu_init(model, st)
            else:
                ok, c = jnp.zeros((), bool), jnp.full((), -1, jnp.int32)
            return st, ok, rec, c

        def nothing(st):
            return st, jnp.zeros((), bool), cull_rec, code

        return jax.lax.cond((p == 0) & ~first, after_local, nothing, st), None

    init = (st, jnp.zeros((), bool), _no_cull(), jnp.full((), -1, jnp.int32))
    (st, _, cull_rec, code), _ = jax.lax.scan(body, init, jnp.arange(2))
    return st, cull_rec, code, tstatus


def _keyframe(model, params, st, fr, feats_new, flow):
    N = model.dims.N
    st, retired = jax.lax.cond(st.n == N, lambda s: stages.retire(model, s),
                               lambda s: (s, stages.empty_retired(model, s)), st)
    first = st.n == 0
    pim, usable, rejected, delta, T, v = _prediction(model, st, fr)
    last = jnp.maximum(st.n - 1, 0)
    T_ref = jnp.where(first, jnp.asarray(IDENTITY, fdt()),
                      (jaxlie.SE3(st.T_w_b[last]).inverse() @ jaxlie.SE3(T)).wxyz_xyz)
    ref_key = jnp.where(first, fr.index, st.key[last])
    imu_pred = st.inertial & usable
    st = stages._count(st, "imu_interval_rejected", rejected)
    st = stages.insert(model, st, fr, feats_new, T, v, pim, usable)
    st, cull_rec, code, tstatus = _phases(model, params, st, first)
    out = _out(fr, st, True, ref_key, T_ref, imu_pred, delta, usable & ~first, cull_rec, retired,
               jnp.where(first, 0, tstatus), code, rejected, flow)
    return st, out


def step(model: SlamModel, params, state: SlamState, frame: FrameIn) -> tuple[SlamState, FrameOut]:
    """One frame (see the module doc). Pure; jit it, scan it, vmap it."""

    def real(st):
        if model.vio:
            st = stages.append_imu(model, st, frame)
        feats_new = model.provider.encode(model, params, frame)
        is_kf, flow = stages.motion_filter(model, params, st, feats_new, frame)
        return jax.lax.cond(is_kf, _keyframe, _non_keyframe, model, params, st, frame, feats_new, flow)

    def padding(st):  # built directly: an eval_shape of ``real`` would trace the whole step twice
        z = jnp.zeros((), bool)
        out = _out(frame, st, z, jnp.full((), -1, jnp.int32), jnp.asarray(IDENTITY, fdt()), z,
                   jnp.zeros((DELTA,), fdt()), z, _no_cull(), stages.empty_retired(model, st), 0, -1, z, 0.0)
        return st, out.replace(valid=z, index=jnp.full((), -1, jnp.int32))

    return jax.lax.cond(frame.valid, real, padding, state)


def scan_frames(model: SlamModel, params, state: SlamState, frames: FrameIn) -> tuple[SlamState, FrameOut]:
    """``step`` over a chunk of frames (leading axis) with ``lax.scan``."""
    return jax.lax.scan(lambda st, fr: step(model, params, st, fr), state, frames)
