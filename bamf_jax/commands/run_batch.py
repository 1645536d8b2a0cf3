"""``bamf run-batch DATA... --out OUT``: several sequences of one rig at once (vmap, sharded).

Every sequence is validated and opened before any work (the same checks as ``bamf run``);
they must share the calibration and image size (one model). The batch runs as one program,
the keyframe scheduler (``slam.schedule``: every frame's cheap part under ``jax.vmap``, the
keyframe work in ``--keyframe-slots`` slots), sharded over the local devices when the batch
divides evenly. ``--mode slam|vo-slam`` attaches a loop-closing backend to each sequence (its
own store and loops). ``OUT/<name>/`` gets each sequence's ``bamf run`` outputs, ``OUT/summary.tsv``
and ``OUT/summary.json`` a row per sequence; the whole set is published by one rename. The
first SIGINT/SIGTERM stops every sequence after the device call in flight and publishes the
partial sets (``complete: false``); a second ends the process at once, nothing published.

Several processes (hosts): ``--coordinator HOST:PORT --num-processes N --process-id I`` start
``jax.distributed`` (CPU collectives over gloo). Every process checks every input; process I
runs the I-th contiguous slice of the sequences on its local devices and publishes them to
``OUT.part-I`` (a sibling of OUT, on the shared file system, by one rename); process 0 waits
for every part to appear there (a file-system wait, not a device collective: see
``_Processes.wait_for_parts``), moves the parts into its own set, writes ``summary.tsv`` for all
sequences in the order given, and publishes OUT by one rename. Under SLURM the three values
come from the scheduler (README, "Many sequences on a cluster").
"""

from __future__ import annotations

import argparse
import copy
import sys
from pathlib import Path

HELP = "Run several sequences of one rig at once (vmap over sequences, sharded over devices)"


def add_arguments(parser: argparse.ArgumentParser) -> None:
    from bamf_jax.commands import run as run_cmd

    run_cmd.add_arguments(parser)
    for a in parser._actions:  # DATA takes one or more sequences here
        if a.dest == "data":
            a.nargs = "+"
            a.help = "ASL/TUM-VI/EuRoC folders or ROS1 .bag files of one rig"
        if a.dest == "out":
            a.help = "output folder: OUT/<sequence>/ per sequence and OUT/summary.tsv (created as one set)"
    parser.add_argument("--keyframe-slots", type=int, default=None,
                        help="sequences whose keyframe work runs at once (default: 1 on a CPU, ceil(0.35 B) on an "
                             "accelerator)")
    parser.add_argument("--keyframe-rounds", type=int, default=None,
                        help="keyframe rounds a tick before a sequence waits (default: B on a CPU, 1 on an accelerator)")
    parser.add_argument("--coordinator", help="HOST:PORT of process 0, for a run over several processes (hosts)")
    parser.add_argument("--num-processes", type=int, help="processes in the run (with --coordinator)")
    parser.add_argument("--process-id", type=int, help="this process, 0..N-1 (with --coordinator)")


def _names(paths: list[str]) -> list[str]:
    names, seen = [], {}
    for p in paths:
        base = Path(p).stem if Path(p).suffix == ".bag" else Path(p).name
        seen[base] = seen.get(base, 0) + 1
        names.append(base if seen[base] == 1 else f"{base}_{seen[base]}")
    return names


def run(args: argparse.Namespace) -> int:
    from bamf_jax.commands import run as run_cmd
    from bamf_jax.commands._common import enable_compilation_cache
    from bamf_jax.io._atomic import check_output_dir

    def fail(msg: str, code: int = 2) -> int:
        print(f"bamf run-batch: error: {msg}", file=sys.stderr)
        return code

    if args.max_frames is not None:
        return fail("--max-frames is not supported by run-batch (every sequence runs to its end)")
    names = _names(args.data)
    try:
        procs = _processes(args, len(names))
        from bamf_jax.slam.schedule import check_slots

        check_slots(len(procs.mine(len(names))), args.keyframe_slots, args.keyframe_rounds)
    except ValueError as e:
        return fail(str(e))
    try:
        check_output_dir(args.out, overwrite=args.overwrite, protect=run_cmd.input_paths(args))  # every DATA, calib, weights
        loaded = []
        for d, name in zip(args.data, names):
            a = copy.copy(args)
            a.data, a.out, a.overwrite = d, str(Path(args.out) / name), True  # OUT itself is checked above
            cfg, seq, notes = run_cmd.load(a)
            for n in notes:
                print(f"bamf run-batch: warning: {seq.name}: {n}", file=sys.stderr)
            loaded.append((cfg, seq))
    except ValueError as e:
        return fail(str(e))
    if len({c for c, _ in loaded}) != 1:
        return fail("the sequences resolve to different configurations (cameras or rig): run them separately")
    enable_compilation_cache()
    from bamf_jax.slam import run_batch

    cfg = loaded[0][0]
    mine = procs.mine(len(names))
    names, seqs = [names[k] for k in mine], [loaded[k][1] for k in mine]
    who = f"process {procs.rank} of {procs.count}: " if procs.count > 1 else ""
    print(f"{who}{len(seqs)} sequences ({', '.join(s.name for s in seqs)}), processing at {cfg.image_size[0]}x"
          f"{cfg.image_size[1]}, mode {args.mode}, flow {args.flow}", file=sys.stderr)
    from bamf_jax.backend import attach

    from bamf_jax.commands._common import StopFlag

    with StopFlag("bamf run-batch") as stop:  # the first signal: every sequence stops, partial sets kept
        try:  # --mode slam | vo-slam: each sequence gets its own backend, as in its single run
            results = run_batch(seqs, cfg, flow=args.flow, weights=args.weights, progress=not args.no_progress,
                                hook=attach(run_cmd.backend_config(args.mode, not args.no_retrieval)), stop=stop,
                                keyframe_slots=args.keyframe_slots, keyframe_rounds=args.keyframe_rounds)
        except ValueError as e:
            return fail(str(e))
        return _publish(args, names, seqs, results, stop, fail, procs)


class _Processes:
    """This process's place in a run over several (``jax.distributed``), or the only one."""

    def __init__(self, rank: int = 0, count: int = 1):
        self.rank, self.count = rank, count

    def mine(self, n: int) -> list[int]:
        """The sequences (indices) this process runs: the rank-th of ``count`` contiguous slices."""
        q, r = divmod(n, self.count)
        start = self.rank * q + min(self.rank, r)
        return list(range(start, start + q + (self.rank < r)))

    def part(self, out: Path, rank: int | None = None) -> Path:
        """Where process ``rank`` (> 0) publishes its sequences: a sibling of OUT."""
        return out.with_name(f"{out.name}.part-{self.rank if rank is None else rank}")

    def wait_for_parts(self, out: Path, stop, poll_s: float = 0.5, say_every_s: float = 10.0) -> list[int]:
        """Process 0: wait until every other process's part is published (a part appears by one
        rename, so one whose ``summary.json`` exists is whole), saying which are awaited every
        ``say_every_s``; returns the ranks whose parts are missing (empty unless a signal,
        ``stop``, ended the wait). Not a device barrier (``multihost_utils.sync_global_devices``,
        as before): its gloo context times out when the processes reach it more than 30 s apart
        (JAX 0.12: "Gloo context initialization failed: DEADLINE_EXCEEDED"; the test's second
        process waited forever), and the processes of a batch end far apart by design: their
        slices hold sequences of different lengths. A process that dies ends the job through
        ``jax.distributed``'s heartbeat, not here."""
        import time

        t0 = said = time.monotonic()
        while True:
            missing = [r for r in range(1, self.count) if not (self.part(out, r) / "summary.json").is_file()]
            if not missing or stop():
                return missing
            if time.monotonic() - said >= say_every_s:
                said = time.monotonic()
                print(f"bamf run-batch: process 0: waiting for the part(s) of process(es) "
                      f"{', '.join(map(str, missing))} ({said - t0:.0f} s)", file=sys.stderr, flush=True)
            time.sleep(poll_s)


def _processes(args, n: int) -> _Processes:
    """``--coordinator/--num-processes/--process-id`` checked, and ``jax.distributed`` started."""
    given = [f for f, v in (("--num-processes", args.num_processes), ("--process-id", args.process_id)) if v is not None]
    if args.coordinator is None:
        if given:
            raise ValueError(f"{' and '.join(given)} needs --coordinator HOST:PORT")
        return _Processes()
    host, _, port = args.coordinator.rpartition(":")
    if not host or not port.isdigit():
        raise ValueError(f"--coordinator {args.coordinator!r}: expected HOST:PORT")
    if args.num_processes is None or args.process_id is None:
        raise ValueError("--coordinator needs --num-processes N and --process-id I")
    if args.num_processes < 1 or not 0 <= args.process_id < args.num_processes:
        raise ValueError(f"--process-id {args.process_id} must be in 0..{args.num_processes - 1} "
                         f"(--num-processes {args.num_processes})")
    if args.num_processes > n:
        raise ValueError(f"--num-processes {args.num_processes} for {n} sequences: every process needs one at least")
    import jax

    if args.num_processes > 1:
        jax.config.update("jax_cpu_collectives_implementation", "gloo")
        jax.distributed.initialize(args.coordinator, num_processes=args.num_processes, process_id=args.process_id)
    return _Processes(args.process_id, args.num_processes)


def _publish(args, names, seqs, results, stop, fail, procs: _Processes) -> int:
    """Every sequence's set (whole or partial) and the summaries, published as one folder (by
    process 0 when there are several: the others publish parts that it gathers)."""
    import json
    import shutil

    from bamf_jax.commands import run as run_cmd
    from bamf_jax.commands._common import publish_outputs, write_run

    out = Path(args.out)
    batch = dict(results[0].stats["batch"], processes=procs.count)

    def write(tmp: Path) -> dict[str, Path]:
        from bamf_jax.io.outputs import write_json

        paths, rows = {}, []
        for name, res, seq in zip(names, results, seqs):
            for k, p in write_run(res, tmp / name, seq.ground_truth, name).items():
                paths[f"{name}/{k}"] = p
            s = res.stats
            rows.append({"sequence": name, "frames": s["frames"], "frames_processed": s["frames_processed"],
                         "complete": s["complete"], "failure": s["failure"] or "", "keyframes": s["keyframes"],
                         "imu_initialized": s["imu_initialized"], "map_points": s["map_points"],
                         "relative_pose_factors": s["relative_pose_factors"]})
        parts = [batch]
        if procs.rank == 0:  # the other processes' parts join this set, in the order given
            for r in range(1, procs.count):
                if r in missing:
                    continue
                part = procs.part(out, r)
                summary = json.loads((part / "summary.json").read_text())
                for row in summary["sequences"]:
                    shutil.move(str(part / row["sequence"]), str(tmp / row["sequence"]))
                    rows.append(row)
                parts.append(summary["batch"])
        if procs.count == 1 or procs.rank > 0:
            info = batch
        else:
            info = {**batch, "per_process": parts, "size": sum(p["size"] for p in parts)}
        header = "\t".join(rows[0])
        (tmp / "summary.tsv").write_text(header + "\n" + "\n".join("\t".join(str(v) for v in r.values()) for r in rows) + "\n")
        write_json(tmp / "summary.json", {"batch": info, "sequences": rows})
        paths["summary.tsv"], paths["summary.json"] = tmp / "summary.tsv", tmp / "summary.json"
        return paths

    missing: list[int] = []
    try:
        if procs.rank > 0:
            publish_outputs(procs.part(out), True, write)
            print(f"bamf run-batch: process {procs.rank}: {len(names)} sequences handed to process 0 for {out}")
            return stop.exit_code if stop.signum is not None else 0
        if procs.count > 1:
            missing = procs.wait_for_parts(out, stop)
        paths = publish_outputs(out, args.overwrite, write)
        for r in range(1, procs.count):
            if r not in missing:
                shutil.rmtree(procs.part(out, r), ignore_errors=True)
        if missing:
            print(f"bamf run-batch: interrupted while waiting: the sequences of process(es) "
                  f"{', '.join(map(str, missing))} are not in {out} (their parts, when published, stay beside "
                  f"it: {procs.part(out, missing[0]).name}, ...)", file=sys.stderr)
    except OSError as e:
        return fail(f"writing {args.out}: {e.strerror or e}; nothing was written", 1)
    listed = [row.split("\t", 1)[0] for row in paths["summary.tsv"].read_text().splitlines()[1:]]
    b = results[0].stats["batch"]
    on = f" x {procs.count} processes" if procs.count > 1 else ""
    print(f"batch of {b['size']} on {b['devices']} device(s){on}: {b['wall_s']:.1f} s, {b['frames_per_s_total']:.2f} "
          f"frames/s over {'this process' if on else 'all'} sequences")
    for name in listed:
        print(f"  {name:<20} {Path(args.out) / name}")
    print(f"  {'summary':<20} {paths['summary.tsv']}")
    failed = [(n, r.stats) for n, r in zip(names, results) if r.stats["failure"]]
    for n, s in failed:
        print(f"bamf run-batch: {n} stopped at {s['failure']}; its {s['frames_processed']} frames before are kept "
              "(stats.json: complete false)", file=sys.stderr)
    if stop.signum is not None:
        partial = [n for n, r in zip(names, results) if not r.stats["complete"]]
        print(f"bamf run-batch: interrupted; {len(partial)} of {len(names)} sequences are partial sets in {args.out} "
              "(stats.json: complete false; summary.tsv: frames_processed)", file=sys.stderr)
        return stop.exit_code
    return run_cmd.EXIT_FAILED if failed else 0
