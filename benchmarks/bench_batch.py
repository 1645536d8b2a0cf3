"""A batch of sequences against the same sequences run one after another (issue 24).

    python benchmarks/bench_batch.py --size 128 --flow oracle --batches 1,2,4 --duration 20
    python benchmarks/bench_batch.py --size 128 --flow classical --batches 4 --duration 20

The TUM-VI rig (stereo, real calibration) along real TUM-VI room trajectories (room2, room3,
..., one per sequence, different seeds), rendered by the simulator; VIO. For each B the first
B sequences run (a) one after another with ``slam.run`` and (b) at once with
``slam.run_batch``, both in this process after a warm-up that compiles both programs (so the
figures are steady state; the first-chunk compile of each is printed and logged too). Printed
per B: sequence-frames per second of each, their ratio (batch / sequential; ≥ 1 means the batch
is faster), the scheduler's slot occupancy and waiting ticks, whether every sequence gives the
same keyframes as its single run and the largest ATE difference, and the process's peak RSS
(monotone over the run: the figure of the largest case so far). One JSON line per B is appended
to ``--log`` with its provenance (commit, command, machine, date).
"""

from __future__ import annotations

import argparse
import json
import resource
import sys
import time
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent))
from _provenance import provenance  # noqa: E402

ROOMS = ("room2", "room3", "room4", "room5", "room6", "room2", "room3", "room4")


def sequences(n: int, size: int, duration: float, offset: float):
    from bamf_jax.data import data_path
    from bamf_jax.sim import SimConfig, synthesize

    out = []
    for k in range(n):
        gt = data_path(f"tumvi/groundtruth/dataset-{ROOMS[k % len(ROOMS)]}_512_16.csv")
        syn = synthesize(SimConfig(rig="tumvi", size=(size, size), trajectory=str(gt), duration_s=duration,
                                   trajectory_offset_s=offset + 7.0 * (k // len(ROOMS)), seed=100 + k))
        out.append(syn)
    return out


def main(argv=None) -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--size", type=int, default=128)
    ap.add_argument("--flow", default="oracle", choices=("oracle", "classical"))
    ap.add_argument("--mode", default="vio", choices=("vo", "vio", "slam", "vo-slam"),
                    help="slam / vo-slam: each sequence with its own loop-closing backend (the same loops expected)")
    ap.add_argument("--batches", default="1,2,4", help="comma-separated batch sizes")
    ap.add_argument("--duration", type=float, default=20.0, help="seconds per sequence")
    ap.add_argument("--offset", type=float, default=5.0, help="seconds into each trajectory")
    ap.add_argument("--chunk", type=int, default=16)
    ap.add_argument("--slots", type=int, default=None, help="keyframe_slots (default: the platform's)")
    ap.add_argument("--rounds", type=int, default=None, help="keyframe_rounds (default: the platform's)")
    ap.add_argument("--log", default="benchmarks/logs/issue24/bench_batch.jsonl")
    args = ap.parse_args(argv)
    batches = [int(b) for b in args.batches.split(",")]

    import jax

    import bamf_jax.slam
    from bamf_jax.config import SlamConfig
    from bamf_jax.eval import ate

    t = time.perf_counter()
    syns = sequences(max(batches), args.size, args.duration, args.offset)
    seqs = [s.to_sequence() for s in syns]
    print(f"{len(seqs)} sequences of {args.duration:.0f} s at {args.size}² rendered in {time.perf_counter() - t:.0f} s",
          flush=True)
    front = {"slam": "vio", "vo-slam": "vo"}.get(args.mode, args.mode)
    cfg = SlamConfig.tumvi(image_size=(args.size, args.size), mode=front)
    model_params = bamf_jax.slam.build(seqs[0], cfg, args.flow)
    kw = {k: v for k, v in (("keyframe_slots", args.slots), ("keyframe_rounds", args.rounds)) if v is not None}
    if front != args.mode:
        from bamf_jax.backend import BackendConfig, attach

        kw["hook"] = attach(BackendConfig())
    one_kw = {"hook": kw["hook"]} if "hook" in kw else {}

    # warm-up: compile the single program and each batch size's program on short sequences
    compile_s = {}
    short = [s.head(2 * args.chunk) for s in seqs]
    t = time.perf_counter()
    bamf_jax.slam.run(short[0], cfg, flow=args.flow, progress=False, chunk=args.chunk, model_params=model_params,
                      **one_kw)
    compile_s["single"] = time.perf_counter() - t
    log = Path(args.log)
    log.parent.mkdir(parents=True, exist_ok=True)
    prov = provenance()
    single = {}
    for b in batches:
        frames = sum(len(s) for s in seqs[:b])
        for k in range(b):
            if k not in single:
                t1 = time.perf_counter()
                single[k] = (bamf_jax.slam.run(seqs[k], cfg, flow=args.flow, progress=False, chunk=args.chunk,
                                               model_params=model_params, **one_kw), time.perf_counter() - t1)
        seq_wall = sum(single[k][1] for k in range(b))
        t = time.perf_counter()
        bamf_jax.slam.run_batch([s for s in short[:b]], cfg, flow=args.flow, progress=False, chunk=args.chunk, **kw)
        batch_compile = time.perf_counter() - t
        t = time.perf_counter()
        res = bamf_jax.slam.run_batch(seqs[:b], cfg, flow=args.flow, progress=False, chunk=args.chunk, **kw)
        batch_wall = time.perf_counter() - t
        same_kf = all(np.array_equal(r.keyframes.ts_ns, single[k][0].keyframes.ts_ns) for k, r in enumerate(res))
        ates = [(ate(r.trajectory, syns[k].frame_ground_truth).stats.rmse,
                 ate(single[k][0].trajectory, syns[k].frame_ground_truth).stats.rmse) for k, r in enumerate(res)]
        ate_diff = max(abs(a - s) / max(s, 1e-9) for a, s in ates)
        pairs = [[(r["key_a"], r["key_b"]) for r in (x.loops or [])] for x in res]
        same_loops = all(p == [(r["key_a"], r["key_b"]) for r in (single[k][0].loops or [])] for k, p in enumerate(pairs))
        bst = res[0].stats.get("batch", {})
        row = {
            "bench": "bench_batch", "B": b, "size": args.size, "flow": args.flow, "mode": args.mode,
            "duration_s": args.duration, "sequence_frames": frames, "devices": [str(d) for d in jax.local_devices()],
            "sequential_s": seq_wall, "batch_s": batch_wall, "sequential_fps": frames / seq_wall,
            "batch_fps": frames / batch_wall, "ratio": seq_wall / batch_wall,
            "warmup_batch_s": batch_compile, "warmup_single_s": compile_s["single"],
            "same_keyframes": bool(same_kf), "ate_rel_diff_max": float(ate_diff),
            "loops": [len(p) for p in pairs], "same_loops": bool(same_loops),
            "ate_batch_m": [float(a) for a, _ in ates], "ate_single_m": [float(s) for _, s in ates],
            "keyframes": [len(r.keyframes.ts_ns) for r in res],
            **{k: bst[k] for k in ("keyframe_slots", "keyframe_rounds", "ticks", "rounds_run", "slot_occupancy",
                                   "waiting_ticks") if k in bst},
            "peak_rss_mb": resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024, **prov,
        }
        print(f"B={b}: sequential {row['sequential_fps']:.1f} seq-frames/s, batch {row['batch_fps']:.1f} "
              f"({row['ratio']:.2f}x); same keyframes {same_kf}, ATE diff {100 * ate_diff:.3f}%, loops "
              f"{row['loops']} (same {same_loops}); "
              f"occupancy {row.get('slot_occupancy', float('nan')):.2f}, waiting {row.get('waiting_ticks')}; "
              f"peak RSS {row['peak_rss_mb']:.0f} MB", flush=True)
        with open(log, "a") as f:
            f.write(json.dumps(row) + "\n")


if __name__ == "__main__":
    main()
