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

import flax.struct
import jax
import jax.numpy as jnp
import jaxlie

from bamf_jax.imu import Preintegrated
from bamf_jax.slam import imu_ring, stages
from bamf_jax.slam.model import SlamModel
from bamf_jax.slam.state import (DELTA, EVENTS, IDENTITY, CullRecord, FrameIn, FrameOut, ImuInitStatus, Retired,
                                 SlamState, fdt)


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


@flax.struct.dataclass
class Prediction:
    """``_prediction``: the IMU interval from the last keyframe to the frame and the predicted state."""

    pim: Preintegrated
    usable: jax.Array  # () bool: the interval can predict and become the keyframe's IMU factor
    rejected: jax.Array  # () bool: the ring covers the interval, yet it is not usable (a gap, too few samples)
    delta: jax.Array  # (DELTA,) ``imu_ring.delta(pim)``; zeros in VO
    T_w_b: jax.Array  # (7,) predicted pose
    v: jax.Array  # (3,) predicted velocity


@flax.struct.dataclass
class KeyframeReport:
    """What a keyframe's BA phases (``_phases``) report."""

    cull: CullRecord
    init_status: jax.Array  # () int32 ``ImuInitStatus``
    status: jax.Array  # () int32 ``OptimizeStatus`` bits of the tracking BA

    @classmethod
    def none(cls) -> KeyframeReport:
        return cls(cull=CullRecord.none(), init_status=jnp.full((), int(ImuInitStatus.NOT_ATTEMPTED), jnp.int32),
                   status=jnp.zeros((), jnp.int32))


def _out(fr: FrameIn, st: SlamState, *, is_keyframe, ref_key, T_ref_frame, imu_predicted, imu_delta, imu_delta_valid,
         imu_rejected, mean_flow, retired: Retired, report: KeyframeReport) -> FrameOut:
    c = report.cull
    return FrameOut(
        valid=fr.valid, index=fr.index, is_keyframe=jnp.asarray(is_keyframe, bool), ref_key=ref_key,
        T_ref_frame=T_ref_frame, imu_predicted=imu_predicted, imu_delta=imu_delta, imu_delta_valid=imu_delta_valid,
        gauge_scale=st.gauge_scale, cull_valid=c.valid, cull_key=c.key, cull_ref=c.ref, cull_T_ref_m=c.T_ref_m,
        cull_delta=c.delta, cull_delta_valid=c.delta_valid, retired=retired,
        status=jnp.asarray(report.status, jnp.int32), init_status=jnp.asarray(report.init_status, jnp.int32),
        imu_rejected=jnp.asarray(imu_rejected, bool), mean_flow=jnp.asarray(mean_flow, fdt()),
    )


def _prediction(model: SlamModel, st: SlamState, fr: FrameIn) -> Prediction:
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
    return Prediction(pim=pim, usable=usable, rejected=rejected, delta=delta, T_w_b=T, v=v)


def non_keyframe(model, params, st, fr, feats_new, flow):
    """The record of a frame that is not a keyframe (after ``front``)."""
    pred = _prediction(model, st, fr)
    last = st.n - 1
    T_ref = (jaxlie.SE3(st.T_w_b[last]).inverse() @ jaxlie.SE3(pred.T_w_b)).wxyz_xyz
    st = stages._count(st, "imu_interval_rejected", pred.rejected)
    out = _out(fr, st, is_keyframe=False, ref_key=st.key[last], T_ref_frame=T_ref,
               imu_predicted=st.inertial & pred.usable, imu_delta=pred.delta, imu_delta_valid=pred.usable,
               imu_rejected=pred.rejected, mean_flow=flow, retired=stages.empty_retired(model, st),
               report=KeyframeReport.none())
    return st, out


def _phases(model, params, st, first) -> tuple[SlamState, KeyframeReport]:
    """The BA phases of a keyframe: tracking (its own BA program, with the new keyframe's edges
    only) → ``check_tracking``; then local BA as a two-step ``scan`` so that its program is
    compiled once (and stays differentiable): 0 local BA → ``cull`` → ``imu_init``; 1 local BA
    again, only when step 0 initialised the IMU. The first keyframe is tracked only (its stereo
    depths; its pose is the gauge)."""
    st, tstatus = stages.optimize(model, params, st, track=True)
    st = jax.lax.cond(first, lambda s: s, lambda s: stages.check_tracking(model, s, tstatus), st)

    def body(carry, p):
        st, did, rep = carry
        run = ((p == 0) & ~first) | ((p == 1) & did)
        st, _ = jax.lax.cond(run, lambda s: stages.optimize(model, params, s, track=False),
                             lambda s: (s, jnp.zeros((), jnp.int32)), st)

        def after_local(st):
            st, cull = stages.cull(model, st)
            if model.vio:
                st, ok, code = stages.imu_init(model, st)
            else:
                ok, code = jnp.zeros((), bool), jnp.full((), int(ImuInitStatus.NOT_ATTEMPTED), jnp.int32)
            return st, ok, rep.replace(cull=cull, init_status=code)

        def nothing(st):
            return st, jnp.zeros((), bool), rep

        return jax.lax.cond((p == 0) & ~first, after_local, nothing, st), None

    init = (st, jnp.zeros((), bool), KeyframeReport.none().replace(status=tstatus))
    (st, _, rep), _ = jax.lax.scan(body, init, jnp.arange(2))
    return st, rep


def keyframe(model, params, st, fr, feats_new, flow):
    """A keyframe's work (after ``front``): retire, insert, track, local BA, cull, IMU init."""
    N = model.dims.N
    st, retired = jax.lax.cond(st.n == N, lambda s: stages.retire(model, s),
                               lambda s: (s, stages.empty_retired(model, s)), st)
    first = st.n == 0
    pred = _prediction(model, st, fr)
    last = jnp.maximum(st.n - 1, 0)
    T_ref = jnp.where(first, jnp.asarray(IDENTITY, fdt()),
                      (jaxlie.SE3(st.T_w_b[last]).inverse() @ jaxlie.SE3(pred.T_w_b)).wxyz_xyz)
    ref_key = jnp.where(first, fr.index, st.key[last])
    imu_pred = st.inertial & pred.usable
    st = stages._count(st, "imu_interval_rejected", pred.rejected)
    st = stages.insert(model, st, fr, feats_new, pred.T_w_b, pred.v, pred.pim, pred.usable)
    st, rep = _phases(model, params, st, first)
    out = _out(fr, st, is_keyframe=True, ref_key=ref_key, T_ref_frame=T_ref, imu_predicted=imu_pred,
               imu_delta=pred.delta, imu_delta_valid=pred.usable & ~first, imu_rejected=pred.rejected, mean_flow=flow,
               retired=retired, report=rep.replace(status=jnp.where(first, 0, rep.status)))
    return st, out


def step(model: SlamModel, params, state: SlamState, frame: FrameIn) -> tuple[SlamState, FrameOut]:
    """One frame (see the module doc). Pure; jit it, scan it, vmap it."""

    def real(st):
        st, feats_new, is_kf, flow = front(model, params, st, frame)
        return jax.lax.cond(is_kf, keyframe, non_keyframe, model, params, st, frame, feats_new, flow)

    return jax.lax.cond(frame.valid, real, lambda st: (st, padding_out(model, st, frame)), state)


def front(model: SlamModel, params, st: SlamState, frame: FrameIn):
    """The part of a frame every frame runs: ``(state, new features, is_keyframe, mean flow)``
    after the IMU append, the encoder and the motion filter."""
    if model.vio:
        st = stages.append_imu(model, st, frame)
    feats_new = model.provider.encode(model, params, frame)
    is_kf, flow = stages.motion_filter(model, params, st, feats_new, frame)
    return st, feats_new, is_kf, flow


def padding_out(model: SlamModel, st: SlamState, frame: FrameIn) -> FrameOut:
    """The output of a frame that does not run (padding, or held back): ``valid`` False.
    Built directly: an ``eval_shape`` of the step would trace the whole step twice."""
    z = jnp.zeros((), bool)
    out = _out(frame, st, is_keyframe=z, ref_key=jnp.full((), -1, jnp.int32),
               T_ref_frame=jnp.asarray(IDENTITY, fdt()), imu_predicted=z, imu_delta=jnp.zeros((DELTA,), fdt()),
               imu_delta_valid=z, imu_rejected=z, mean_flow=0.0, retired=stages.empty_retired(model, st),
               report=KeyframeReport.none())
    return out.replace(valid=z, index=jnp.full((), -1, jnp.int32))


def scan_frames(model: SlamModel, params, state: SlamState, frames: FrameIn,
                halt_on_retire: bool = False) -> tuple[SlamState, FrameOut]:
    """``step`` over a chunk of frames (leading axis) with ``lax.scan``.

    ``halt_on_retire`` (static): the frames after the first one that retires a keyframe are
    not processed (their outputs are invalid, the state is unchanged by them), so a host hook
    sees each retirement before the next frame runs (``slam.run``); the host feeds them again."""
    if not halt_on_retire:
        return jax.lax.scan(lambda st, fr: step(model, params, st, fr), state, frames)

    def body(carry, fr):
        st, halted = carry
        st, out = step(model, params, st, fr.replace(valid=fr.valid & ~halted))
        return (st, halted | out.retired.valid), out

    (state, _), outs = jax.lax.scan(body, (state, jnp.zeros((), bool)), frames)
    return state, outs
