"""What a run reports: the progress line, the timing split, and the ``RunResult`` with its stats.

``summarize`` turns a finished sequence (records, final state, the loop's timings, the hook)
into a ``RunResult``: the trajectory of every frame (``slam.filler``), the keyframes, the map
(``slam.mapping``) and ``stats.json``'s dictionary.
"""

from __future__ import annotations

import contextlib
import dataclasses
import resource
import sys
import threading
import time

import jax
import numpy as np

from bamf_jax.io import Sequence, Trajectory
from bamf_jax.slam.build import Prepared
from bamf_jax.slam.filler import fill_trajectory
from bamf_jax.slam.inputs import FrameSource
from bamf_jax.slam.mapping import map_points
from bamf_jax.slam.model import SlamModel
from bamf_jax.slam.records import Records
from bamf_jax.slam.state import EVENTS


@dataclasses.dataclass
class RunResult:
    trajectory: Trajectory  # every frame processed
    keyframes: Trajectory
    points: np.ndarray  # (P, 3) world
    colors: np.ndarray  # (P, 3) uint8
    stats: dict
    relative_poses: list  # RelativePose of every keyframe to each newer keyframe it shared edges with
    state: object  # the final SlamState (device)
    loops: list | None = None  # accepted loops (hooks that close loops), dicts of ``Backend.loop_rows``
    loop_candidates: list | None = None  # every verified candidate, dicts of ``Backend.candidate_rows``


@dataclasses.dataclass
class LoopTiming:
    """One sequence's side of the run loop: frames done, why it ended, where the time went."""

    F: int  # frames asked for
    chunk: int
    done: int = 0  # frames processed
    failure: str | None = None
    wall: float = 0.0
    device_s: float = 0.0
    first_chunk_s: float | None = None
    calls: int = 0  # device programs run
    chunk_times: list = dataclasses.field(default_factory=list)  # (s, keyframes, other frames) after the first


class Progress:
    """One updating line on stderr: frames, keyframes, frames per second; and, around work that
    shows no frames (the first chunk's compilation, the backend's final optimisation), a line
    that says what runs, with its elapsed time, at least every ``tick`` seconds (``busy``)."""

    def __init__(self, total: int, enabled: bool = True, every: int = 10, tick: float = 5.0):
        self.total, self.enabled, self.every, self.tick = total, enabled and total > 0, every, tick
        self.t0 = time.perf_counter()

    @contextlib.contextmanager
    def busy(self, what: str, quiet: bool = False):
        """``what`` is running: its line at once, then its elapsed time every ``tick`` seconds
        (a thread: the main thread may sit inside XLA), and the total when it ends. ``quiet``:
        say nothing unless it outlasts one ``tick`` (work that is usually short but may compile,
        such as the backend's BA between frames)."""
        if not self.enabled:
            yield
            return
        t0, done, said = time.perf_counter(), threading.Event(), [not quiet]

        def say(text: str) -> None:
            sys.stderr.write(("\n" if quiet and not said[0] else "") + text + "\n")
            sys.stderr.flush()
            said[0] = True

        if not quiet:
            say(f"{what} ...")

        def ticker():
            while not done.wait(self.tick):
                say(f"  ... {what}: {time.perf_counter() - t0:.0f} s")

        th = threading.Thread(target=ticker, daemon=True)
        th.start()
        try:
            yield
        finally:
            done.set()
            th.join()
            if said[0]:
                say(f"  {what}: done in {time.perf_counter() - t0:.1f} s")

    def __call__(self, k: int, keyframes: int) -> None:
        if not self.enabled or (k % self.every and k != self.total):
            return
        dt = time.perf_counter() - self.t0
        w = 30
        n = int(w * k / self.total)
        sys.stderr.write(f"\r[{'#' * n}{'.' * (w - n)}] {k}/{self.total} frames, {keyframes} keyframes, {k / max(dt, 1e-9):.1f} fps")
        if k == self.total:
            sys.stderr.write("\n")
        sys.stderr.flush()


def split_frame_times(chunk_times: list[tuple[float, int, int]]) -> dict | None:
    """Keyframe and non-keyframe milliseconds (the paper's runtime table) from the chunks'
    wall times: a frame runs inside a scanned chunk, so its own time is not observable; the
    least-squares fit of ``t_chunk = n_kf · t_kf + n_other · t_other`` over the chunks after the
    first (which compiles) separates the two, with non-negative times. None when the chunks
    do not separate them (fewer than 3, or keyframe counts that never vary relative to the
    chunk size)."""
    if len(chunk_times) < 3:
        return None
    A = np.array([[k, o] for _, k, o in chunk_times], np.float64)
    b = np.array([t for t, _, _ in chunk_times], np.float64)
    if np.linalg.matrix_rank(A) < 2:
        return None
    x, *_ = np.linalg.lstsq(A, b, rcond=None)
    if x[0] < 0 or x[1] < 0:  # the non-negative solution lies on a boundary: one time alone
        x = np.array([max(b @ A[:, 0] / (A[:, 0] @ A[:, 0]), 0.0), 0.0]) if x[1] < 0 else \
            np.array([0.0, max(b @ A[:, 1] / (A[:, 1] @ A[:, 1]), 0.0)])
    resid = b - A @ x
    return {"keyframe": 1e3 * float(x[0]), "non_keyframe": 1e3 * float(x[1]), "chunks": len(chunk_times),
            "rms_residual_ms_per_chunk": 1e3 * float(np.sqrt(np.mean(resid ** 2))),
            "method": "least squares over the chunks' wall times after the first"}


def summarize(seq: Sequence, model: SlamModel, prep: Prepared, flow: str, rec: Records, src: FrameSource, state,
              r: LoopTiming, hook=None) -> RunResult:
    """The outputs of one sequence from its records and final state (host). ``rec.finish`` and
    the hook's ``finish`` have run (``slam.run``)."""
    done, F, wall, chunk, first_chunk_s = r.done, r.F, r.wall, r.chunk, r.first_chunk_s
    traj = fill_trajectory(rec, rec.former_keyframes)
    kf_pose, kf_ts = rec.keyframe_poses(), rec.keyframe_stamps()
    keys = sorted(kf_pose, key=lambda k: kf_ts[k])
    keyframes = Trajectory(np.array([kf_ts[k] for k in keys], np.int64), np.array([kf_pose[k] for k in keys]))
    points, colors = map_points(rec, prep, model)
    st = jax.device_get(state)
    events = {name: int(v) for name, v in zip(EVENTS, st.events) if int(v)}
    if src.imu_dropped:
        events["imu_samples_dropped"] = src.imu_dropped
    steady = max(wall - (first_chunk_s or 0.0), 1e-9)
    stats = {
        "sequence": seq.name,
        "complete": done == F and r.failure is None,
        "frames_processed": done,
        "failure": r.failure,
        "frames": F,
        "keyframes": len(keys),
        "keyframe_ratio": len(keys) / max(done, 1),
        "wall_s": wall,
        "fps": done / max(wall, 1e-9),
        "fps_after_first_chunk": (done - min(chunk, done)) / steady if done > chunk else None,
        "timing_s": {"io": src.io_s, "device": r.device_s, "first_chunk_incl_compile": first_chunk_s},
        "timing_ms_per_frame": {"io": 1e3 * src.io_s / max(done, 1), "device": 1e3 * r.device_s / max(done, 1)},
        "timing_ms_keyframe_split": split_frame_times(r.chunk_times),
        "chunk": chunk,
        "device_calls": r.calls,
        "peak_memory_mb": resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024.0,
        "mode": prep.cfg.mode,
        "flow": flow,
        "imu_initialized": bool(st.inertial),
        "imu_init": None if not bool(st.inertial) else {
            "scale": float(st.init_scale), "gravity_rotation_wxyz": np.asarray(st.init_R_w_g).tolist(),
            "bias": np.asarray(st.init_bias).tolist(), "keyframe": int(st.init_key), "static_start": bool(st.init_static)},
        "events": events,
        "messages": rec.messages[:50],
        "relative_pose_factors": len(rec.relative_poses),
        "backend": None if hook is None else hook.stats(),
        "map_points": int(len(points)),
        "input_warnings": dict(getattr(seq.warnings, "counts", {}) or {}),
        "config": dataclasses.asdict(prep.cfg),
    }
    loops = None if hook is None else hook.loops(seq)
    candidates = getattr(hook, "candidates", None)
    return RunResult(traj, keyframes, points, colors, stats, rec.relative_poses, state, loops,
                     None if candidates is None else candidates(seq))
