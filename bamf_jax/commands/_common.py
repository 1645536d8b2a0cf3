"""Helpers shared by the SLAM subcommands (no JAX at import)."""

from __future__ import annotations

import os
import signal
import sys
from pathlib import Path

# Exit status of a command ended by a signal: 128 + the signal number, as a shell reports it.
EXIT_SIGINT, EXIT_SIGTERM = 128 + signal.SIGINT, 128 + signal.SIGTERM


class Interrupted(BaseException):
    """SIGINT or SIGTERM, raised where the program is (a BaseException like KeyboardInterrupt,
    so that every ``except BaseException`` cleanup of the atomic writers runs and removes its
    temporary files). ``bamf`` turns it into exit status 128 + signum, without a traceback."""

    def __init__(self, signum: int):
        super().__init__(signal.Signals(signum).name)
        self.signum = int(signum)

    @property
    def exit_code(self) -> int:
        return 128 + self.signum


def abort(prog: str, signum: int, kept: str = "nothing of this run was published") -> None:
    """End the process at once (a second SIGINT/SIGTERM): the temporary files in flight are
    removed, a line says so and what is ``kept``, and the exit status is 128 + signum.
    ``os._exit`` unwinds nothing, so no exception is raised inside XLA or its callbacks (where a
    raise was swallowed, or, during a compile, ended in a segmentation fault)."""
    from bamf_jax.io._atomic import remove_temporaries

    gone = remove_temporaries()
    what = f"{len(gone)} temporary file(s) removed" if gone else "no temporary files were left"
    try:
        sys.stdout.flush()
        sys.stderr.write(f"\n{prog}: second {signal.Signals(signum).name}: exiting now; {what}; {kept}\n")
        sys.stderr.flush()
    finally:
        os._exit(128 + int(signum))


_ARMED = {"signum": None}  # a signal has been seen (by either handler): the next one aborts


def _raise_interrupted(signum, frame):
    if _ARMED["signum"] is not None:
        abort("bamf", signum)
    _ARMED["signum"] = int(signum)
    raise Interrupted(signum)


class signals_raise:
    """Context: SIGINT and SIGTERM raise :class:`Interrupted` (by default SIGTERM kills the
    process without running any cleanup, which left ``bamf synth``'s temporary folder behind).
    A no-op outside the main thread, where Python cannot install handlers."""

    def __enter__(self):
        self._old = {}
        if _main_thread():
            for s in (signal.SIGINT, signal.SIGTERM):
                self._old[s] = signal.signal(s, _raise_interrupted)
        return self

    def __exit__(self, *exc):
        for s, h in self._old.items():
            signal.signal(s, h)
        _ARMED["signum"] = None  # the command is over: the next signal is a first one again
        return False


class StopFlag:
    """Context: the first SIGINT/SIGTERM only sets a flag that the command's loop polls between
    device calls (``bamf_jax.slam.run(stop=...)``, ``bamf_jax.train.train(stop=...)``, ``bamf
    synth``'s frame loop), so nothing is raised inside XLA or its callbacks and the work done so
    far is kept (a partial result, a checkpoint) or, where nothing can be kept, removed; a
    second signal ends the process at once (``abort``). ``after`` and ``then`` finish the first
    signal's line ("stopping after {after} and {then}"); ``kept`` is what the abort line says
    survives (the loop may update it as it goes, e.g. the last checkpoint written)."""

    def __init__(self, prog: str, after: str = "this frame", then: str = "writing the partial result",
                 kept: str = "nothing of this run was published"):
        self.prog, self.after, self.then, self.kept = prog, after, then, kept
        self.signum: int | None = None

    def __call__(self) -> bool:
        return self.signum is not None

    def check(self) -> None:
        """Raise :class:`Interrupted` if a signal was seen (a loop with nothing to keep: the
        atomic writers' cleanup removes what it wrote)."""
        if self.signum is not None:
            raise Interrupted(self.signum)

    @property
    def exit_code(self) -> int:
        return 0 if self.signum is None else 128 + self.signum

    def _handle(self, signum, frame):
        if self.signum is not None or _ARMED["signum"] is not None:
            abort(self.prog, signum, self.kept)
        self.signum = _ARMED["signum"] = int(signum)
        print(f"\n{self.prog}: {signal.Signals(signum).name}: stopping after {self.after} and {self.then} "
              "(send it again to abort now)", file=sys.stderr, flush=True)

    def __enter__(self):
        self._old, self._armed = {}, _ARMED["signum"]
        if _main_thread():
            for s in (signal.SIGINT, signal.SIGTERM):
                self._old[s] = signal.signal(s, self._handle)
        return self

    def __exit__(self, *exc):
        for s, h in self._old.items():
            signal.signal(s, h)
        _ARMED["signum"] = self._armed
        return False


def _main_thread() -> bool:
    import threading

    return threading.current_thread() is threading.main_thread()


def enable_compilation_cache() -> Path:
    """JAX's persistent compilation cache (``BAMF_JAX_CACHE`` or ``~/.cache/bamf_jax/xla``):
    the first run compiles (about a minute on a 2-core CPU), later runs load the executables."""
    import jax

    d = Path(os.environ.get("BAMF_JAX_CACHE", Path.home() / ".cache" / "bamf_jax" / "xla"))
    d.mkdir(parents=True, exist_ok=True)
    jax.config.update("jax_compilation_cache_dir", str(d))
    jax.config.update("jax_persistent_cache_min_compile_time_secs", 0.5)
    return d


def parse_size(text: str, option: str = "--image-size") -> tuple[int, int]:
    try:
        w, h = (int(x) for x in text.lower().split("x"))
    except ValueError:
        raise ValueError(f"{option} {text!r}: expected WIDTHxHEIGHT, e.g. 512x384") from None
    return w, h


def parse_cameras(text: str, option: str = "--cameras") -> tuple[int, ...]:
    """``0,1,3,4`` → (0, 1, 3, 4): calibration camera indices, distinct, >= 0."""
    try:
        cams = tuple(int(x) for x in text.split(","))
    except ValueError:
        raise ValueError(f"{option} {text!r}: expected camera indices separated by commas, e.g. 0,1") from None
    if any(c < 0 for c in cams) or len(set(cams)) != len(cams):
        raise ValueError(f"{option} {text!r}: indices must be distinct and >= 0")
    return cams


def publish_outputs(out: Path, overwrite: bool, write) -> dict[str, Path]:
    """Write a run's outputs as one set: ``write(tmp) -> {name: path in tmp}`` fills a temporary
    sibling of ``out``, which then replaces ``out`` by one rename (``io._atomic.atomic_dir``).
    A failure (disk full, a signal) leaves the previous set untouched and no temporary folder.
    Returns the published paths."""
    from bamf_jax.io._atomic import atomic_dir

    with atomic_dir(out, overwrite=overwrite) as tmp:
        paths = write(tmp)
    return {name: out / Path(p).relative_to(tmp) for name, p in paths.items()}


def write_run(result, out: Path, ground_truth=None, title: str = "") -> dict[str, Path]:
    """A run's outputs (``io.write_outputs``) and its picture, ``trajectory.png``
    (``eval.plots.plot_run``: top view and height, keyframes, loops, the ground truth when known)."""
    from bamf_jax.eval.plots import plot_run
    from bamf_jax.io import write_outputs

    paths = write_outputs(result, out)
    if len(result.trajectory) > 1:
        paths["trajectory.png"] = Path(out) / "trajectory.png"
        plot_run(paths["trajectory.png"], result.trajectory, result.keyframes, ground_truth, result.loops, title)
    return paths


def print_summary(result, paths, gt=None) -> None:
    """What a run measured, and where its outputs are."""
    s = result.stats
    done = s.get("frames_processed", s["frames"])
    # A partial run (a signal, --max-frames, a failure) counts the frames that ran, of how many.
    frames = f"{s['frames']}" if done == s["frames"] else f"{done} of {s['frames']} (partial)"
    print(f"frames {frames}, keyframes {s['keyframes']} (ratio {s['keyframe_ratio']:.2f}), "
          f"{s['fps']:.2f} frames/s, peak memory {s['peak_memory_mb']:.0f} MB")
    t = s["timing_ms_per_frame"]
    print("ms per frame: " + ", ".join(f"{k} {v:.1f}" for k, v in t.items()))
    sp = s.get("timing_ms_keyframe_split")
    if sp:
        print(f"ms per keyframe {sp['keyframe']:.1f}, per other frame {sp['non_keyframe']:.1f} "
              f"(fitted to the wall times of {sp['chunks']} device calls after the first)")
    if s.get("imu_initialized"):
        i = s["imu_init"]
        # ``keyframe`` is the frame index of the keyframe where the initialisation ran.
        print(f"IMU initialised at frame {i['keyframe']}: scale {i['scale']:.4f}, static start {i['static_start']}")
    elif s["mode"] == "vio":
        why = ", ".join(f"{k} {v}" for k, v in sorted(s["events"].items()) if k.startswith("imu_init"))
        if not why:
            why = f"{s['keyframes']} keyframes; the initialisation needs {s['config']['imu_init_keyframes']}"
        print(f"IMU not initialised ({why}): the trajectory is visual only")
    if s["events"]:
        print("events: " + ", ".join(f"{k} {v}" for k, v in sorted(s["events"].items())))
    b = s.get("backend")
    if b:
        rej = ", ".join(f"{k} {v}" for k, v in sorted(b["loops_rejected"].items())) or "none"
        bt = b["timing_s"]
        by = ", ".join(f"{k} {v}" for k, v in b.get("loops_accepted_by_detector", {}).items())
        print(f"backend: {b['loops_accepted']} loops accepted ({by}) of {b['loop_candidates']} candidates (rejected: {rej}); "
              f"{b['ba_calls']} semi-pose-graph BAs over up to {b['keyframes_stored']} keyframes; seconds: "
              + ", ".join(f"{k} {v:.1f}" for k, v in bt.items())
              + f"; store {b['store_bytes_per_keyframe'] / 1024:.0f} KiB per keyframe")
        last = (b.get("ba_calls_detail") or [{}])[-1]
        if b.get("final_scale", 1.0) != 1.0:
            print(f"backend: map scale from the IMU of the whole run {b['final_scale']:.5f} "
                  f"(σ {last.get('scale_sigma', float('nan')):.5f}), applied")
        elif b.get("final_scale_rejected"):
            r = b["final_scale_rejected"]
            print(f"backend: map scale from the IMU {r['scale']:.5f} not applied: σ {r['sigma']:.5f} above the bound "
                  "(the IMU barely observes it on this run)")
    for name, p in paths.items():
        print(f"  {name:<15} {p}")
