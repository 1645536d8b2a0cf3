"""Offline replays of the backend's final global optimisation (issue 13).

A SLAM run takes ten minutes on the Hilti sequence; its final BA takes seconds. This script
loads what the final BA of one run got (``bench_slam.py --capture PATH``: the keyframe store,
the accepted loops, the backend config, and the exact ground truth of every frame) and runs the
production ``Backend._run_ba`` on it again under variants of the config, printing for each the
keyframe ATE (SE3 alignment) against the truth. It also measures the loops themselves: the error
and NEES of each loop's refined relative pose against the truth, beside the odometry factors'.

    python benchmarks/bench_slam.py --rig hilti --offset 2 --duration 140 --size 256 --modes slam \\
        --capture /tmp/hilti.pkl
    python benchmarks/bench_pgo_replay.py /tmp/hilti.pkl --variant imu_factors=all --variant factor_cov_scale=100

A variant is one or more ``FIELD=VALUE`` of ``BackendConfig`` joined by ``,``; the special fields
``loops`` (``all``, ``none``, ``relpose``: every loop as a relative-pose factor) and
``max_loop_d2`` (drop loops whose gate d², uninflated, is above) change which loops enter, as do
``min_confident`` and ``max_residual_px`` tighter than the run's (filters on its loops), and
``window=ba`` makes the keyframes still in the frontend's window variables of the BA (the
backend before 2026-12-16; default ``rigid``: they move with the newest stored keyframe). A
replay is not the run: the online corrections the backend made during the run are already in
the captured poses, and the loops found depend on them.
"""

from __future__ import annotations

import argparse
import ast
import dataclasses
import json
import pickle
import sys
import time
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]


def load(path: str):
    with open(path, "rb") as f:
        return pickle.load(f)


def make_backend(blob: dict, cfg):
    """A ``Backend`` holding the captured store and loops (no flow, no retrieval: the final BA
    uses neither)."""
    from bamf_jax.backend.backend import Backend, Loop
    from bamf_jax.backend.store import KeyframeStore

    K = len(blob["keys"])
    C, h, w = blob["disps"].shape[1:]
    st = KeyframeStore(C, h, w, 0, 0, 0, capacity=max(K, 1))
    st.keys = list(blob["keys"])
    st.index = {k: i for i, k in enumerate(st.keys)}
    st._T[:K], st._v[:K], st._bias[:K], st._disps[:K] = blob["T"], blob["v"], blob["bias"], blob["disps"]
    st.factors = [dataclasses.replace(f) for f in blob["factors"]]
    st.imu = list(blob["imu"])
    bk = object.__new__(Backend)
    bk.cfg, bk.inertial, bk.gravity, bk.rig, bk.store = cfg, blob["inertial"], blob["gravity"], blob["rig"], st
    bk.loops = [Loop(**lp) for lp in blob["loops"]]
    bk.calls, bk.timing, bk._since_ba, bk._pending_loops = [], {"semi_pose_graph_ba": 0.0, "final_ba": 0.0}, 0, 0
    bk.imu_bridged = 0
    bk.scale, bk.scale_rejected = 1.0, None
    return bk


def kf_ate(blob: dict, T: np.ndarray, align: str = "se3") -> tuple[float, float]:
    """(keyframe ATE rmse, last keyframe's error) in metres, SE3 (or ``align``) alignment."""
    from bamf_jax.eval import ate
    from bamf_jax.io import Trajectory

    keys = np.asarray(blob["keys"])
    order = np.argsort(keys)
    gt = blob["gt"]
    est = Trajectory(blob["ts_ns"][keys[order]], np.asarray(T)[order])
    ref = Trajectory(blob["ts_ns"], gt["T"])
    a = ate(est, ref, align_method=align)
    return float(a.stats.rmse), float(a.errors[-1])


def relative_errors(blob: dict) -> dict:
    """Errors of the loops' and the odometry factors' relative poses against the truth."""
    from bamf_jax.geometry import host_se3

    gt = blob["gt"]["T"]

    def err(ki, kj, T_ij, cov):
        T_gt = host_se3.compose(host_se3.inverse(gt[ki]), gt[kj])
        e = host_se3.log(host_se3.compose(host_se3.inverse(T_gt), np.asarray(T_ij, np.float64)))
        return float(np.linalg.norm(e[:3])), float(np.degrees(np.linalg.norm(e[3:]))), float(e @ np.linalg.solve(cov, e))

    out = {}
    loops = [err(lp["key_a"], lp["key_b"], lp["T_ab"], lp["cov"]) for lp in blob["loops"]]
    odo = [err(f.key_i, f.key_j, f.T_ij, f.cov) for f in blob["factors"]]
    for name, rows in (("loops", loops), ("odometry", odo)):
        if rows:
            a = np.array(rows)
            out[name] = {"n": len(rows), "t_err_median_cm": 100 * float(np.median(a[:, 0])),
                         "t_err_p90_cm": 100 * float(np.percentile(a[:, 0], 90)),
                         "r_err_median_deg": float(np.median(a[:, 1])), "nees_median": float(np.median(a[:, 2])),
                         "nees_mean": float(np.mean(a[:, 2]))}
    if loops:
        out["loop_rows"] = [dict(key_a=lp["key_a"], key_b=lp["key_b"], t_err_cm=100 * e[0], r_err_deg=e[1], nees=e[2],
                                 d2=lp["d2"], median_px=lp["median_px"], confident=lp["confident"],
                                 detector=lp["detector"]) for lp, e in zip(blob["loops"], loops)]
    return out


def parse_variant(text: str) -> dict:
    kw = {}
    for kv in filter(None, text.split(",")):
        k, _, v = kv.partition("=")
        try:
            kw[k] = ast.literal_eval(v)
        except (ValueError, SyntaxError):
            kw[k] = v
    return kw


def n_window(blob: dict) -> int:
    """The keyframes that were still in the frontend's window (the capture's tail); older captures
    without the count: the trailing keyframes linked by no relative-pose factor."""
    if "n_window" in blob:
        return int(blob["n_window"])
    keys, have = blob["keys"], {(f.key_i, f.key_j) for f in blob["factors"]}
    n = 1
    while n < len(keys) and (keys[-n - 1], keys[-n]) not in have:
        n += 1
    return n


def split_window(blob: dict) -> dict:
    """The capture without its window's keyframes (and every factor and loop touching them)."""
    m = len(blob["keys"]) - n_window(blob)
    win = set(blob["keys"][m:])
    out = dict(blob)
    out.update(keys=list(blob["keys"][:m]), T=blob["T"][:m], v=blob["v"][:m], bias=blob["bias"][:m],
               disps=blob["disps"][:m], imu=blob["imu"][:m],
               factors=[f for f in blob["factors"] if f.key_i not in win and f.key_j not in win],
               loops=[lp for lp in blob["loops"] if lp["key_a"] not in win and lp["key_b"] not in win])
    return out


def replay(blob: dict, kw: dict) -> dict:
    """``Backend.finish``'s final optimisation under a variant: the stored keyframes optimised,
    the window's moved rigidly with the newest one's correction (``window=ba``: the window's
    keyframes are variables of the BA too, as before 2026-12-16's change)."""
    kw = dict(kw)
    loops = kw.pop("loops", "all")
    max_d2 = kw.pop("max_loop_d2", None)
    window = kw.pop("window", "rigid")
    cfg = dataclasses.replace(blob["cfg"], **kw)
    bk = make_backend(blob if window == "ba" else split_window(blob), cfg)
    if loops == "none":
        bk.loops = []
    elif loops == "relpose":
        bk.cfg = cfg = dataclasses.replace(cfg, loop_edge_capacity=1)  # no loop's edges fit: all as relative poses
    if max_d2 is not None:
        # the gate's statistic ÷ κ, as the logged rows of this option used it (the candidates'
        # ``d2_uninflated`` is the statistic without κ: the gate's × κ)
        bk.loops = [lp for lp in bk.loops if lp.d2 / cfg.gate_cov_scale <= max_d2]
    # Tighter verification thresholds than the run's act as filters on its accepted loops (looser
    # ones cannot be replayed: the rejected candidates were not kept).
    bk.loops = [lp for lp in bk.loops if lp.confident >= cfg.min_confident and lp.median_px <= cfg.max_residual_px]
    t = time.perf_counter()
    before = bk.store.T_w_b[-1].copy()
    bk._run_ba(cfg.final_iters, "final")
    dt = time.perf_counter() - t
    T = blob["T"].copy()
    T[: len(bk.store)] = bk.store.T_w_b
    full = make_backend(blob, cfg)
    full.store.set_poses(T)
    if window != "ba":
        R, tr = bk._correction(before)
        full.store.move_entries(len(bk.store), R, tr)
    if bk.scale != 1.0:  # final_scale, as Backend.finish does
        full.store.rescale(bk.scale, full.store.T_w_b[0, 4:].copy())
    T = full.store.T_w_b.copy()
    a, fin = kf_ate(blob, T)
    c = bk.calls[-1]
    return {"variant": {**kw, "loops": loops, "max_loop_d2": max_d2, "window": window}, "kf_ate_cm": 100 * a,
            "last_kf_err_cm": 100 * fin, "kf_ate_sim3_cm": 100 * kf_ate(blob, T, "sim3")[0], "scale": bk.scale,
            "scale_estimate": (bk.scale_rejected or bk.calls[0]).get("scale"),
            "scale_sigma": bk.scale_rejected["sigma"] if bk.scale_rejected else bk.calls[0].get("scale_sigma"),
            "scale_rejected": bk.scale_rejected, "loops_used": len(bk.loops), "status": c["status"],
            "cost_before": c["cost_before"], "cost_after": c["cost_after"], "seconds": dt,
            "n_loops_total": len(blob["loops"])}


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("capture")
    ap.add_argument("--variant", action="append", default=[], metavar="FIELD=VALUE[,FIELD=VALUE]")
    ap.add_argument("--log", default=None)
    ap.add_argument("--loop-rows", action="store_true", help="print every loop's error against the truth")
    args = ap.parse_args()
    sys.path.insert(0, str(ROOT))
    from bamf_jax.commands._common import enable_compilation_cache

    enable_compilation_cache()
    blob = load(args.capture)
    a0, f0 = kf_ate(blob, blob["T"])
    rel = relative_errors(blob)
    rows = [{"variant": "captured poses (before the final BA)", "kf_ate_cm": 100 * a0, "last_kf_err_cm": 100 * f0,
             "kf_ate_sim3_cm": 100 * kf_ate(blob, blob["T"], "sim3")[0]}]
    for v in ["", *args.variant]:
        r = replay(blob, parse_variant(v))
        rows.append(r)
        print(json.dumps(r, default=float), file=sys.stderr, flush=True)
    print(f"{len(blob['keys'])} keyframes, {len(blob['factors'])} relative-pose factors, {len(blob['loops'])} loops")
    for name in ("odometry", "loops"):
        if name in rel:
            e = rel[name]
            print(f"{name}: {e['n']} relative poses, translation error median {e['t_err_median_cm']:.2f} cm "
                  f"(p90 {e['t_err_p90_cm']:.2f}), rotation {e['r_err_median_deg']:.3f} deg, NEES median "
                  f"{e['nees_median']:.0f} mean {e['nees_mean']:.0f}")
    if args.loop_rows:
        for r in rel.get("loop_rows", []):
            print(json.dumps(r, default=float))
    print("| variant | kf ATE cm | last kf err cm | kf ATE sim3 cm | scale applied (estimate ± σ) | loops | cost before -> after |")
    print("|---|---|---|---|---|---|---|")
    for r in rows:
        cost = f"{r['cost_before']:.3g} -> {r['cost_after']:.3g}" if "cost_before" in r else "–"
        print(f"| {r['variant']} | {r['kf_ate_cm']:.2f} | {r['last_kf_err_cm']:.2f} | {r['kf_ate_sim3_cm']:.2f} | "
              f"{r.get('scale', 1.0):.5f} ({r.get('scale_estimate') or 1.0:.5f} ± {r.get('scale_sigma') or 0.0:.5f}) | "
              f"{r.get('loops_used', '–')} | {cost} |")
    if args.log:
        with open(args.log, "a") as fh:
            fh.write(json.dumps({"capture": args.capture, "rows": rows, "relative": {k: v for k, v in rel.items()
                                                                                   if k != "loop_rows"},
                                 "date": time.strftime("%Y-%m-%d %H:%M")}, default=float) + "\n")


if __name__ == "__main__":
    main()
