"""End-to-end VIO acceptance benchmark (issue: end-to-end visual-inertial odometry).

Cases (``--case``, several allowed; each prints one JSON line and appends it to ``--log``):

* ``tumvi_classical`` / ``tumvi_oracle``: synthetic stereo sequence, the real TUM-VI rig,
  driven by the real TUM-VI room1 mocap trajectory; VIO with DIS flow, or with ground-truth
  correspondences with 0.5 px noise and 10% outliers. ATE (SE3) as % of the path length.
* ``hilti_multi`` / ``hilti_stereo`` / ``hilti_blocked`` / ``hilti_oracle``: the real Hilti
  2022 Alphasense rig (4 of 5 cameras), driven by a real Hilti 2022 ground-truth trajectory
  (exp06, 10 Hz poses, C2 spline); multi-camera (front pair + side views) vs the front stereo
  pair only, multi-camera with the front pair blocked for 5 s (``--block-start``), and
  multi-camera with the oracle's correspondences (0.5 px noise, 10% outliers).
* ``memory_30`` / ``memory_120``: peak memory of a 30 s and a 120 s run (frames rendered lazily,
  so the input does not sit in memory; the ring buffer must keep the system flat).
* ``euroc_static``: the real EuRoC sample (static rig, pinhole after undistortion): the
  trajectory must stay within 2 cm.

Resolution: images are rendered and processed at reduced sizes (``--size``) so that the CPU
runs finish; RESULTS.md says which. Reference for the ratio-style figures: the ground truth.

    python benchmarks/bench_vio.py --case tumvi_classical --duration 60
"""

from __future__ import annotations

import argparse
import json
import platform
import resource
import time

import numpy as np

from bamf_jax.sim.rigs import real_data_dir

REAL = real_data_dir()  # ../shared/data/real, or $BAMF_SHARED/data/real
HILTI_GT = REAL / "hilti2022" / "groundtruth_2022" / "exp_06_construction_upper_level_hard_2022-03-03-12-08-37_imu.txt"
TUMVI_GT = REAL / "tumvi" / "groundtruth" / "dataset-room1_512_16.csv"


def _path_length(traj) -> float:
    return float(np.sum(np.linalg.norm(np.diff(traj.wxyz_xyz[:, 4:], axis=0), axis=1)))


def _evaluate(name, res, gt, extra=None) -> dict:
    from bamf_jax.eval import ate

    a = ate(res.trajectory, gt, align_method="se3")
    k = ate(res.keyframes, gt, align_method="se3")
    L = _path_length(gt)
    out = {
        "case": name, "ate_m": a.stats.rmse, "ate_kf_m": k.stats.rmse, "path_m": L, "ate_pct": 100 * a.stats.rmse / L,
        "frames": res.stats["frames"], "keyframes": res.stats["keyframes"], "fps": res.stats["fps"],
        "timing_ms_per_frame": res.stats["timing_ms_per_frame"], "peak_memory_mb": res.stats["peak_memory_mb"],
        "imu_init": res.stats["imu_init"], "events": res.stats["events"],
    }
    out.update(extra or {})
    return out


def _robust(flow: str) -> dict:
    """The oracle's outliers carry full confidence (uniform, 10%): a redescending kernel at
    2 px (0.25 grid px; inlier noise 0.5 px keeps 94% of its weight). Measured on Hilti
    4-camera 20 s: Huber 0.5 → 0.43% (outliers only), Cauchy 0.5 → 0.20%, Cauchy 0.25 →
    0.064%. DIS brings its own confidences: the default Huber 1.0."""
    return {"robust": "cauchy", "huber_px": 0.25} if flow == "oracle" else {}


def _tumvi(args, flow):
    from bamf_jax.config import SlamConfig
    from bamf_jax.sim import SimConfig, synthesize
    from bamf_jax.slam import run

    sim = SimConfig(rig="tumvi", size=(args.size, args.size), trajectory=str(TUMVI_GT), trajectory_offset_s=10.0,
                    duration_s=args.duration, seed=args.seed)
    syn = synthesize(sim)
    kw = {"noise_px": 0.5, "outlier_rate": 0.1} if flow == "oracle" else {}
    cfg = SlamConfig.tumvi(image_size=(args.size, args.size), mode="vio", **_robust(flow))
    res = run(syn.to_sequence(), cfg, flow=flow, progress=args.progress, provider_kw=kw)
    return _evaluate(f"tumvi_{flow}", res, syn.frame_ground_truth, {"size": args.size, "duration_s": args.duration,
                                                                     "provider_kw": kw})


def _hilti(args, variant):
    from bamf_jax.config import SlamConfig
    from bamf_jax.sim import SimConfig, synthesize
    from bamf_jax.slam import run

    W, H = args.size, args.size * 3 // 4
    block = ((0, args.block_start, args.block_start + 5.0), (1, args.block_start, args.block_start + 5.0)) if variant == "blocked" else ()
    sim = SimConfig(rig="hilti2022_4cam", size=(W, H), trajectory=str(HILTI_GT), duration_s=args.duration,
                    seed=args.seed, blockage=block)
    syn = synthesize(sim)
    flow = "oracle" if variant == "oracle" else "classical"
    kw = {"noise_px": 0.5, "outlier_rate": 0.1} if flow == "oracle" else {}
    if variant == "stereo":
        cfg = SlamConfig.hilti2022(image_size=(W, H), cameras=(0, 1), depth_cameras=(0,), stereo_pairs=((0, 1),))
    else:
        # The simulator's 4-camera rig is already cam0, cam1, cam3, cam4 (upward camera dropped).
        cfg = SlamConfig.hilti2022(image_size=(W, H), cameras=None, **_robust(flow))
    res = run(syn.to_sequence(), cfg, flow=flow, progress=args.progress, provider_kw=kw)
    return _evaluate(f"hilti_{variant}", res, syn.frame_ground_truth, {"size": [W, H], "duration_s": args.duration,
                                                                       "blockage": block, "provider_kw": kw})


def _memory(args, duration):
    from bamf_jax.config import SlamConfig
    from bamf_jax.sim import SimConfig, synthesize
    from bamf_jax.slam import run

    sim = SimConfig(rig="tumvi", size=(args.size, args.size), trajectory=str(TUMVI_GT), trajectory_offset_s=10.0,
                    duration_s=duration, seed=args.seed, camera_rate_hz=args.rate)
    syn = synthesize(sim, render=False)  # lazily rendered: the input does not accumulate
    cfg = SlamConfig.tumvi(image_size=(args.size, args.size), mode="vio")
    res = run(syn.to_sequence(), cfg, flow="classical", progress=args.progress)
    return _evaluate(f"memory_{duration:.0f}", res, syn.frame_ground_truth,
                     {"size": args.size, "duration_s": duration, "camera_rate_hz": args.rate,
                      "ru_maxrss_mb": resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024})


def _euroc(args):
    from bamf_jax.config import SlamConfig
    from bamf_jax.io import read_asl
    from bamf_jax.slam import run

    seq = read_asl(REAL / "euroc" / "MicroEurocDataset")
    cfg = SlamConfig.euroc(image_size=(384, 240) if args.size < 384 else (512, 320), mode="vo")
    res = run(seq, cfg, flow="classical", progress=args.progress)
    p = res.trajectory.wxyz_xyz[:, 4:]
    motion = float(np.max(np.linalg.norm(p - p[0], axis=1)))
    return {"case": "euroc_static", "frames": res.stats["frames"], "max_displacement_m": motion,
            "keyframes": res.stats["keyframes"], "input_warnings": res.stats["input_warnings"], "events": res.stats["events"]}


CASES = {
    "tumvi_classical": lambda a: _tumvi(a, "classical"),
    "tumvi_oracle": lambda a: _tumvi(a, "oracle"),
    "hilti_multi": lambda a: _hilti(a, "multi"),
    "hilti_stereo": lambda a: _hilti(a, "stereo"),
    "hilti_blocked": lambda a: _hilti(a, "blocked"),
    "hilti_oracle": lambda a: _hilti(a, "oracle"),
    "memory_30": lambda a: _memory(a, 30.0),
    "memory_120": lambda a: _memory(a, 120.0),
    "euroc_static": _euroc,
}


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--case", action="append", choices=sorted(CASES), required=True)
    ap.add_argument("--duration", type=float, default=60.0)
    ap.add_argument("--size", type=int, default=256, help="image width (TUM-VI square; Hilti 4:3)")
    ap.add_argument("--rate", type=float, default=20.0, help="camera rate of the memory cases")
    ap.add_argument("--block-start", type=float, default=20.0)
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--progress", action="store_true")
    ap.add_argument("--log", default="benchmarks/vio_results.jsonl")
    args = ap.parse_args()
    from bamf_jax.commands._common import enable_compilation_cache

    enable_compilation_cache()
    for case in args.case:
        t0 = time.perf_counter()
        out = CASES[case](args)
        out.update({"wall_s": time.perf_counter() - t0, "machine": platform.machine(), "date": time.strftime("%Y-%m-%d")})
        line = json.dumps(out, default=float)
        print(line, flush=True)
        with open(args.log, "a") as f:
            f.write(line + "\n")


if __name__ == "__main__":
    main()
