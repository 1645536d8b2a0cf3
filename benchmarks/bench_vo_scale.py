"""Where VO's metric scale error comes from on the held-out suite's Hilti stretch (issue 28).

    python benchmarks/bench_vo_scale.py [--rig hilti|tumvi] [--traj room4] [--log LOG]

Two measurements, one JSON row each, appended to ``benchmarks/logs/issue28/bench_vo_scale.jsonl``:

1. ``kind=segments``: VO (``--mode vo``, 60 s from 10 s, 128 px wide, seed 1) with DIS and with the
   simulator's exact correspondences (``--flow oracle``); the SE3 and Sim3 frame ATE, the Sim3
   scale, and the scale of each 10 s stretch (true over estimated path length). A scale error
   that is the same in every stretch is a bias fixed early, not a drift; loops cannot correct it.
2. ``kind=dis_bias``: OpenCV DIS (``ClassicalFlow``, the frontend's settings) on the rendered
   images against the exact targets from the simulator's range maps and poses, at the grid
   centres, confident pixels: the stereo pair (camera 0 → 1 of one frame) and a temporal pair
   (camera 0, frame k → k + 4), cold; and warm-started at a prediction made with every range
   × 0.9 and × 1.1, reporting the fraction of the prediction's error the flow keeps (0: DIS
   recovers the truth, 1: it returns the prediction).
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent))
from _provenance import ROOT, provenance  # noqa: E402


def _sequence(rig: str, traj: str, size: int, duration: float, seed: int = 1):
    import bench_slam as B

    args = argparse.Namespace(rig=rig, size=size, offset=10.0, duration=duration, seed=seed, blockage=None,
                              motion=None, lazy=False, traj=traj)
    return B.make_sequence(args)


def segments(rig: str, traj: str, size: int) -> list[dict]:
    from bamf_jax.config import SlamConfig
    from bamf_jax.eval import ate
    from bamf_jax.slam import run

    syn = _sequence(rig, traj, size, 60.0)
    gt = syn.frame_ground_truth
    rows = []
    for flow in ("classical", "oracle"):
        if rig == "hilti":
            cfg = SlamConfig.hilti2022(image_size=(size, size * 3 // 4), cameras=None, mode="vo")
        else:
            cfg = SlamConfig.tumvi(image_size=(size, size), mode="vo")
        t = time.perf_counter()
        res = run(syn.to_sequence(), cfg, flow=flow, progress=False)
        wall = time.perf_counter() - t
        a, s = ate(res.trajectory, gt, align_method="se3"), ate(res.trajectory, gt, align_method="sim3")
        est, tru = res.trajectory.wxyz_xyz[:, 4:], gt.wxyz_xyz[:, 4:]
        seg = len(est) // 6
        ratios = []
        for i in range(6):
            sl = slice(i * seg, (i + 1) * seg + 1)
            le = np.sum(np.linalg.norm(np.diff(est[sl], axis=0), axis=1))
            lt = np.sum(np.linalg.norm(np.diff(tru[sl], axis=0), axis=1))
            ratios.append(float(lt / le))
        rows.append({"kind": "segments", "rig": rig, "traj": traj, "size": size, "flow": flow, "ate_m": a.stats.rmse,
                     "ate_sim3_m": s.stats.rmse, "sim3_scale": s.alignment.scale, "segment_scales": ratios,
                     "wall_s": wall})
        print(f"{flow}: SE3 ATE {100 * a.stats.rmse:.2f} cm, Sim3 {100 * s.stats.rmse:.2f} cm (scale "
              f"{s.alignment.scale:.4f}); 10 s stretches: {' '.join(f'{r:.4f}' for r in ratios)}", flush=True)
    return rows


def dis_bias(rig_name: str, traj: str, size: int) -> dict:
    import jax.numpy as jnp
    import jaxlie

    from bamf_jax.flow._grid import full_to_grid, grid_points, sample
    from bamf_jax.flow.classical import ClassicalFlow

    syn = _sequence(rig_name, traj, size, 4.0)
    rig = syn.calibration.rig
    H, W = syn.images.shape[-2:]
    flow = ClassicalFlow(rig.lens_masks(), stride=8)
    p = grid_points(W, H, 8)
    gt = syn.frame_ground_truth.wxyz_xyz

    def truth(k, ca, l, cb, range_factor=1.0):
        bear, ok = rig.camera(ca).unproject(jnp.asarray(p))
        bear = np.asarray(bear)
        bear = bear / np.linalg.norm(bear, axis=-1, keepdims=True)
        r = sample(syn.ranges[k, ca].astype(np.float32), p, nearest=True)
        T = (rig.extrinsic(cb) @ jaxlie.SE3(jnp.asarray(gt[l])).inverse() @ jaxlie.SE3(jnp.asarray(gt[k]))
             @ rig.extrinsic(ca).inverse())
        X = np.asarray(T.apply(jnp.asarray((bear * (r * range_factor)[..., None]).reshape(-1, 3)))).reshape(bear.shape)
        uv, okp = rig.camera(cb).project(jnp.asarray(X))
        return np.asarray(uv), np.asarray(okp) & np.asarray(ok) & (r > 0)

    out = {"kind": "dis_bias", "rig": rig_name, "traj": traj, "size": size}
    frames = range(0, 70, 5)
    for name, pair in (("stereo", lambda k: (k, 1)), ("temporal", lambda k: (k + 4, 0))):
        ratio, err, mag = [], [], []
        kept = {0.9: [], 1.1: []}
        for k in frames:
            l, cb = pair(k)
            tru, ok = truth(k, 0, l, cb)
            tgt, w = flow._edge(syn.images[k, 0], syn.images[l, cb], 0, cb, None)
            q = (tgt + 0.5) * 8 - 0.5
            d = tru - p
            n = np.linalg.norm(d, axis=-1)
            m = ok & (w[..., 0] > 0.5) & (n > 0.5)
            u = d[m] / n[m, None]
            ratio.append(np.sum((q[m] - p[m]) * u, -1) / n[m])
            err.append(np.linalg.norm(q[m] - tru[m], axis=-1))
            mag.append(n[m])
            for f in kept:
                pred, okp = truth(k, 0, l, cb, f)
                tgt, w = flow._edge(syn.images[k, 0], syn.images[l, cb], 0, cb, full_to_grid(pred, 8))
                q = (tgt + 0.5) * 8 - 0.5
                e = pred - tru
                m = ok & okp & (w[..., 0] > 0.5) & (np.linalg.norm(e, axis=-1) > 0.2)
                kept[f].append(np.sum((q - tru) * e, -1)[m] / np.sum(e * e, -1)[m])
        ratio, err = np.concatenate(ratio), np.concatenate(err)
        out[name] = {"pixels": int(ratio.size), "measured_over_true_median": float(np.median(ratio)),
                     "measured_over_true_mean": float(np.mean(ratio)), "abs_error_median_px": float(np.median(err)),
                     "true_flow_median_px": float(np.median(np.concatenate(mag))),
                     "warm_kept_fraction_median": {str(f): float(np.median(np.concatenate(v))) for f, v in kept.items()}}
        print(f"DIS {name}: measured/true along the flow, median {np.median(ratio):.4f} (mean {np.mean(ratio):.4f}), "
              f"|error| median {np.median(err):.3f} px, {ratio.size} pixels; warm start at ranges x0.9 / x1.1 keeps "
              + " / ".join(f"{out[name]['warm_kept_fraction_median'][str(f)]:+.3f}" for f in kept) + " of its error",
              flush=True)
    return out


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--rig", default="hilti", choices=("hilti", "tumvi"))
    ap.add_argument("--traj", default="exp06", help="tumvi: the room trajectory")
    ap.add_argument("--size", type=int, default=128)
    ap.add_argument("--skip-segments", action="store_true", help="only the DIS bias (seconds, not minutes)")
    ap.add_argument("--log", default=str(ROOT / "benchmarks" / "logs" / "issue28" / "bench_vo_scale.jsonl"))
    args = ap.parse_args()
    from bamf_jax.commands._common import enable_compilation_cache

    enable_compilation_cache()
    prov = provenance()
    rows = [dis_bias(args.rig, args.traj, args.size)]
    if not args.skip_segments:
        rows += segments(args.rig, args.traj, args.size)
    log = Path(args.log)
    log.parent.mkdir(parents=True, exist_ok=True)
    with open(log, "a") as f:
        for r in rows:
            f.write(json.dumps({**r, **prov}) + "\n")


if __name__ == "__main__":
    main()
