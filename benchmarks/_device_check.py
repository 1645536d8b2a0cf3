"""The driver behind ``benchmarks/device_check.sh``: every device figure in one prepared run.

Cases (``CASES``, in priority order):

* ``step_*``: one sequence through ``bamf_jax.slam.run`` (the jitted ``scan_frames`` in chunks of
  16, what ``bamf run`` does), VIO, with the RFT network (random weights, Flax's default init:
  timing does not depend on the values) or DIS (the classical provider, OpenCV on the host), on
  the TUM-VI stereo rig at 440x440 and the Hilti 2022 4-camera rig at 512x384 (the paper's
  sizes), 8 s of frames at 20 Hz. Figures: ``fps`` after the first chunk;
  ``keyframe_ms`` / ``non_keyframe_ms`` as ``bamf run`` writes them to stats.json (a
  least-squares fit over the chunks' wall times, ``slam.report.split_frame_times``; the fit's
  residual is in ``keyframe_split``); ``compile_s`` (tracing, lowering and XLA compilation of
  the chunk program); peak device memory.
* ``batch_*``: ``bamf_jax.slam.run_batch`` over B copies of one sequence (the keyframe
  scheduler: the cheap part of each frame under vmap, the keyframe work in slots), B = 1, 8, 32,
  64, oracle and RFT flow, 128x128 and 256x256, 1.2 s of frames (24) in chunks of 8:
  ``seq_frames_per_s``, sequence-frames per second after the first chunk, summed over the
  lanes. One job (process, row) per B.
* ``train_*``: the training step at DROID's 384x512, 7-frame clips, 15 iterations, 24 edges,
  batch 1, 5 timed steps (``benchmarks/bench_train.py``'s measurement, called as a function).

How the time is spent: compilation dominates (21 programs, one to three minutes each on one
core; the time plan is in device_check.sh). So jobs run as parallel processes, up to ``--jobs``
(default half the cores, at most 8) compiling at once: each traces and compiles its program
ahead of time (``jit(...).lower(...).compile()`` on abstract shapes, no device memory), then
takes the device lock (one job measures at a time, the others keep compiling) and runs; the
run finds the compiled program in jit's caches (``first_chunk_s``: well under a second when it
did). Under the lock a job first runs two chunks (dry run: one) of its run as a warm-up (``warmup_s``: the
run loop's host side compiles its small eager ops on first use), then the measured run, which
holds the device at most ``measure_s`` (then it stops after the current chunk: ``complete``
false). A job starts only while the time left (``--deadline-s``) covers its
``min_s``; at the deadline every process still running is killed. A job that did not start,
ran out of time or failed still gets its row (``status`` skipped / timeout / error, figures
null, ``error`` says why).

Rows: one JSON line per job in ``OUT/device_check.jsonl``, each with every field of
``FIELDS[kind]`` (``null`` where a figure does not exist, e.g. device memory on the CPU, where
``memory_stats()`` is None: ``peak_device_memory_source`` says why). Peak memory is the job's
process's (one program each). Each process's stderr: ``OUT/logs/JOB.stderr``.

``--dry-run``: the same cases at the smallest sizes the RFT network takes (128x128; Hilti
160x128), small capacities (``DRY_SLAM``: window 3, 16 edges), 0.8 s sequences (17 frames) in
chunks of 4 (run_batch: 4 frames in chunks of 2; the 256x256 cases at 128x128 too, so they reuse
the 128x128 programs: ``program_of``), B = 1, 2, two training steps at 128x128 with 3-frame
clips and one iteration; runs hold the device at most 20 s; on any platform; with one job at a
time (its default) every job runs in one process.

    python benchmarks/_device_check.py --out OUT [--dry-run] [--deadline-s 450] [--jobs N] [--only step_]
    python benchmarks/_device_check.py --list-fields
    python benchmarks/_device_check.py --check OUT/device_check.jsonl   # every row has every field
"""

from __future__ import annotations

import argparse
import contextlib
import dataclasses
import functools
import json
import os
import platform
import resource
import shutil
import subprocess
import sys
import tempfile
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
LOG = "device_check.jsonl"

# Fields of every row: what ran, where, and how it ended.
COMMON = (
    "case", "kind", "status", "error", "dry_run", "run_id", "date", "commit",
    "device", "device_kind", "platform", "device_count", "gpu_name",
    "jax_version", "jaxlib_version", "flax_version", "python",
    "jobs", "case_wall_s", "device_wait_s", "compilation_cache_entries_at_start",
    "peak_device_memory_mb", "peak_device_memory_source", "peak_rss_mb", "load_avg",
)
FIELDS = {
    "step": COMMON + (
        "rig", "size", "flow", "mode", "duration_s", "frames", "chunk", "keyframes",
        "fps", "fps_incl_first_chunk", "keyframe_ms", "non_keyframe_ms", "keyframe_split",
        "compile_s", "warmup_s", "first_chunk_s", "host_io_s", "complete",
    ),
    "batch": COMMON + (
        "rig", "size", "flow", "mode", "duration_s", "frames", "chunk", "batch",
        "seq_frames_per_s", "seq_frames_per_s_incl_first_chunk", "compile_s", "warmup_s", "first_chunk_s", "host_io_s",
        "complete", "keyframe_slots", "keyframe_rounds", "slot_occupancy",
    ),
    "train": COMMON + (
        "size", "clip_frames", "iters", "edges", "batch", "reps",
        "steps_per_s", "best_steps_per_s", "step_s", "compile_s", "compile_s_cached", "xla_buffers_mb", "clip_render_s",
        "loss",
    ),
}
STATUSES = ("ok", "skipped", "timeout", "error")

# The dry run's capacities (those of tests/flow/test_rft_flow.py's smoke run): the CPU runs the
# same code paths in seconds instead of minutes.
DRY_SLAM = {"window": 3, "fixed_priors": 1, "edge_capacity": 16, "imu_init_keyframes": 4}


@dataclasses.dataclass(frozen=True)
class Case:
    """One case. ``min_s``: the time a job of it needs on the device (setup, compilation, run;
    an estimate, see device_check.sh); a job starts only while the time left covers it.
    ``measure_s``: the most a measured run may take: it stops after the chunk that passes it
    (``stop``: a partial run, ``complete`` false, its figures over the frames done); a process
    that holds the device ``KILL_GRACE_S`` longer (the warm-up included) is killed.
    ``budget_s``: the most a job's process may run (waiting for the device included).
    ``dry_*``: the same in the dry run."""

    name: str
    kind: str
    full: dict
    dry: dict
    min_s: float
    measure_s: float = 45.0
    budget_s: float = 420.0
    dry_measure_s: float = 20.0
    dry_budget_s: float = 900.0  # a cold compilation cache on the 2-core CPU: several minutes per program

    def measure(self, dry: bool) -> float:
        return self.dry_measure_s if dry else self.measure_s

    def params(self, dry: bool) -> dict:
        return self.dry if dry else self.full

    def jobs(self, dry: bool) -> list[Job]:
        """Its jobs: one per batch size for ``batch``, else one."""
        if self.kind == "batch":
            return [Job(self, b) for b in self.params(dry)["batches"]]
        return [Job(self, None)]

    def row_names(self, dry: bool) -> list[str]:
        """The names of the rows this case writes (one per job)."""
        return [j.name for j in self.jobs(dry)]


@dataclasses.dataclass(frozen=True)
class Job:
    """One program to compile and measure, one row: a case, and B for run_batch."""

    case: Case
    batch: int | None

    @property
    def name(self) -> str:
        return self.case.name if self.batch is None else f"{self.case.name}_b{self.batch}"

    def min_s(self) -> float:
        return self.case.min_s


# full run, dry run: the warm-up's two chunks and the measured run's last one fit
KILL_GRACE_S = {False: 180.0, True: 600.0}


def _step(rig, flow, size, duration_s, chunk=16, slam=None):
    return {"rig": rig, "flow": flow, "size": size, "duration_s": duration_s, "chunk": chunk, "mode": "vio",
            "slam": slam or {}}


def _batch(flow, size, batches, duration_s, chunk=8, slam=None):
    return {"rig": "tumvi", "flow": flow, "size": size, "batches": batches, "duration_s": duration_s, "chunk": chunk,
            "mode": "vio", "slam": slam or {}}


_TRAIN_DRY = {"size": (128, 128), "clip_frames": 3, "iters": 1, "edges": None, "batch": 1, "reps": 1}
CASES = (
    Case("step_rft_tumvi", "step", _step("tumvi", "rft", (440, 440), 8.0),
         _step("tumvi", "rft", (128, 128), 0.8, 4, DRY_SLAM), min_s=120),
    Case("step_rft_hilti", "step", _step("hilti2022_4cam", "rft", (512, 384), 8.0),
         _step("hilti2022_4cam", "rft", (160, 128), 0.8, 4, DRY_SLAM), min_s=140),
    Case("step_dis_tumvi", "step", _step("tumvi", "classical", (440, 440), 8.0),
         _step("tumvi", "classical", (128, 128), 0.8, 4, DRY_SLAM), min_s=100),
    Case("step_dis_hilti", "step", _step("hilti2022_4cam", "classical", (512, 384), 8.0),
         _step("hilti2022_4cam", "classical", (160, 128), 0.8, 4, DRY_SLAM), min_s=120),
    Case("train_512x384_7f", "train",
         {"size": (512, 384), "clip_frames": 7, "iters": 15, "edges": 24, "batch": 1, "reps": 5}, _TRAIN_DRY,
         min_s=180, measure_s=90),
    Case("batch_oracle_128", "batch", _batch("oracle", (128, 128), (1, 8, 32, 64), 1.2),
         _batch("oracle", (128, 128), (1, 2), 0.15, 2, DRY_SLAM), min_s=90),
    Case("batch_rft_256", "batch", _batch("rft", (256, 256), (1, 8, 32, 64), 1.2),
         _batch("rft", (128, 128), (1, 2), 0.15, 2, DRY_SLAM), min_s=100),
    Case("batch_rft_128", "batch", _batch("rft", (128, 128), (1, 8, 32, 64), 1.2),
         _batch("rft", (128, 128), (1, 2), 0.15, 2, DRY_SLAM), min_s=90),
    Case("batch_oracle_256", "batch", _batch("oracle", (256, 256), (1, 8, 32, 64), 1.2),
         _batch("oracle", (128, 128), (1, 2), 0.15, 2, DRY_SLAM), min_s=90),
)


def required_fields(kind: str) -> tuple[str, ...]:
    return FIELDS[kind]


def selected(only: list[str] | None) -> list[Case]:
    """The cases whose name starts with one of ``only`` (all of them for None)."""
    return [c for c in CASES if not only or any(c.name.startswith(o) for o in only)]


def check_rows(path: str | os.PathLike[str], dry: bool | None = None, only: list[str] | None = None) -> list[str]:
    """Problems in a device_check.jsonl: a row without a required field, an unknown kind or
    status, a (selected) case that wrote no row. Empty when every row is complete."""
    problems, names = [], set()
    lines = [ln for ln in Path(path).read_text().splitlines() if ln.strip()]
    if not lines:
        return [f"{path}: no rows"]
    for k, line in enumerate(lines, 1):
        try:
            row = json.loads(line)
        except json.JSONDecodeError as e:
            problems.append(f"{path}:{k}: not JSON ({e})")
            continue
        kind = row.get("kind")
        if kind not in FIELDS:
            problems.append(f"{path}:{k}: unknown kind {kind!r}")
            continue
        missing = [f for f in FIELDS[kind] if f not in row]
        if missing:
            problems.append(f"{path}:{k} ({row.get('case')}): missing {', '.join(missing)}")
        if row.get("status") not in STATUSES:
            problems.append(f"{path}:{k} ({row.get('case')}): status {row.get('status')!r} not in {STATUSES}")
        names.add(row.get("case"))
        if dry is None:
            dry = bool(row.get("dry_run"))
    for c in selected(only):
        for n in c.row_names(bool(dry)):
            if n not in names:
                problems.append(f"{path}: no row for case {n}")
    return problems


# ---------------------------------------------------------------------------------------------
# child side: cases in this process (imports JAX)


def _versions() -> dict:
    import importlib.metadata as md

    import jax

    def v(name):
        try:
            return md.version(name)
        except md.PackageNotFoundError:
            return None

    return {"jax_version": jax.__version__, "jaxlib_version": v("jaxlib"), "flax_version": v("flax"),
            "python": platform.python_version()}


def _device_fields() -> dict:
    import jax

    devs = jax.devices()
    return {"device": str(devs[0]), "device_kind": devs[0].device_kind, "platform": devs[0].platform,
            "device_count": len(devs), **_versions()}


def _memory() -> dict:
    """Peak memory (device and host) and the host load, right after a run."""
    import jax

    dev = jax.devices()[0]
    try:
        stats = dev.memory_stats()
    except Exception as e:  # a backend without the call
        stats, why = None, f"unavailable on {dev.platform}: memory_stats() raised {type(e).__name__}"
    else:
        why = f"unavailable on {dev.platform}: memory_stats() returned None"
    peak = None if not stats else stats.get("peak_bytes_in_use")
    if peak is None and stats:
        why = f"unavailable on {dev.platform}: memory_stats() has no peak_bytes_in_use"
    return {"peak_device_memory_mb": None if peak is None else peak / 2**20,
            "peak_device_memory_source": why if peak is None else "memory_stats()['peak_bytes_in_use'] of this process",
            "peak_rss_mb": resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024.0,
            # the host's 1-minute load right after the run: other jobs compile meanwhile, and
            # DIS and the frame reading run on the host
            "load_avg": os.getloadavg()[0]}


@functools.cache
def _sequence(rig: str, size: tuple[int, int], duration_s: float):
    """A synthetic sequence (the demo's: TUM-VI room1 mocap trajectory; ``rig`` swapped in as
    bench_step does), rendered into memory."""
    from bamf_jax.sim import SimConfig, synthesize

    syn = synthesize(dataclasses.replace(SimConfig.demo(duration_s=duration_s, size=size), rig=rig))
    syn.render_all()
    return syn.to_sequence()


def _slam_config(p: dict):
    from bamf_jax.config import SlamConfig

    preset = SlamConfig.tumvi if p["rig"] == "tumvi" else SlamConfig.hilti2022
    return preset(image_size=tuple(p["size"]), mode=p["mode"], **p["slam"])


@functools.cache
def _weights(tmp: str) -> str:
    """Random RFT weights in the format ``bamf convert`` writes (no checkpoint, no torch): Flax's
    default init (kernels LeCun-normal, biases zero) drawn with numpy over ``rft.param_shapes()``;
    ``rft.init_params`` gives the same distribution but runs the network to do it (over a minute
    on the development CPU). Timing does not depend on the values."""
    import jax
    import numpy as np

    from bamf_jax import rft
    from bamf_jax.rft.params import save_params

    rng = np.random.default_rng(0)

    def draw(path, leaf):
        if getattr(path[-1], "key", None) == "kernel":  # (..., fan_in, out): LeCun normal
            return (rng.standard_normal(leaf.shape) / np.sqrt(np.prod(leaf.shape[:-1]))).astype(np.float32)
        return np.zeros(leaf.shape, np.float32)

    params = jax.tree_util.tree_map_with_path(draw, rft.param_shapes())
    return str(save_params(params, Path(tmp) / "rft_random.msgpack"))


def _abstract(tree, lead: tuple[int, ...] = ()):
    """Shapes and dtypes (as ``jax.device_put`` would make them) of a pytree of arrays."""
    import jax

    return jax.tree.map(lambda x: jax.ShapeDtypeStruct(lead + x.shape, jax.dtypes.canonicalize_dtype(x.dtype)), tree)


_COMPILED: dict[str, tuple[str, float]] = {}  # program -> (the job that compiled it here, seconds)


def _compile_once(job: Job, p: dict, compile_fn) -> dict:
    """``compile_s`` of ``job``'s program, compiled by ``compile_fn()`` unless a job before it in
    this process had the same program (the dry run's 128x128 and "256x256" run_batch cases):
    then ``program_of`` names that job and nothing is compiled again."""
    key = json.dumps([job.case.kind, p, job.batch], sort_keys=True)
    if key in _COMPILED:
        name, seconds = _COMPILED[key]
        return {"compile_s": seconds, "program_of": name}
    _COMPILED[key] = (job.name, compile_fn())
    return {"compile_s": _COMPILED[key][1]}


def _precompile(seq, built, flow: str, chunk: int, batch: int | None) -> float:
    """Trace, lower and compile the chunk program that ``slam.run`` (``batch`` None) or
    ``slam.run_batch`` (``batch`` lanes) will call, from abstract shapes (no device memory);
    the run then finds it in jit's caches. Seconds."""
    import jax
    import jax.numpy as jnp

    from bamf_jax.slam.inputs import FrameSource, stack_frames
    from bamf_jax.slam.pipeline import init_state
    from bamf_jax.slam.run import chunk_program
    from bamf_jax.slam.schedule import default_slots

    t = time.perf_counter()
    model, params, prep = built
    src = FrameSource(seq, model, prep, oracle=flow == "oracle", frames=len(seq))
    per_lane = stack_frames([src.frame(k) for k in range(chunk)])
    first = jax.tree.map(lambda x: x[0], per_lane)
    if batch is None:
        state = jax.eval_shape(lambda: init_state(model, params, first))
    else:  # as the run loop stacks the lanes' states
        state = jax.eval_shape(lambda: jax.tree.map(lambda *x: jnp.stack(x), *[init_state(model, params, first)] * batch))
    frames = _abstract(per_lane, () if batch is None else (batch,))
    # run_batch's program: the keyframe scheduler with the platform's default slots and rounds
    program = chunk_program(False, False) if batch is None else chunk_program(
        True, False, *default_slots(batch, jax.local_devices()[0].platform))
    program.lower(model, params, state, frames).compile()
    return time.perf_counter() - t


def _precompile_train(p: dict) -> float:
    """The training step that ``bench_train._child`` compiles, from inputs of the same shapes,
    into the persistent compilation cache (its own compile then loads it). Seconds."""
    import jax
    import numpy as np

    from bamf_jax import rft
    from bamf_jax.train import TrainConfig, make_optimizer, make_train_step, sample_clip, stack, training_rig
    from bamf_jax.train.step import init_opt_state

    t = time.perf_counter()
    # bench_train._child's configuration (steps=1000: the optimiser's schedule is in the program)
    cfg = TrainConfig(size=tuple(p["size"]), n_frames=p["clip_frames"], iters=p["iters"], batch=p["batch"], steps=1000,
                      edge_capacity=p["edges"])
    opt = make_optimizer(cfg)
    # zeros of the params' shapes: the same program as for init_params' values, without running
    # the network to initialise (a minute on the development CPU)
    params = jax.tree.map(lambda x: jax.numpy.zeros(x.shape, x.dtype), rft.param_shapes())
    state = init_opt_state(opt, params)
    batch = jax.tree.map(jax.numpy.asarray, stack([sample_clip(cfg, 0)] * cfg.batch))
    make_train_step(cfg, training_rig(cfg), opt).lower(params, state, batch, np.float32(cfg.lr)).compile()
    return time.perf_counter() - t


class _Device:
    """The device lock (one job measures at a time; the others compile meanwhile) and the
    marker that tells the parent a job has compiled."""

    def __init__(self, state_dir: str | None, dry: bool, parallel: bool):
        self.dir, self.dry, self.parallel, self.wait_s = state_dir, dry, parallel, 0.0

    def compiled(self, job: Job) -> None:
        if self.dir is not None:
            Path(self.dir, f"{job.name}.compiled").touch()

    def measuring(self, job: Job) -> None:
        """Mark ``job`` as holding the device (the parent kills it ``KILL_GRACE_S`` after its
        ``measure_s``)."""
        if self.dir is not None:
            Path(self.dir, f"{job.name}.measuring").touch()

    def stop_after(self, job: Job):
        """The ``stop`` callback for the run loop: true after ``measure_s`` (from now), but not
        before one chunk after the first ran."""
        t_end, polls = time.perf_counter() + job.case.measure(self.dry), [0]

        def stop() -> bool:  # polled after each chunk
            polls[0] += 1
            return polls[0] >= 2 and time.perf_counter() > t_end

        return stop

    @contextlib.contextmanager
    def held(self):
        if self.dir is None:
            yield
            return
        import fcntl

        t = time.perf_counter()
        with open(Path(self.dir, "device.lock"), "a") as f:
            fcntl.flock(f, fcntl.LOCK_EX)
            self.wait_s += time.perf_counter() - t
            try:
                yield
            finally:
                fcntl.flock(f, fcntl.LOCK_UN)


WARMUP_CHUNKS = {False: 2, True: 1}  # full run, dry run


def _warmup(run, dry: bool) -> float:
    """``run(stop=...)`` for its first ``WARMUP_CHUNKS`` chunks, seconds. The run loop's host
    side (records, checks, the trajectory filler) runs small eager JAX ops, each compiled on
    first use (about 160 in a run_batch of B = 1 on the CPU): this compiles them, so that the
    measured run that follows is the steady state (on the CPU the first run of a job came out
    at a third of the second's throughput without it). Same sequence, same B: the same shapes."""
    polls = [0]

    def stop() -> bool:
        polls[0] += 1
        return polls[0] >= WARMUP_CHUNKS[dry]

    t = time.perf_counter()
    run(stop=stop)
    return time.perf_counter() - t


def _job_step(job: Job, p: dict, tmp: str, dev: _Device) -> dict:
    from bamf_jax import slam

    seq = _sequence(p["rig"], tuple(p["size"]), p["duration_s"])
    cfg = _slam_config(p)
    built = slam.build(seq, cfg, p["flow"], _weights(tmp) if p["flow"] == "rft" else None)
    compiled = _compile_once(job, p, lambda: _precompile(seq, built, p["flow"], p["chunk"], None))
    dev.compiled(job)
    with dev.held():
        dev.measuring(job)
        warmup_s = _warmup(lambda stop: slam.run(seq, cfg, flow=p["flow"], progress=False, chunk=p["chunk"],
                                                 model_params=built, stop=stop), dev.dry)
        stop = dev.stop_after(job)
        res = slam.run(seq, cfg, flow=p["flow"], progress=False, chunk=p["chunk"], model_params=built, stop=stop)
        mem = _memory()
    st = res.stats
    split = st["timing_ms_keyframe_split"]
    return {"rig": p["rig"], "size": list(p["size"]), "flow": p["flow"], "mode": p["mode"], "duration_s": p["duration_s"],
            "frames": st["frames_processed"], "chunk": p["chunk"], "keyframes": st["keyframes"],
            "fps": st["fps_after_first_chunk"], "fps_incl_first_chunk": st["fps"],
            "keyframe_ms": None if split is None else split["keyframe"],
            "non_keyframe_ms": None if split is None else split["non_keyframe"], "keyframe_split": split,
            "warmup_s": warmup_s, "first_chunk_s": st["timing_s"]["first_chunk_incl_compile"],
            "host_io_s": st["timing_s"]["io"], "complete": st["complete"], **compiled, **mem}


def _job_batch(job: Job, p: dict, tmp: str, dev: _Device) -> dict:
    from bamf_jax import slam

    B = job.batch
    seq = _sequence(p["rig"], tuple(p["size"]), p["duration_s"])
    cfg = _slam_config(p)
    weights = _weights(tmp) if p["flow"] == "rft" else None
    compiled = _compile_once(job, p, lambda: _precompile(seq, slam.build(seq, cfg, p["flow"], weights), p["flow"],
                                                         p["chunk"], B))
    dev.compiled(job)

    def run(stop):
        return slam.run_batch([seq] * B, cfg, flow=p["flow"], weights=weights, progress=False, chunk=p["chunk"], stop=stop)

    with dev.held():
        dev.measuring(job)
        warmup_s = _warmup(run, dev.dry)
        results = run(dev.stop_after(job))
        mem = _memory()
    st = [r.stats for r in results]
    steady = [s["fps_after_first_chunk"] for s in st]
    return {"rig": p["rig"], "size": list(p["size"]), "flow": p["flow"], "mode": p["mode"], "duration_s": p["duration_s"],
            "frames": len(seq), "chunk": p["chunk"], "batch": B,
            "seq_frames_per_s": None if None in steady else float(sum(steady)),
            "seq_frames_per_s_incl_first_chunk": st[0]["batch"]["frames_per_s_total"], "warmup_s": warmup_s,
            "first_chunk_s": st[0]["timing_s"]["first_chunk_incl_compile"],
            "host_io_s": float(sum(s["timing_s"]["io"] for s in st)), "complete": all(s["complete"] for s in st),
            **{k: st[0]["batch"].get(k) for k in ("keyframe_slots", "keyframe_rounds", "slot_occupancy")},
            **compiled, **mem}


def _job_train(job: Job, p: dict, tmp: str, dev: _Device) -> dict:
    sys.path.insert(0, str(ROOT / "benchmarks"))
    from bench_train import _child

    # compiled ahead (while another job measures) only when jobs run in parallel: bench_train
    # traces it again (and loads it from the persistent cache), which one job at a time need not
    precompile_s = _precompile_train(p) if dev.parallel else None
    dev.compiled(job)
    W, H = p["size"]
    with dev.held():  # bench_train's own compile loads the program from the persistent cache
        dev.measuring(job)  # (no stop callback here: ``reps`` steps)
        r = _child(f"{W}x{H}", p["clip_frames"], p["iters"], p["batch"], p["reps"], p["edges"])
        mem = _memory()
    return {"size": [W, H], "clip_frames": p["clip_frames"], "iters": p["iters"], "edges": r["edges"], "batch": p["batch"],
            "reps": p["reps"], "steps_per_s": r["steps_per_s"], "best_steps_per_s": r["best_steps_per_s"],
            "step_s": r["step_s"], "compile_s": r["compile_s"] if precompile_s is None else precompile_s,
            "compile_s_cached": None if precompile_s is None else r["compile_s"],
            "xla_buffers_mb": r["xla_buffers_mb"], "clip_render_s": r["clip_render_s"], "loss": r["loss"], **mem}


def child(jobs: list[Job], dry: bool, log: Path, common: dict, state_dir: str | None) -> int:
    """Run ``jobs`` here, one after the other, appending a row each to ``log``. A job that
    raises (e.g. out of device memory) gets an error row; the next one runs."""
    from bamf_jax.commands._common import enable_compilation_cache

    cache = enable_compilation_cache()
    entries = sum(1 for _ in cache.iterdir())
    devf = _device_fields()
    dev = _Device(state_dir, dry, parallel=common.get("jobs", 1) > 1)
    rc = 0
    run = {"step": _job_step, "batch": _job_batch, "train": _job_train}
    with tempfile.TemporaryDirectory() as tmp:
        for job in jobs:
            t0, dev.wait_s = time.perf_counter(), 0.0
            row = {k: None for k in FIELDS[job.case.kind]}
            row.update(common)
            row.update(devf)
            row.update({"case": job.name, "kind": job.case.kind, "status": "ok", "error": None, "dry_run": dry,
                        "batch": job.batch} if job.batch is not None else
                       {"case": job.name, "kind": job.case.kind, "status": "ok", "error": None, "dry_run": dry})
            try:
                row.update(run[job.case.kind](job, job.case.params(dry), tmp, dev))
            except Exception as e:
                import traceback

                traceback.print_exc()
                rc = 1
                row.update({"status": "error", "error": f"{type(e).__name__}: {str(e)[:1000]}", **_memory()})
            dev.compiled(job)  # (also after a failure: the parent counts compiling jobs by these)
            row.update({"compilation_cache_entries_at_start": entries, "device_wait_s": dev.wait_s,
                        "case_wall_s": time.perf_counter() - t0,
                        "date": time.strftime("%Y-%m-%d %H:%M:%S UTC", time.gmtime())})
            with open(log, "a") as f:
                f.write(json.dumps(row) + "\n")
            print(_summary(row), flush=True)
    print(f"distributions imported: {' '.join(_imported())}", file=sys.stderr)  # what device_check.sh must install
    return rc


def _imported() -> list[str]:
    import importlib.metadata as md

    dists = md.packages_distributions()
    return sorted({d for m in list(sys.modules) for d in dists.get(m.split(".")[0], [])})


def _summary(row: dict) -> str:
    def f(x, fmt="{:.1f}"):
        return "-" if x is None else fmt.format(x)

    head = f"[{row['case']}] {row['status']}"
    if row["status"] != "ok":
        return f"{head}: {row.get('error')}"
    mem = f"device memory {f(row.get('peak_device_memory_mb'), '{:.0f}')} MB"
    tail = (f"compile {f(row.get('compile_s'))} s, {mem}, waited {f(row.get('device_wait_s'), '{:.0f}')} s, "
            f"{f(row.get('case_wall_s'), '{:.0f}')} s")
    if row["kind"] == "step":
        return (f"{head}: {f(row['fps'])} fps, keyframe {f(row['keyframe_ms'])} ms, other {f(row['non_keyframe_ms'])} ms, "
                f"first chunk {f(row['first_chunk_s'])} s, {tail}")
    if row["kind"] == "batch":
        return f"{head}: {f(row['seq_frames_per_s'])} sequence-frames/s, first chunk {f(row['first_chunk_s'])} s, {tail}"
    return f"{head}: {f(row['steps_per_s'], '{:.3f}')} steps/s, {tail}"


# ---------------------------------------------------------------------------------------------
# parent side: no JAX here (on a GPU the parent would hold memory the children need)


def _commit() -> str | None:
    try:
        r = subprocess.run(["git", "rev-parse", "--short", "HEAD"], cwd=ROOT, capture_output=True, text=True, timeout=10,
                           check=False)
    except (OSError, subprocess.TimeoutExpired):
        return None
    return r.stdout.strip() or None


def _gpu_name() -> str | None:
    try:
        r = subprocess.run(["nvidia-smi", "--query-gpu=name", "--format=csv,noheader"], capture_output=True, text=True,
                           timeout=20, check=False)
    except (OSError, subprocess.TimeoutExpired):
        return None
    return r.stdout.strip().splitlines()[0] if r.returncode == 0 and r.stdout.strip() else None


def _placeholder(job: Job, dry: bool, common: dict, status: str, error: str, wall: float | None) -> dict:
    """The row of a job that did not write its own (skipped, killed, crashed): every field, nulls."""
    row = {k: None for k in FIELDS[job.case.kind]}
    row.update(common)
    row.update({"case": job.name, "kind": job.case.kind, "status": status, "error": error, "dry_run": dry,
                "case_wall_s": wall, "date": time.strftime("%Y-%m-%d %H:%M:%S UTC", time.gmtime())})
    if job.batch is not None:
        row["batch"] = job.batch
    return row


def _this_run(log: Path, run_id: str) -> list[dict]:
    rows = [json.loads(ln) for ln in (log.read_text().splitlines() if log.exists() else []) if ln.strip()]
    return [r for r in rows if r.get("run_id") == run_id]


@dataclasses.dataclass
class _Proc:
    jobs: list[Job]
    popen: subprocess.Popen
    t0: float
    budget: float
    stderr: Path
    stderr_file: object


def _finish(proc: _Proc, log: Path, dry: bool, common: dict, status: str, err: str | None) -> None:
    """Rows for whichever of ``proc``'s jobs did not write theirs."""
    proc.stderr_file.close()
    done = {r["case"] for r in _this_run(log, common["run_id"])}
    if status == "ok" and proc.popen.returncode:
        tail = proc.stderr.read_text()[-1500:] if proc.stderr.exists() else ""
        status, err = "error", f"exit {proc.popen.returncode}: {tail.strip()}"
    rows = [_placeholder(j, dry, common, status if status != "ok" else "error", err or "the job wrote no row",
                         time.monotonic() - proc.t0) for j in proc.jobs if j.name not in done]
    with open(log, "a") as f:
        f.writelines(json.dumps(r) + "\n" for r in rows)
    for r in rows:
        print(_summary(r), flush=True)


WAITING = 4  # processes that have compiled and wait for the device, beyond the --jobs compiling ones


def orchestrate(out: Path, dry: bool, deadline_s: float, jobs: int, only: list[str] | None) -> int:
    out.mkdir(parents=True, exist_ok=True)
    (out / "logs").mkdir(exist_ok=True)
    log = out / LOG
    run_id = f"{time.strftime('%Y%m%dT%H%M%S', time.gmtime())}-{os.getpid()}"
    common = {"commit": _commit(), "gpu_name": _gpu_name(), "jobs": jobs, "run_id": run_id}
    t_end = time.monotonic() + deadline_s
    state_dir = tempfile.mkdtemp(prefix="bamf_device_check_")
    env = {**os.environ, "PYTHONPATH": os.pathsep.join(filter(None, [str(ROOT), os.environ.get("PYTHONPATH")])),
           "BAMF_DEVICE_CHECK_COMMON": json.dumps(common), "BAMF_DEVICE_CHECK_STATE": state_dir}
    if jobs > 1:  # several processes share the device: none may take most of its memory up front
        env["XLA_PYTHON_CLIENT_PREALLOCATE"] = "false"
    todo = [j for c in selected(only) for j in c.jobs(dry)]
    # a dry run with one job at a time: every job in one process (no device memory to keep apart;
    # ~10 s of start-up saved per job)
    queue = [todo] if dry and jobs == 1 else [[j] for j in todo]
    running: list[_Proc] = []

    def compiled(proc: _Proc) -> bool:
        return all(Path(state_dir, f"{j.name}.compiled").exists() for j in proc.jobs)

    while queue or running:
        while queue and sum(not compiled(p) for p in running) < jobs and len(running) < jobs + WAITING:
            group = queue.pop(0)
            left, need = t_end - time.monotonic(), 0.0 if dry else sum(j.min_s() for j in group)
            if left < need:
                msg = f"not started: {left:.0f} s left of --deadline-s {deadline_s:.0f}, the job needs about {need:.0f} s"
                with open(log, "a") as f:
                    f.writelines(json.dumps(_placeholder(j, dry, common, "skipped", msg, None)) + "\n" for j in group)
                print(f"[{','.join(j.name for j in group)}] skipped: {msg}", flush=True)
                continue
            names = ",".join(j.name for j in group)
            stderr = out / "logs" / f"{group[0].name if len(group) == 1 else 'all_jobs'}.stderr"
            budget = sum(j.case.dry_budget_s if dry else j.case.budget_s for j in group)
            err_file = open(stderr, "w")
            cmd = [sys.executable, str(Path(__file__).resolve()), "--child", names, "--out", str(out)] + (
                ["--dry-run"] if dry else [])
            running.append(_Proc(group, subprocess.Popen(cmd, cwd=ROOT, env=env, stdout=sys.stdout, stderr=err_file),
                                 time.monotonic(), budget, stderr, err_file))
            print(f"[{names}] started (at most {budget:.0f} s)", flush=True)
        time.sleep(0.5)
        for proc in list(running):
            now, status, err = time.monotonic(), "ok", None
            if proc.popen.poll() is None:
                over = [j for j in proc.jobs if Path(state_dir, f"{j.name}.measuring").exists()
                        and not any(r["case"] == j.name for r in _this_run(log, run_id))
                        and time.time() - Path(state_dir, f"{j.name}.measuring").stat().st_mtime
                        > j.case.measure(dry) + KILL_GRACE_S[dry]]
                if now < min(proc.t0 + proc.budget, t_end) and not over:
                    continue
                proc.popen.kill()
                proc.popen.wait()
                status = "timeout"
                err = (f"killed at the run's deadline (--deadline-s {deadline_s:.0f})" if now >= t_end else
                       f"killed: it held the device over {over[0].case.measure(dry) + KILL_GRACE_S[dry]:.0f} s" if over else
                       f"killed after its budget of {proc.budget:.0f} s")
            running.remove(proc)
            _finish(proc, log, dry, common, status, err)
    shutil.rmtree(state_dir, ignore_errors=True)
    print(f"rows in {log}", flush=True)
    bad = [r["case"] for r in _this_run(log, run_id) if r["status"] == "error" or (dry and r["status"] != "ok")]
    if bad:
        print(f"not ok: {', '.join(bad)}", file=sys.stderr)
    return 1 if bad else 0


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--out", help="folder for device_check.jsonl (default: $OUT)")
    ap.add_argument("--dry-run", action="store_true", help="the same cases at the smallest sizes, on any platform")
    ap.add_argument("--deadline-s", type=float, default=None,
                    help="wall time for all cases (default 450 s; dry run: none); a case starts only if its min_s fits")
    ap.add_argument("--jobs", type=int, default=None,
                    help="cases compiling at once (default: half the cores, at most 8; dry run: 1)")
    ap.add_argument("--only", action="append", help="only the cases whose name starts with this (repeatable)")
    ap.add_argument("--list-fields", action="store_true", help="print the required fields per kind and the cases (JSON)")
    ap.add_argument("--check", metavar="JSONL", help="exit 1 unless every row of JSONL has its kind's fields")
    ap.add_argument("--child", help=argparse.SUPPRESS)
    a = ap.parse_args()
    if a.list_fields:
        print(json.dumps({"fields": FIELDS, "cases": [
            {"name": c.name, "kind": c.kind, "rows": c.row_names(False), "dry_rows": c.row_names(True), "min_s": c.min_s,
             "budget_s": c.budget_s, "full": c.full, "dry": c.dry} for c in CASES]}, indent=1))
        return 0
    if a.check:
        problems = check_rows(a.check, only=a.only)
        for p in problems:
            print(p, file=sys.stderr)
        print(f"{a.check}: {'every row has its fields' if not problems else f'{len(problems)} problem(s)'}")
        return 1 if problems else 0
    out = a.out or os.environ.get("OUT")
    if not out:
        ap.error("--out DIR (or $OUT) is required")
    if a.child:
        by = {j.name: j for c in CASES for j in c.jobs(a.dry_run)}
        return child([by[n] for n in a.child.split(",")], a.dry_run, Path(out) / LOG,
                     json.loads(os.environ.get("BAMF_DEVICE_CHECK_COMMON", "{}")), os.environ.get("BAMF_DEVICE_CHECK_STATE"))
    deadline = a.deadline_s if a.deadline_s is not None else (float("inf") if a.dry_run else 450.0)
    jobs = a.jobs if a.jobs is not None else (1 if a.dry_run else max(1, min(8, (os.cpu_count() or 2) // 2)))
    return orchestrate(Path(out), a.dry_run, deadline, jobs, a.only)


if __name__ == "__main__":
    sys.exit(main())
