"""Batches of sequences that cost what they compute: the keyframe scheduler under ``vmap``.

``jax.vmap(scan_frames)`` turns every ``lax.cond(is_keyframe, …)`` of the step into a select:
each sequence pays a keyframe's work (retire, insert, tracking, two local BAs, cull, IMU
initialisation) on every frame. ``scan_batch`` runs a chunk of B sequences as *ticks*
instead. Each lane (sequence) keeps a cursor into its chunk of frames. On every tick:

1. every lane runs the cheap part of its next frame under ``vmap`` (``pipeline.front``: IMU
   append, encode, motion filter; then ``pipeline.non_keyframe``: prediction and record);
2. the lanes whose frame is a keyframe are served in *rounds* of K *slots*
   (``keyframe_slots``): the waiting lanes with the highest priority (longest wait, then
   lowest index) are gathered into the slots by index, ``pipeline.keyframe`` runs on them
   (under ``vmap`` when K > 1; unbatched when K = 1, so its own ``lax.cond``\\ s stay
   branches), and the results are scattered back. A ``lax.while_loop`` runs rounds while a
   lane waits, at most ``keyframe_rounds`` per tick, so a tick without a keyframe pays no
   keyframe work;
3. a lane still waiting when the rounds are spent keeps its frame for the next tick (its
   state is unchanged: the cheap part runs again then). A lane past its last frame, or
   halted after a retirement (``halt_on_retire``, for the host hook), idles.

The hot path has no ``lax.cond`` on a batch-varying predicate: the rounds' trip count is a
scalar of the whole batch. Inside a slot, ``pipeline.keyframe``'s conds (retirement, IMU
initialisation, the second local BA) are selects when K > 1: slots pay them. A lane's frames
run in order through the same functions as its single run, so its result does not depend on
its batch-mates (the same keyframes; poses to float32 rounding, as XLA may vectorise them
differently).

The defaults (``default_slots``): on a CPU the batch's arithmetic already fills the cores, so
K = 1 with as many rounds as lanes (no lane waits; the keyframe work costs what it costs one
after another). On an accelerator K = ⌈0.35·B⌉ slots in one round (TUM-VI-like keyframe ratios
are ≈ 0.2: the slots run in parallel, a lane waits now and then).
"""

from __future__ import annotations

import math

import flax.struct
import jax
import jax.numpy as jnp

from bamf_jax.slam.model import SlamModel
from bamf_jax.slam.pipeline import front, keyframe, non_keyframe, padding_out
from bamf_jax.slam.state import FrameIn, FrameOut, SlamState


@flax.struct.dataclass
class TickStats:
    """Per tick of ``scan_batch``: the scheduler's work (what ``slam.run`` reports)."""

    rounds: jax.Array  # () int32 keyframe rounds run
    served: jax.Array  # () int32 lanes whose keyframe ran
    waiting: jax.Array  # (B,) bool: a lane that needed a slot and kept its frame


def default_slots(batch: int, platform: str) -> tuple[int, int]:
    """``(keyframe_slots, keyframe_rounds)`` for a batch of ``batch`` lanes (module doc)."""
    if platform == "cpu":
        return 1, batch
    return max(1, math.ceil(0.35 * batch)), 1


def check_slots(batch: int, slots: int | None, rounds: int | None) -> None:
    """Refuse ``keyframe_slots`` outside 1..``batch`` or ``keyframe_rounds`` below 1 (None: the
    default, not checked)."""
    if slots is not None and not 1 <= slots <= batch:
        raise ValueError(f"keyframe_slots={slots} must be in 1..{batch} (the batch)")
    if rounds is not None and rounds < 1:
        raise ValueError(f"keyframe_rounds={rounds} must be >= 1")


def _where(mask, a, b):
    """Per lane ``a`` where ``mask`` (B,) else ``b``; leaves that are the same value are kept."""

    def pick(x, y):
        if x is y:
            return x
        return jnp.where(mask.reshape(mask.shape + (1,) * (x.ndim - 1)), x, y)

    return jax.tree.map(pick, a, b)


def _take(tree, idx):
    return jax.tree.map(lambda x: jnp.take(x, idx, axis=0, mode="clip"), tree)


def _put(tree, idx, new):
    """``tree`` with lanes ``idx`` set to ``new`` (an index of B or more is dropped)."""
    return jax.tree.map(lambda x, y: x.at[idx].set(y, mode="drop"), tree, new)


def scan_batch(model: SlamModel, params, state: SlamState, frames: FrameIn, *, slots: int, rounds: int,
               halt_on_retire: bool = False) -> tuple[SlamState, FrameOut, TickStats]:
    """A chunk of B lanes (``state`` and ``frames`` with a leading lane axis; ``frames`` (B, T,
    …)) as T ticks (module doc). Returns the state, the outputs (B, T, …) in tick order (a
    lane's processed frames are its chunk's first ones, in order, ``valid`` where a frame ran;
    not necessarily a prefix: a lane may wait) and the ticks' ``TickStats`` (T, …)."""
    B, T = frames.valid.shape[:2]
    check_slots(B, slots, rounds)
    lanes = jnp.arange(B)
    cheap = jax.vmap(lambda st, fr: front(model, params, st, fr))
    record = jax.vmap(lambda st, fr, f, m: non_keyframe(model, params, st, fr, f, m))
    skip = jax.vmap(lambda st, fr: padding_out(model, st, fr))
    kf_one = lambda st, fr, f, m: keyframe(model, params, st, fr, f, m)  # noqa: E731
    kf_slots = kf_one if slots == 1 else jax.vmap(kf_one)

    def tick(carry, _):
        st, cur, halted, waited = carry
        fr = jax.tree.map(lambda x: x[lanes, jnp.minimum(cur, T - 1)], frames)
        fr = fr.replace(valid=fr.valid & (cur < T) & ~halted)
        st_f, feats, is_kf, flow = cheap(st, fr)
        st_n, out_n = record(st_f, fr, feats, flow)
        need = fr.valid & is_kf
        ran_cheap = fr.valid & ~is_kf
        st_o = _where(ran_cheap, st_n, st)
        out_o = _where(ran_cheap, out_n, skip(st, fr))

        def more(c):
            _, _, served, r = c
            return (r < rounds) & jnp.any(need & ~served)

        def round_(c):
            st_o, out_o, served, r = c
            left = need & ~served
            score = jnp.where(left, waited * B + (B - 1 - lanes), -1)
            if slots == 1:
                idx = jnp.argmax(score)[None]
            else:
                idx = jax.lax.top_k(score, slots)[1]
            real = score[idx] >= 0
            args = _take((st_f, fr, feats, flow), idx)
            if slots == 1:
                st_k, out_k = kf_slots(*jax.tree.map(lambda x: x[0], args))
                st_k, out_k = jax.tree.map(lambda x: x[None], (st_k, out_k))
            else:
                st_k, out_k = kf_slots(*args)
            dest = jnp.where(real, idx, B)
            st_o, out_o = _put(st_o, dest, st_k), _put(out_o, dest, out_k)
            return st_o, out_o, served | jnp.isin(lanes, dest), r + 1

        # The loop sits in a cond on "any lane needs a slot" (a scalar of the whole batch): XLA
        # hoists the keyframe work's loop-invariant part out of a while loop, which would run it
        # on every tick, zero rounds or not (an order of magnitude above the cheap part at 128²).
        rounds0 = (st_o, out_o, jnp.zeros((B,), bool), jnp.zeros((), jnp.int32))
        st_o, out_o, served, r = jax.lax.cond(jnp.any(need), lambda c: jax.lax.while_loop(more, round_, c),
                                              lambda c: c, rounds0)
        ran = ran_cheap | served
        waiting = need & ~served
        halted = halted | (ran & out_o.retired.valid) if halt_on_retire else halted
        carry = (st_o, cur + ran.astype(cur.dtype), halted, jnp.where(waiting, waited + 1, 0))
        stats = TickStats(rounds=r, served=jnp.sum(served).astype(jnp.int32), waiting=waiting)
        return carry, (out_o, stats)

    init = (state, jnp.zeros((B,), jnp.int32), jnp.zeros((B,), bool), jnp.zeros((B,), jnp.int32))
    (state, _, _, _), (outs, stats) = jax.lax.scan(tick, init, None, length=T)
    return state, jax.tree.map(lambda x: jnp.swapaxes(x, 0, 1), outs), stats
