"""SLAM against odometry on the same synthetic sequence (issue 13; figures in RESULTS.md).

    python benchmarks/bench_slam.py --traj room1 --duration 120 --size 128 --modes vo,vo-slam
    python benchmarks/bench_slam.py --traj room1 --duration 120 --size 128 --modes vio,slam

The TUM-VI rig (stereo, real calibration) along a real TUM-VI room trajectory, rendered by the
project's simulator; DIS flow. Each mode runs in this process, one after the other, on the
same sequence: ``vo`` / ``vio`` are odometry, ``vo-slam`` / ``slam`` the same frontend plus
the loop-closing backend. Printed per mode: frame ATE (SE3 alignment, every frame), keyframe
ATE, the final-position error (the last frame's error after that alignment), the frame ATE
after a Sim3 alignment and its scale (how much of the error is the map's scale), keyframes, loops
accepted / rejected (by reason), backend seconds per stage, store bytes per keyframe, wall
time and peak RSS. One JSON line per mode is appended to ``benchmarks/logs/issue13/bench_slam.jsonl``.

SLAM rows carry ``loop_labels``: every verified loop candidate labelled from the simulator's
truth (``label_candidates``: a true loop by the keyframes' true overlap, an accepted loop correct
by its refined relative pose's error), the detector's precision and recall, and the right
estimates a check rejected, by reason.

    python benchmarks/bench_slam.py --suite heldout --modes vo,vo-slam,vio,slam --log LOG [--skip-done]

runs the held-out loop-closure suite (``SUITE``, issue 28: TUM-VI room2-5 x 2 seeds and Hilti
exp06, 60 s each; room2/room3 to tune on, the rest held out) and prints per-sequence ratios,
medians per split and the pooled loop precision (``--summary``: only the summary of LOG's rows).
"""

from __future__ import annotations

import argparse
import ast
import json
import os
import resource
import sys
import time
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent))
from _provenance import ROOT, provenance  # noqa: E402

REAL = Path(os.environ.get("BAMF_SHARED") or ROOT.parent / "shared") / "data" / "real"  # Hilti GT: not shipped
MODES = {"vo": ("vo", False), "vio": ("vio", False), "vo-slam": ("vo", True), "slam": ("vio", True),
         "vo-slam-dist": ("vo", "distance"), "slam-dist": ("vio", "distance")}
# *-dist: the backend with loops by frame distance only (no appearance retrieval), the backend
# before retrieval was added, run beside the full one for the before/after ratio.


HILTI_DENSE = REAL / "hilti2022" / "groundtruth_2022" / "exp_06_construction_upper_level_hard_2022-03-03-12-08-37_imu.txt"
HILTI_CONTROL = REAL / "hilti2022" / "groundtruth_2022" / "exp06_construction_upper_level_3.txt"


def hilti_score(res, syn) -> dict | None:
    """The Hilti 2022 score against control points at the stamps of exp06's surveyed points that
    fall inside the sequence, placed at the exact synthetic poses (so the score measures the
    estimate, not the mocap); None when fewer than 3 stamps fall inside."""
    from bamf_jax.eval.metrics import hilti2022_score
    from bamf_jax.io import Trajectory

    ts = (np.loadtxt(HILTI_CONTROL, comments="#", ndmin=2)[:, 0] * 1e9).astype(np.int64)
    f = syn.frame_ground_truth
    inside = ts[(ts >= f.ts_ns[0]) & (ts <= f.ts_ns[-1])]
    if len(inside) < 3:
        return None
    k = np.clip(np.searchsorted(f.ts_ns, inside), 0, len(f.ts_ns) - 1)
    cp = Trajectory(f.ts_ns[k], f.wxyz_xyz[k])
    sc = hilti2022_score(res.trajectory, cp)
    return {"score": float(sc.score), "points": len(inside), "errors_cm": [float(100 * e) for e in sc.errors]}


# Loop labels against the simulator's truth (issue 28). A verified candidate is a true loop when
# its two keyframes see the same surfaces: of keyframe a's camera-0 pixels (every 8th, the
# frontend's grid), with their true ranges, at least TRUE_OVERLAP reproject into one of keyframe
# b's cameras under the true poses (occlusion not modelled). An accepted loop is correct when its
# refined relative pose is within CORRECT_DEG / CORRECT_M of the truth (its translation times the
# map's scale, the Sim3 alignment's, about 1 in VIO).
TRUE_OVERLAP = 0.3
CORRECT_DEG, CORRECT_M = 3.0, 0.10


def true_overlap(syn, key_a: int, key_b: int, stride: int = 8) -> float:
    """The fraction of keyframe a's camera-0 grid pixels with a true range that reproject into
    any camera of keyframe b, under the simulator's poses."""
    import jax.numpy as jnp
    import jaxlie

    from bamf_jax.geometry.reproject import reproject

    rig = syn.calibration.rig
    gt = syn.frame_ground_truth.wxyz_xyz
    rng = np.asarray(syn.frame(key_a)[1][0], np.float64)[stride // 2 :: stride, stride // 2 :: stride]
    v, u = np.mgrid[stride // 2 : rng.shape[0] * stride : stride, stride // 2 : rng.shape[1] * stride : stride]
    uv = jnp.asarray(np.stack([u, v], -1), jnp.float32)
    has = rng > 0
    disp = jnp.asarray(np.where(has, 1.0 / np.maximum(rng, 1e-6), 0.0), jnp.float32)
    seen = np.zeros(rng.shape, bool)
    Ta, Tb = jaxlie.SE3(jnp.asarray(gt[key_a], jnp.float32)), jaxlie.SE3(jnp.asarray(gt[key_b], jnp.float32))
    for cb in range(rig.num_cameras):
        _, ok = reproject(rig.camera(0), rig.camera(cb), Ta, Tb, rig.extrinsic(0), rig.extrinsic(cb), disp, uv)
        seen |= np.asarray(ok)
    return float(np.sum(seen & has) / max(np.sum(has), 1))


def _rel_error(T_ab_est, T_ab_true, scale: float) -> tuple[float, float]:
    """(rotation error in degrees, translation error in metres) of an estimated relative pose."""
    from bamf_jax.geometry import host_se3

    R = host_se3.quat_to_matrix(T_ab_est[:4]).T @ host_se3.quat_to_matrix(T_ab_true[:4])
    ang = float(np.degrees(np.arccos(np.clip((np.trace(R) - 1.0) / 2.0, -1.0, 1.0))))
    return ang, float(np.linalg.norm(scale * np.asarray(T_ab_est[4:]) - np.asarray(T_ab_true[4:])))


def label_candidates(candidates: list[dict], syn, scale: float) -> dict:
    """Every verified loop candidate labelled from the simulator's ground truth: true or not (its
    keyframes' true overlap, ``true_overlap``, at least ``TRUE_OVERLAP``), and for those the refinement
    reached, the error of the refined relative pose. Returns the per-candidate rows and the
    detector's precision (correct accepted / accepted) and recall (accepted true / true)."""
    from bamf_jax.geometry import host_se3

    gt = syn.frame_ground_truth.wxyz_xyz
    rows = []
    for c in candidates:
        T_true = host_se3.compose(host_se3.inverse(gt[c["key_a"]]), gt[c["key_b"]])
        R = host_se3.quat_to_matrix(T_true[:4])
        true_deg = float(np.degrees(np.arccos(np.clip((np.trace(R) - 1.0) / 2.0, -1.0, 1.0))))
        true_m = float(np.linalg.norm(T_true[4:]))
        overlap = true_overlap(syn, c["key_a"], c["key_b"])
        row = {"key_a": c["key_a"], "key_b": c["key_b"], "detector": c["detector"], "outcome": c["outcome"],
               "true_rot_deg": true_deg, "true_t_m": true_m, "true_overlap": overlap,
               "true_loop": bool(overlap >= TRUE_OVERLAP)}
        for k in ("d2_uninflated", "d2_gate", "chain_length_m", "gate_error"):
            if c.get(k) is not None:
                row[k] = c[k]
        if c["T_ab"] is not None:
            row["err_rot_deg"], row["err_t_m"] = _rel_error(np.asarray(c["T_ab"]), T_true, scale)
            row["correct"] = bool(row["err_rot_deg"] < CORRECT_DEG and row["err_t_m"] < CORRECT_M)
        rows.append(row)
    acc = [r for r in rows if r["outcome"] == "accepted"]
    true = [r for r in rows if r["true_loop"]]
    wrong = [r for r in acc if not r.get("correct", False)]
    missed: dict[str, int] = {}
    for r in true:
        if r["outcome"] != "accepted" and r.get("correct", False):  # a right estimate that was rejected
            missed[r["outcome"]] = missed.get(r["outcome"], 0) + 1
    return {"candidates": len(rows), "true_candidates": len(true), "accepted": len(acc),
            "accepted_correct": len(acc) - len(wrong), "accepted_wrong": len(wrong),
            "precision": (len(acc) - len(wrong)) / len(acc) if acc else None,
            "recall": sum(r["true_loop"] for r in acc) / len(true) if true else None,
            "rejected_but_right_by_reason": missed,
            "accepted_err_rot_deg_median": float(np.median([r["err_rot_deg"] for r in acc])) if acc else None,
            "accepted_err_t_m_median": float(np.median([r["err_t_m"] for r in acc])) if acc else None,
            "rows": rows}


def run_mode(syn, mode: str, size: int, progress: bool, rig: str = "tumvi", backend_kw: dict | None = None,
             slam_kw: dict | None = None, flow: str = "classical") -> dict:
    from bamf_jax.backend import BackendConfig, attach
    from bamf_jax.config import SlamConfig
    from bamf_jax.eval import ate
    from bamf_jax.slam import run

    front, slam = MODES[mode]
    t0 = int(syn.frame_ts_ns[0])
    if rig == "hilti":  # the simulator's 4-camera rig: cam0, cam1, cam3, cam4 (upward camera dropped)
        cfg = SlamConfig.hilti2022(image_size=(size, size * 3 // 4), cameras=None, mode=front, **(slam_kw or {}))
    else:
        cfg = SlamConfig.tumvi(image_size=(size, size), mode=front, **(slam_kw or {}))
    t = time.perf_counter()
    bcfg = None if not slam else BackendConfig(**{"retrieval": slam != "distance", **(backend_kw or {})})
    res = run(syn.to_sequence(), cfg, flow=flow, progress=progress, hook=attach(bcfg))
    wall = time.perf_counter() - t
    a = ate(res.trajectory, syn.frame_ground_truth, align_method="se3")
    k = ate(res.keyframes, syn.frame_ground_truth, align_method="se3")
    s = ate(res.trajectory, syn.frame_ground_truth, align_method="sim3")
    out = {"mode": mode, "ate_m": a.stats.rmse, "ate_kf_m": k.stats.rmse, "final_err_m": float(a.errors[-1]),
           "ate_sim3_m": s.stats.rmse, "sim3_scale": s.alignment.scale,
           "keyframes": res.stats["keyframes"], "frames": res.stats["frames"], "wall_s": wall,
           "peak_rss_mb": resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024.0}
    if rig == "hilti":
        out["hilti"] = hilti_score(res, syn)
    b = res.stats["backend"]
    if b is not None:
        out.update(loops=b["loops_accepted"], candidates=b["loop_candidates"], rejected=b["loops_rejected"],
                   backend_s=b["timing_s"], ba_calls=b["ba_calls"], store_bytes_per_kf=b["store_bytes_per_keyframe"],
                   store_peak_mb=b["store_peak_mb"], d2=[lp["d2"] for lp in res.loops],
                   by_detector=b["loops_accepted_by_detector"], candidates_by=b["loop_candidates_by_detector"],
                   loops_detail=[((lp["t_a_ns"] - t0) * 1e-9, (lp["t_b_ns"] - t0) * 1e-9, lp["detector"],
                                  lp["distance_px"]) for lp in res.loops],
                   frame_distance_threshold_px=b["frame_distance_threshold_px"], final_scale=b["final_scale"],
                   last_ba=b["ba_calls_detail"][-1] if b["ba_calls_detail"] else None,
                   loop_labels=label_candidates(res.loop_candidates or [], syn, s.alignment.scale))
    return out


def capture_final_ba(path: str, syn) -> None:
    """Hook the backend so that its ``finish`` first pickles what the final optimisation gets (the
    store with the window's keyframes added, how many those are, the loops, config and rig) with
    the exact ground truth of every frame, atomically, to ``path``."""
    import copy
    import os
    import pickle

    import jax

    from bamf_jax.backend import Backend

    def finish(self, window_records, state, _finish=Backend.finish):
        st = copy.deepcopy(self.store)
        st.features = []  # retrieval is not replayed
        st.sync(self._world(state))
        for r in window_records:
            st.add(r)
        gt = syn.frame_ground_truth
        blob = dict(keys=list(st.keys), n_window=len(window_records), T=st.T_w_b.copy(), v=st.v.copy(),
                    bias=st.bias.copy(), disps=st.disps.copy(), factors=list(st.factors),
                    imu=[None if m is None else (jax.tree.map(np.asarray, m[0]), m[1]) for m in st.imu],
                    loops=[{k: getattr(lp, k) for k in lp.__dataclass_fields__} for lp in self.loops],
                    cfg=self.cfg, rig=jax.tree.map(np.asarray, self.rig), inertial=self.inertial,
                    gravity=self.gravity, gt=dict(T=gt.wxyz_xyz, v=gt.velocity, ba=gt.bias_acc, bg=gt.bias_gyro),
                    ts_ns=np.asarray(syn.frame_ts_ns), calls=list(self.calls))
        tmp = path + ".tmp"
        with open(tmp, "wb") as f:
            pickle.dump(blob, f)
        os.replace(tmp, path)
        return _finish(self, window_records, state)

    Backend.finish = finish


def pgo_scaling(sizes=(128, 256, 512, 1024), iters: int = 4) -> None:
    """Seconds per semi-pose-graph BA call (compiled; median of 3) against the number of keyframes,
    conjugate gradients vs the dense Cholesky, on a synthetic pose graph: a circling chain with
    every keyframe linked to its 3 successors, plus a loop factor every 10 keyframes."""
    import jax.numpy as jnp
    import jaxlie

    from bamf_jax.backend.pgo import optimize
    from bamf_jax.geometry import host_se3
    from tests.ba import scene

    rig = scene.make_rig(1)
    rng = np.random.default_rng(0)
    print("| keyframes | factors | pcg s/call | cholesky s/call | cholesky / pcg | max pose diff (m) |")
    print("|---|---|---|---|---|---|")
    for K in sizes:
        a = np.linspace(0, 6 * np.pi, K)
        truth = [np.asarray(jaxlie.SE3.exp(jnp.asarray([3 * np.cos(t), 3 * np.sin(t), 0.0, 0.0, 0.0, t + np.pi / 2],
                                                          jnp.float32)).wxyz_xyz, np.float64) for t in a]
        pairs = [(i, j) for i in range(K) for j in range(i + 1, min(i + 4, K))]
        pairs += [(i, (i + K // 3) % K) for i in range(0, K, 10) if (i + K // 3) % K > i]
        rel = []
        for i, j in pairs:
            T = host_se3.compose(host_se3.compose(host_se3.inverse(truth[i]), truth[j]),
                                 np.asarray(jaxlie.SE3.exp(jnp.asarray(0.003 * rng.standard_normal(6), jnp.float32)).wxyz_xyz))
            rel.append((i, j, T, 1e-5 * np.eye(6)))
        start = np.stack([truth[0]] + [host_se3.compose(t, np.asarray(jaxlie.SE3.exp(
            jnp.asarray(0.02 * rng.standard_normal(6), jnp.float32)).wxyz_xyz)) for t in truth[1:]])
        D = np.ones((K, 1, scene.H, scene.W), np.float32)
        res, times = {}, {}
        for solver in ("pcg", "cholesky"):
            optimize(rig, start, D, rel, None, iters, linear_solver=solver)  # compile
            ts = []
            for _ in range(3):
                t = time.perf_counter()
                res[solver] = optimize(rig, start, D, rel, None, iters, linear_solver=solver)
                ts.append(time.perf_counter() - t)
            times[solver] = float(np.median(ts))
        diff = float(np.max(np.abs(res["pcg"]["T_w_b"][:, 4:] - res["cholesky"]["T_w_b"][:, 4:])))
        print(f"| {K} | {len(rel)} | {times['pcg']:.3f} | {times['cholesky']:.3f} | "
              f"{times['cholesky'] / times['pcg']:.1f}x | {diff:.1e} |", flush=True)


def make_sequence(args):
    """The synthetic sequence of ``args`` (rig, traj or motion, offset, duration, size, seed,
    blockage, lazy); sets ``args.traj`` to the trajectory's name."""
    from bamf_jax.sim import SimConfig, synthesize

    extra = {}
    if args.blockage:
        b0, b1 = (float(x) for x in args.blockage.split(","))
        cams = 4 if args.rig == "hilti" else 2
        extra["blockage"] = tuple((c, b0, b1) for c in range(cams))
    if args.rig == "hilti":
        args.traj = "exp06"
        return synthesize(SimConfig(rig="hilti2022_4cam", size=(args.size, args.size * 3 // 4), trajectory=str(HILTI_DENSE),
                                    trajectory_offset_s=args.offset, duration_s=args.duration, seed=args.seed, **extra))
    if args.motion is not None:
        args.traj, args.offset = args.motion, 0.0
        return synthesize(SimConfig(rig="tumvi", size=(args.size, args.size), motion=args.motion,
                                    duration_s=args.duration, seed=args.seed, **extra), render=not args.lazy)
    from bamf_jax.data import data_path

    gt = data_path(f"tumvi/groundtruth/dataset-{args.traj}_512_16.csv")
    return synthesize(SimConfig(rig="tumvi", size=(args.size, args.size), trajectory=str(gt),
                                trajectory_offset_s=args.offset, duration_s=args.duration, seed=args.seed,
                                **extra), render=not args.lazy)


# The held-out loop-closure suite (issue 28): four real TUM-VI room trajectories (room1, on which
# the backend was tuned, left out) x two simulator seeds, and one Hilti exp06 stretch; 60 s each
# at 128², DIS. Tuning uses room2 and room3 only; room4, room5 and Hilti are reported apart.
SUITE = [("tumvi", traj, seed, split) for traj, split in (("room2", "tune"), ("room3", "tune"), ("room4", "heldout"),
                                                           ("room5", "heldout")) for seed in (1, 2)]
SUITE.append(("hilti", "exp06", 1, "heldout"))


def _suite_row_counts(r: dict, commits: list[str], odometry_commits: list[str]) -> bool:
    """A suite row of one of ``commits``, or an odometry row (VO, VIO: no backend runs) of one of
    ``odometry_commits`` (for a change that touches only the backend)."""
    return bool(r.get("suite")) and (r.get("commit") in commits
                                     or (r.get("mode") in ("vo", "vio") and r.get("commit") in odometry_commits))


def run_suite(args, backend_kw: dict, slam_kw: dict, modes: list[str]) -> None:
    """Every sequence of ``SUITE`` in ``args.suite``'s split(s), each mode on each, one row per
    (sequence, mode) appended as it ends (a long suite can be resumed from the rows: ``--skip-done``);
    then per-sequence ATE ratios, medians per split, and the loop labels' precision and recall."""
    import subprocess

    log = Path(args.log)
    log.parent.mkdir(parents=True, exist_ok=True)
    done = set()
    if args.skip_done and log.is_file():
        for ln in log.read_text().splitlines():
            r = json.loads(ln)
            if _suite_row_counts(r, args.suite_commits, args.suite_odometry_commits):
                done.add((r["rig"], r["traj"], r["seed"], r["mode"]))
    chosen = [x for x in SUITE if args.suite == "all" or x[3] == args.suite][: args.suite_first]
    for rig, traj, seed, split in chosen:
        todo = [m for m in modes if (rig, traj, seed, m) not in done]
        if not todo:
            continue
        # Each (sequence, mode) in a process of its own: one process running several modes ran out
        # of memory mappings (XLA's CPU backend maps each compiled kernel; "LLVM ERROR: Unable to
        # allocate section memory" or a segfault after 12 to 18 mode runs with jax.clear_caches()
        # between sequences, and in the fourth mode of one sequence; vm.max_map_count 65530).
        for m in todo:
            cmd = [sys.executable, __file__, "--rig", rig, "--seed", str(seed), "--offset", str(args.suite_offset),
                   "--duration", str(args.suite_duration), "--size", str(args.size), "--modes", m,
                   "--flow", args.flow, "--log", str(log), "--suite-row", split]
            if rig == "tumvi":
                cmd += ["--traj", traj]
            for kv in args.backend:
                cmd += ["--backend", kv]
            for kv in args.slam:
                cmd += ["--slam", kv]
            print(f"[suite] {rig} {traj} seed {seed} ({split}): {m}", file=sys.stderr, flush=True)
            res = subprocess.run(cmd)
            if res.returncode:
                print(f"[suite] {rig} {traj} seed {seed} {m}: exit {res.returncode}, no row", file=sys.stderr, flush=True)
    summarize_suite(log, args.suite_commits, args.suite_odometry_commits)


def summarize_suite(log: Path | list[Path], commits: list[str], odometry_commits: list[str] = ()) -> None:
    """Per sequence: VO, VO-SLAM, VIO, SLAM frame ATE and the SLAM / odometry ratios; medians per
    split; the loop labels (SLAM modes) pooled: precision, recall, wrong loops. Rows of
    ``commits`` (a later row of a (sequence, mode) replaces an earlier one), VO and VIO rows also
    of ``odometry_commits``."""
    logs = log if isinstance(log, list) else [log]
    rows = [json.loads(ln) for lg in logs for ln in lg.read_text().splitlines() if ln.strip()]
    rows = [r for r in rows if _suite_row_counts(r, commits, odometry_commits)]
    rows.sort(key=lambda r: r.get("commit") in commits)  # rows of ``commits`` last: they win
    seqs: dict = {}
    for r in rows:
        seqs.setdefault((r["split"], r["rig"], r["traj"], r["seed"]), {})[r["mode"]] = r
    print("\n| split | sequence | seed | VO | VO-SLAM | VIO | SLAM | VO-SLAM / VO | SLAM / VIO | loops (cand.) | precision |")
    print("|---|---|---|---|---|---|---|---|---|---|---|")
    ratios: dict = {}
    acc = cor = 0
    for (split, rig, traj, seed), m in sorted(seqs.items()):
        ate = {k: (100 * m[k]["ate_m"] if k in m else None) for k in ("vo", "vo-slam", "vio", "slam")}
        r1 = ate["vo-slam"] / ate["vo"] if ate["vo"] and ate["vo-slam"] is not None else None
        r2 = ate["slam"] / ate["vio"] if ate["vio"] and ate["slam"] is not None else None
        ratios.setdefault(split, []).append((r1, r2))
        lab = [m[k]["loop_labels"] for k in ("vo-slam", "slam") if k in m]
        a_, c_ = sum(x["accepted"] for x in lab), sum(x["accepted_correct"] for x in lab)
        acc, cor = acc + a_, cor + c_
        loops = " / ".join(f"{x['accepted']} ({x['candidates']})" for x in lab) or "–"
        fmt = lambda v, u="": "–" if v is None else f"{v:.2f}{u}"  # noqa: E731
        print(f"| {split} | {rig} {traj} | {seed} | {fmt(ate['vo'], ' cm')} | {fmt(ate['vo-slam'], ' cm')} | "
              f"{fmt(ate['vio'], ' cm')} | {fmt(ate['slam'], ' cm')} | {fmt(r1, 'x')} | {fmt(r2, 'x')} | {loops} | "
              f"{fmt(c_ / a_ if a_ else None)} |")
    for split, rr in sorted(ratios.items()):
        v1 = [x for x, _ in rr if x is not None]
        v2 = [y for _, y in rr if y is not None]
        print(f"{split}: median VO-SLAM / VO {np.median(v1) if v1 else float('nan'):.2f}x (max "
              f"{max(v1) if v1 else float('nan'):.2f}x), median SLAM / VIO {np.median(v2) if v2 else float('nan'):.2f}x "
              f"(max {max(v2) if v2 else float('nan'):.2f}x), {len(rr)} sequences")
    print(f"loop precision over the suite: {cor}/{acc} = {cor / acc if acc else float('nan'):.3f}")


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--rig", choices=("tumvi", "hilti"), default="tumvi",
                    help="tumvi: stereo rig on --traj; hilti: the 4-camera Hilti 2022 rig on the dense exp06 "
                         "trajectory (returns to its start), with the Hilti score")
    ap.add_argument("--traj", default="room1", help="TUM-VI room trajectory (room1..room6)")
    ap.add_argument("--motion", default=None, choices=("figure8", "circle", "oneway"),
                    help="instead of --traj: a parametric motion (figure8, circle: in a room, revisits throughout; "
                         "oneway: along a corridor as long as the walk, no revisit)")
    ap.add_argument("--blockage", default=None, metavar="T0,T1",
                    help="every camera black from T0 to T1 seconds into the sequence (the IMU bridges it in VIO)")
    ap.add_argument("--lazy", action="store_true",
                    help="render frames on demand instead of holding the whole sequence in memory (for peak-RSS "
                         "comparisons across durations)")
    ap.add_argument("--offset", type=float, default=10.0, help="seconds into the trajectory")
    ap.add_argument("--duration", type=float, default=120.0)
    ap.add_argument("--size", type=int, default=128)
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--modes", default="vo,vo-slam")
    ap.add_argument("--flow", default="classical", choices=("classical", "oracle"),
                    help="the frontend's correspondences: DIS, or exact ones from the simulator (which "
                         "errors are the flow's)")
    ap.add_argument("--progress", action="store_true")
    ap.add_argument("--log", default=str(ROOT / "benchmarks" / "logs" / "issue13" / "bench_slam.jsonl"),
                    help="JSON-lines file a row per mode is appended to")
    ap.add_argument("--backend", action="append", default=[], metavar="FIELD=VALUE",
                    help="a BackendConfig field for the SLAM modes (repeatable), e.g. imu_factors=all")
    ap.add_argument("--slam", action="append", default=[], metavar="FIELD=VALUE",
                    help="a SlamConfig field for every mode (repeatable), e.g. relative_pose_mean=estimate")
    ap.add_argument("--capture", default=None, metavar="PATH",
                    help="pickle the keyframe store, loops and ground truth as the final BA of the (last) SLAM mode "
                         "gets them, for offline replays of the backend (benchmarks/bench_pgo_replay.py)")
    ap.add_argument("--suite", default=None, choices=("tune", "heldout", "all"),
                    help="the held-out loop-closure suite (SUITE: 4 TUM-VI rooms x 2 seeds + Hilti, 60 s each) "
                         "instead of one sequence; rows get suite/split fields; a summary table at the end")
    ap.add_argument("--suite-duration", type=float, default=60.0)
    ap.add_argument("--suite-offset", type=float, default=10.0)
    ap.add_argument("--skip-done", action="store_true",
                    help="with --suite: skip (sequence, mode) pairs that already have a row of this commit in --log")
    ap.add_argument("--summary", action="store_true",
                    help="with --suite: only print the summary of --log's rows (--log A,B: of several logs)")
    ap.add_argument("--suite-first", type=int, default=None, help="with --suite: only the split's first N sequences")
    ap.add_argument("--suite-row", default=None, help=argparse.SUPPRESS)  # one suite sequence (run_suite's child)
    ap.add_argument("--suite-commits", default=None, metavar="C1,C2",
                    help="with --suite: the commits whose rows --skip-done and the summary take (default: this "
                         "one); for rows of earlier commits whose benchmarked code is the same")
    ap.add_argument("--suite-odometry-commits", default="", metavar="C1,C2",
                    help="with --suite: also take VO and VIO rows (which run no backend) of these commits, for a "
                         "change to the backend alone")
    ap.add_argument("--pgo-scaling", action="store_true",
                    help="only the BA's cost against the number of keyframes (pcg vs dense Cholesky)")
    args = ap.parse_args()
    if args.pgo_scaling:
        sys.path.insert(0, str(ROOT))
        pgo_scaling()
        return
    backend_kw, slam_kw = {}, {}
    for kv_list, into in ((args.backend, backend_kw), (args.slam, slam_kw)):
        for kv in kv_list:
            k, _, v = kv.partition("=")
            try:
                into[k] = ast.literal_eval(v)
            except (ValueError, SyntaxError):
                into[k] = v
    modes = args.modes.split(",")
    bad = [m for m in modes if m not in MODES]
    if bad:
        raise SystemExit(f"--modes: unknown {bad}; choose from {sorted(MODES)}")
    from bamf_jax.commands._common import enable_compilation_cache

    enable_compilation_cache()
    if args.suite:
        args.suite_commits = (args.suite_commits or provenance()["commit"]).split(",")
        args.suite_odometry_commits = [c for c in args.suite_odometry_commits.split(",") if c]
    if args.suite and args.summary:
        # --summary reads several logs, comma-separated, in order (a later row wins)
        summarize_suite([Path(x) for x in args.log.split(",")], args.suite_commits, args.suite_odometry_commits)
        return
    if args.suite:
        run_suite(args, backend_kw, slam_kw, modes)
        return
    syn = make_sequence(args)
    path = float(np.sum(np.linalg.norm(np.diff(syn.frame_ground_truth.wxyz_xyz[:, 4:], axis=0), axis=1)))
    if args.capture:
        capture_final_ba(args.capture, syn)
    rows = []
    log = Path(args.log)
    log.parent.mkdir(parents=True, exist_ok=True)
    prov = provenance()
    for m in modes:
        r = run_mode(syn, m, args.size, args.progress, args.rig, backend_kw, slam_kw, args.flow)
        r.update(flow=args.flow, backend_kw=backend_kw if "slam" in m else None, slam_kw=slam_kw, traj=args.traj, offset_s=args.offset, duration_s=args.duration, size=args.size, seed=args.seed,
                 path_m=path, lazy=args.lazy, blockage=args.blockage, **prov)
        if args.suite_row:
            r.update(suite=True, split=args.suite_row, rig=args.rig)
        rows.append(r)
        with open(log, "a") as f:
            f.write(json.dumps(r, default=float) + "\n")
        print(json.dumps(r, default=float), file=sys.stderr, flush=True)
    h = args.size * 3 // 4 if args.rig == "hilti" else args.size
    print(f"\n{args.traj} from {args.offset:g} s, {args.duration:g} s, {args.size}x{h}, seed {args.seed}, "
          f"path {path:.1f} m")
    print("| mode | frame ATE | kf ATE | final err | Sim3 ATE (scale) | keyframes | loops (cand.) | backend s | wall s |")
    print("|---|---|---|---|---|---|---|---|---|")
    for r in rows:
        bs = sum(r["backend_s"].values()) if "backend_s" in r else 0.0
        loops = f"{r['loops']} ({r['candidates']})" if "loops" in r else "–"
        hs = "" if not r.get("hilti") else f" Hilti score {r['hilti']['score']:.1f} ({r['hilti']['points']} points)"
        print(f"| {r['mode']} | {100 * r['ate_m']:.2f} cm | {100 * r['ate_kf_m']:.2f} cm | {100 * r['final_err_m']:.2f} cm | "
              f"{100 * r['ate_sim3_m']:.2f} cm ({r['sim3_scale']:.4f}) | {r['keyframes']} | {loops} | {bs:.1f} | {r['wall_s']:.0f} |{hs}")
    for r in rows:  # an appearance loop's pair was not a frame-distance candidate: its induced flow
        app = np.array([d for *_, det, d in r.get("loops_detail", []) if det == "appearance"])  # was over the threshold
        if len(app):
            blind = app >= 500.0  # frame_distances: 1000 for a direction where under min_valid of the grid reprojects
            print(f"{r['mode']}: {len(app)} loops found by appearance only; their frame distance at detection: min "
                  f"{app.min():.1f} grid px (threshold {r['frame_distance_threshold_px']:.1f}), {int(blind.sum())} with under "
                  f"half the grid reprojecting in at least one direction")
    base = {r["mode"]: r for r in rows}
    for odo, sl in (("vo", "vo-slam"), ("vio", "slam"), ("vo", "vo-slam-dist"), ("vio", "slam-dist"),
                    ("vo-slam-dist", "vo-slam"), ("slam-dist", "slam")):
        if odo in base and sl in base:
            print(f"{sl} / {odo} frame ATE: {base[sl]['ate_m'] / base[odo]['ate_m']:.2f}x, "
                  f"final error {base[sl]['final_err_m'] / max(base[odo]['final_err_m'], 1e-12):.2f}x")


if __name__ == "__main__":
    main()
