"""The one run loop: sequences through the jitted step, chunk by chunk, with hooks, checks and a stop flag.

``run(seq, cfg)`` and ``run_batch(seqs, cfg)`` are the same loop over B lanes (B = 1 for
``run``). Each lane keeps its own frame cursor: the host reads ``chunk`` frames ahead, puts
them on the device explicitly and runs the jitted ``scan_frames`` (one program per model,
compiled on the first chunk; a short chunk is padded with invalid frames, so it reuses the
program). ``run_batch`` runs the lanes through the keyframe scheduler (``schedule.scan_batch``:
the cheap part of each frame under ``jax.vmap``, the keyframe work in slots, so a batch costs
what its sequences compute), the lane axis sharded over local devices (a 1-D
``jax.sharding`` mesh).

A *hook* (``Hook``; the loop-closing backend is one, attached by the command) sees every
keyframe that leaves the window, in order, with the state right after the frame that retired
it, and the state it returns enters the next frame. With a hook the scan halts after a
retiring frame (``scan_frames(halt_on_retire=True)``): the rest of the chunk is left for the
next call, so where the hook acts does not depend on ``chunk``. Without one, frames run
``chunk`` at a time.

Between calls the loop checks each lane (non-finite correspondences or poses, or a frame that
cannot be read, end it with a ``failure``; the partial result is kept) and polls ``stop`` (an interrupt: every lane ends,
partial). After the last frame ``Records.finish`` and the hook's ``finish`` run, and
``report.summarize`` builds each lane's ``RunResult``.
"""

from __future__ import annotations

import contextlib
import dataclasses
import functools
import time
from typing import Callable, Protocol

import jax
import jax.numpy as jnp
import numpy as np

from bamf_jax.config import SlamConfig
from bamf_jax.flow import host_call
from bamf_jax.io import Sequence
from bamf_jax.slam.build import Prepared, build
from bamf_jax.slam.inputs import FrameSource, stack_frames
from bamf_jax.slam.model import SlamModel
from bamf_jax.slam.pipeline import init_state, scan_frames
from bamf_jax.slam.records import Records
from bamf_jax.slam.report import LoopTiming, Progress, RunResult, summarize
from bamf_jax.slam.schedule import check_slots, default_slots, scan_batch
from bamf_jax.slam.state import EV


class Hook(Protocol):
    """Host work attached to one sequence's run (``bamf_jax.backend.attach`` makes one)."""

    def on_retired(self, record: dict, state):
        """A retired-keyframe record (``Records.absorb``) and the state right after its frame;
        returns the state the next frame starts from (the same object when unchanged)."""
        ...

    def finish(self, rec: Records, state) -> None:
        """After the last frame, when the run did not fail; ``rec.finish`` has run."""
        ...

    def stats(self) -> dict: ...

    def loops(self, seq: Sequence) -> list[dict] | None: ...


COMPILING = ("the first chunk: compiling the SLAM step for this rig and size (first run only; loaded from the "
             "compilation cache afterwards)")

# (model, prep, params, flow name) -> Hook: what a command passes to ``run``.
HookFactory = Callable[[SlamModel, Prepared, dict, str], Hook]


@functools.cache
def chunk_program(batched: bool, halt: bool, slots: int = 1, rounds: int = 1):
    """The jitted chunk program (one per kind: built once, so jit's cache is reused): one
    sequence's ``scan_frames``, or a batch's ``schedule.scan_batch`` with ``slots`` keyframe
    slots and at most ``rounds`` rounds a tick."""
    if batched:
        return jax.jit(functools.partial(scan_batch, slots=slots, rounds=rounds, halt_on_retire=halt))
    return jax.jit(functools.partial(scan_frames, halt_on_retire=halt))


@dataclasses.dataclass
class _Lane:
    """One sequence in the loop: its reader, records, hook and frame cursor."""

    seq: Sequence
    src: FrameSource
    rec: Records
    hook: Hook | None
    timing: LoopTiming
    pending: list = dataclasses.field(default_factory=list)  # frames read, not yet processed
    next_k: int = 0  # the next frame to read
    active: bool = True
    read_error: str | None = None  # a frame that could not be read: the lane ends before it

    def chunk(self, size: int, pad: dict | None):
        """The next ``size`` frames of this lane (padding past its end or once it stopped). A
        frame that cannot be read (a file that vanished or does not decode) ends the reading:
        the frames before it still run, then the lane ends with a failure (partial result)."""
        if self.active:
            while len(self.pending) < size and self.next_k < self.timing.F and self.read_error is None:
                try:
                    self.pending.append(self.src.frame(self.next_k))
                except (OSError, ValueError) as e:
                    self.read_error = f"frame {self.next_k}: the frame could not be read ({e})"
                    break
                self.next_k += 1
        frames = list(self.pending[:size]) if self.active else []
        if not frames and pad is None:
            raise ValueError(f"{self.seq.name}: {self.read_error}")  # nothing was read at all
        pad = pad if pad is not None else FrameSource.padding_like(frames[0])
        return frames + [pad] * (size - len(frames))

    @property
    def exhausted(self) -> bool:
        """Every frame that will run has run (the end, or a read failure with nothing pending)."""
        return self.timing.done >= self.timing.F or (self.read_error is not None and not self.pending)

    def consume(self, valid: np.ndarray, index: np.ndarray) -> int:
        """Drop the frames the scan processed: the first ones pending, in order (a single run
        halts after a retirement; a lane of a batch may also wait for a keyframe slot)."""
        ran = np.asarray(index)[np.asarray(valid, bool)]
        n = len(ran)
        if not np.array_equal(ran, [int(f["index"]) for f in self.pending[:n]]):
            raise AssertionError(f"{self.seq.name}: the scan processed frames {ran.tolist()} out of order")
        del self.pending[:n]
        self.timing.done += n
        return n


def _at(tree, b: int | None):
    return tree if b is None else jax.tree.map(lambda x: x[b], tree)


@dataclasses.dataclass
class SlotUse:
    """The keyframe scheduler's work over a batched run (``schedule.TickStats`` summed)."""

    slots: int
    rounds: int  # at most, per tick
    ticks: int = 0
    rounds_run: int = 0
    served: int = 0
    waiting: np.ndarray | None = None  # (B,) ticks each lane waited for a slot

    def add(self, stats) -> None:
        st = jax.device_get(stats)
        self.ticks += len(st.rounds)
        self.rounds_run += int(np.sum(st.rounds))
        self.served += int(np.sum(st.served))
        w = np.sum(np.asarray(st.waiting), axis=0)
        self.waiting = w if self.waiting is None else self.waiting + w

    def stats(self) -> dict:
        return {"keyframe_slots": self.slots, "keyframe_rounds": self.rounds, "ticks": self.ticks,
                "rounds_run": self.rounds_run, "keyframes_served": self.served,
                "slot_occupancy": self.served / max(self.rounds_run * self.slots, 1),
                "waiting_ticks": [] if self.waiting is None else [int(x) for x in self.waiting]}


def _loop(lanes: list[_Lane], model: SlamModel, params, chunk: int, sharding, stop, progress: bool,
          use: SlotUse | None = None):
    """Run every lane to its end, a failure or ``stop``; returns the final state (batched
    along the lanes when ``use``, the scheduler's counters, is given)."""
    halt = any(l.hook is not None for l in lanes)
    batched = use is not None
    scan = chunk_program(batched, halt, *((use.slots, use.rounds) if batched else ()))
    bar = Progress(sum(l.timing.F for l in lanes), progress, every=1)
    t_start = time.perf_counter()
    state, pad = None, None
    while any(l.active for l in lanes):
        chunks = [lane.chunk(chunk, pad) for lane in lanes]
        pad = pad if pad is not None else FrameSource.padding_like(next(c[0] for c in chunks if c[0]["index"] >= 0))
        per_lane = [stack_frames(c) for c in chunks]
        frames = jax.tree.map(lambda *x: np.stack(x), *per_lane) if batched else per_lane[0]
        if state is None:
            states = [init_state(model, params, jax.tree.map(lambda x: x[0], f)) for f in per_lane]
            state = jax.tree.map(lambda *x: jnp.stack(x), *states) if batched else states[0]
            if sharding is not None:
                state = jax.device_put(state, sharding)
        t = time.perf_counter()
        frames = jax.device_put(frames, sharding) if sharding is not None else jax.device_put(frames)
        first = lanes[0].timing.calls == 0
        with bar.busy(COMPILING) if first else contextlib.nullcontext():
            if batched:
                state, outs, ticks = scan(model, params, state, frames)
                use.add(ticks)
            else:
                state, outs = scan(model, params, state, frames)
            outs = jax.device_get(outs)
        host_call.raise_pending()  # a host stage (DIS) that failed inside the step
        dt = time.perf_counter() - t
        for b, lane in enumerate(lanes):
            if not lane.active:
                continue
            tm, o = lane.timing, _at(outs, b if batched else None)
            start = tm.done
            n = lane.consume(o.valid, o.index)
            tm.device_s += dt
            tm.calls += 1
            if tm.first_chunk_s is None:
                tm.first_chunk_s = dt
            elif not batched:  # (seconds, keyframes, other frames) of each call after the compiling one
                kf = int(np.sum(np.asarray(o.is_keyframe) & np.asarray(o.valid)))
                tm.chunk_times.append((dt, kf, n - kf))
            retired = lane.rec.absorb(o)
            if lane.hook is not None and retired:
                st_b = _at(state, b if batched else None)
                new = st_b
                for r in retired:
                    with bar.busy(f"{lane.seq.name}: the hook on keyframe {int(r['key'])}", quiet=True):
                        new = lane.hook.on_retired(r, new)  # the backend: loop search, a BA (may compile)
                if new is not st_b:
                    state = new if not batched else jax.tree.map(lambda x, y: x.at[b].set(y), state, new)
            for r in retired:
                r.pop("images", None)  # hooks keep what they need; the map needs the colours only
            T_last, ev = jax.device_get((_at(state.T_w_b, b if batched else None), _at(state.events, b if batched else None)))
            if ev[EV["flow_non_finite"]]:
                tm.failure = (f"frames {start}..{tm.done - 1}: the {model.provider.name} provider returned non-finite "
                              "correspondence weights or targets")
            elif not np.isfinite(T_last).all():
                tm.failure = f"frames {start}..{tm.done - 1}: a keyframe pose became non-finite"
            elif lane.read_error is not None and not lane.pending:
                tm.failure = lane.read_error
            if tm.failure is not None or lane.exhausted:
                lane.active = False
        bar(sum(l.timing.done for l in lanes), sum(l.rec.keyframes_seen for l in lanes))
        if stop is not None and any(l.active for l in lanes) and stop():
            for lane in lanes:
                lane.active = False
    wall = time.perf_counter() - t_start
    for lane in lanes:
        lane.timing.wall = wall
    return state


def _finish(lane: _Lane, state, model, prep, flow, progress: bool) -> RunResult:
    lane.rec.finish(state)
    if lane.hook is not None and lane.timing.failure is None:
        t = time.perf_counter()
        with Progress(1, progress).busy(f"{lane.seq.name}: the final optimisation over every keyframe"):
            lane.hook.finish(lane.rec, state)
        lane.timing.wall += time.perf_counter() - t  # the hook's final work is part of the run
    return summarize(lane.seq, model, prep, flow, lane.rec, lane.src, state, lane.timing, lane.hook)


def _lane(seq, model, prep, params, flow, frames, chunk, hook: HookFactory | None) -> _Lane:
    return _Lane(seq, FrameSource(seq, model, prep, oracle=flow == "oracle", frames=frames), Records(seq, model),
                 None if hook is None else hook(model, prep, params, flow), LoopTiming(F=frames, chunk=chunk))


def _check(max_frames, chunk):
    if max_frames is not None and max_frames < 1:
        raise ValueError(f"max_frames={max_frames} must be >= 1")
    if chunk < 1:
        raise ValueError(f"chunk={chunk} must be >= 1")


def run(seq: Sequence, cfg: SlamConfig, flow: str = "classical", weights: str | None = None, progress: bool = True,
        max_frames: int | None = None, provider_kw: dict | None = None, chunk: int = 16,
        stop: Callable[[], bool] | None = None, model_params=None, hook: HookFactory | None = None) -> RunResult:
    """Run the system over ``seq`` (see the module doc). ``stop``: polled between chunks; when
    it returns True the run ends early and the result is partial (``stats["complete"]``).
    ``hook``: host work per retired keyframe (``bamf_jax.backend.attach(BackendConfig())``
    closes loops: SLAM), else odometry. ``model_params``: a ``build`` result to reuse."""
    _check(max_frames, chunk)
    model, params, prep = build(seq, cfg, flow, weights, provider_kw) if model_params is None else model_params
    F = len(seq) if max_frames is None else min(len(seq), max_frames)
    lane = _lane(seq, model, prep, params, flow, F, chunk, hook)
    state = _loop([lane], model, params, chunk, sharding=None, stop=stop, progress=progress)
    return _finish(lane, state, model, prep, flow, progress)


def run_batch(seqs: list[Sequence], cfg: SlamConfig, flow: str = "oracle", weights: str | None = None,
              progress: bool = True, provider_kw: dict | None = None, chunk: int = 16, devices: list | None = None,
              stop: Callable[[], bool] | None = None, hook: HookFactory | None = None,
              keyframe_slots: int | None = None, keyframe_rounds: int | None = None) -> list[RunResult]:
    """Several sequences of one rig and image size at once (see the module doc): the keyframe
    scheduler (``schedule.scan_batch``: the cheap part of every frame under ``vmap``, the
    keyframe work in ``keyframe_slots`` slots, at most ``keyframe_rounds`` rounds a tick;
    defaults ``schedule.default_slots`` for the platform), the batch axis sharded over
    ``devices`` (default: every local device, when the batch divides evenly). ``hook``: one
    per sequence, as in ``run``. Returns one ``RunResult`` per sequence, equal to what
    ``run`` gives for it alone."""
    if not seqs:
        raise ValueError("run_batch: no sequences")
    _check(None, chunk)
    devices = list(jax.local_devices()) if devices is None else list(devices)
    check_slots(len(seqs), keyframe_slots, keyframe_rounds)
    slots, rounds = default_slots(len(seqs), devices[0].platform)
    slots = slots if keyframe_slots is None else keyframe_slots
    rounds = rounds if keyframe_rounds is None else keyframe_rounds
    built = [build(s, cfg, flow, weights, provider_kw) for s in seqs]
    model, params, prep = built[0]
    for (m, _, _), s in zip(built[1:], seqs[1:]):
        same = jax.tree.structure(m) == jax.tree.structure(model) and all(
            np.array_equal(np.asarray(a), np.asarray(b)) for a, b in zip(jax.tree.leaves(m), jax.tree.leaves(model)))
        if not same:
            raise ValueError(f"run_batch: sequence {s.name} has another rig, calibration or image size than "
                             f"{seqs[0].name}; a batch shares one model")
    lanes = [_lane(s, model, prep, params, flow, len(s), chunk, hook) for s in seqs]
    sharding = None
    if len(devices) > 1 and len(seqs) % len(devices) == 0:
        from jax.sharding import Mesh, NamedSharding, PartitionSpec

        sharding = NamedSharding(Mesh(np.asarray(devices), ("batch",)), PartitionSpec("batch"))
    use = SlotUse(slots, rounds)
    state = _loop(lanes, model, params, chunk, sharding=sharding, stop=stop, progress=progress, use=use)
    # where the final state lives: every leaf split along the lane axis over the mesh's devices
    on = [len(x.sharding.device_set) for x in jax.tree.leaves(state)]
    split = sharding is not None and all(x.sharding.is_equivalent_to(sharding, x.ndim) for x in jax.tree.leaves(state))
    slot_stats = use.stats()
    results = []
    for b, lane in enumerate(lanes):
        r = _finish(lane, jax.tree.map(lambda x: x[b], state), model, prep, flow, progress)
        wall = lane.timing.wall
        r.stats["batch"] = {"size": len(seqs), "devices": len(devices) if sharding is not None else 1, "wall_s": wall,
                            "state_devices": min(on), "state_sharded": bool(split),
                            "frames_per_s_total": sum(l.timing.done for l in lanes) / max(wall, 1e-9),
                            **slot_stats, "lane_waiting_ticks": (slot_stats["waiting_ticks"] or [0] * len(lanes))[b]}
        results.append(r)
    return results
