"""The backend's final optimisation: what its first call costs on an empty compilation cache
(issue 27: "the final optimisation's program took 28 s cold").

    python benchmarks/bench_slam.py --rig tumvi --traj room2 --offset 5 --duration 20 --size 128 \\
        --modes slam --capture /tmp/cap.pkl --log /tmp/cap_log.jsonl
    python benchmarks/bench_final_compile.py /tmp/cap.pkl

From one capture (``bench_slam.py --capture``: the store and loops the final optimisation of a
SLAM run got) it runs, each in a fresh process with an empty persistent compilation cache of its
own, the two orders a run can see:

* ``final_cold``: the final call alone, first in its process (a run whose backend made no online
  call, or made them at another keyframe capacity), then once more (the call without compiling);
* ``final_after_online``: one online call first (``BackendConfig.iters``, the roll/pitch prior,
  the "gaps" IMU factors: what a loop triggers during a run), then the final call, timed: what a
  run that closed loops waits for at its end.

Printed: seconds of each call, and the compile share (first call minus the repeat). One JSON row
per case with provenance to ``--log``."""

from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
import tempfile
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT / "benchmarks"))
from _provenance import provenance  # noqa: E402


def _child(capture: str, case: str) -> dict:
    sys.path.insert(0, str(ROOT))
    sys.path.insert(0, str(ROOT / "benchmarks"))
    import jax  # noqa: F401  (imported before the clock starts)

    from bench_pgo_replay import load, make_backend, split_window

    blob = load(capture)
    bk = make_backend(split_window(blob), blob["cfg"])
    cfg = bk.cfg
    out = {"case": case, "keyframes": len(bk.store), "loops": len(bk.loops), "inertial": bool(bk.inertial)}

    def timed(iters, kind):
        t = time.perf_counter()
        bk._run_ba(iters, kind)
        return time.perf_counter() - t

    if case == "final_after_online":
        out["online_first_s"] = timed(cfg.iters, "periodic")
        out["online_again_s"] = timed(cfg.iters, "periodic")
    out["final_first_s"] = timed(cfg.final_iters, "final")
    out["final_again_s"] = timed(cfg.final_iters, "final")
    out["final_compile_s"] = out["final_first_s"] - out["final_again_s"]
    out["scale"], out["status"] = bk.scale, bk.calls[-1]["status"]
    return out


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("capture")
    ap.add_argument("--cases", default="final_cold,final_after_online")
    ap.add_argument("--log", default=str(ROOT / "benchmarks" / "logs" / "issue27" / "bench_final_compile.jsonl"))
    ap.add_argument("--child", default=None, help=argparse.SUPPRESS)
    args = ap.parse_args()
    if args.child:
        print(json.dumps(_child(args.capture, args.child)))
        return
    prov = provenance()
    for case in args.cases.split(","):
        with tempfile.TemporaryDirectory() as cache:
            env = {**os.environ, "BAMF_JAX_CACHE": cache, "JAX_COMPILATION_CACHE_DIR": cache}
            t = time.perf_counter()
            res = subprocess.run([sys.executable, __file__, args.capture, "--child", case], env=env,
                                 capture_output=True, text=True)
            if res.returncode:
                sys.exit(f"{case}: the child failed:\n{res.stderr[-3000:]}")
            row = {"bench": "bench_final_compile", **json.loads(res.stdout.strip().splitlines()[-1]),
                   "capture": os.path.basename(args.capture), "process_s": time.perf_counter() - t,
                   "load_avg": os.getloadavg()[0], **prov}
        parts = [f"{k.replace('_s', '')} {row[k]:.1f} s" for k in
                 ("online_first_s", "online_again_s", "final_first_s", "final_again_s") if k in row]
        print(f"{case}: {', '.join(parts)}; final compile {row['final_compile_s']:.1f} s "
              f"({row['keyframes']} keyframes, {row['loops']} loops)", flush=True)
        Path(args.log).parent.mkdir(parents=True, exist_ok=True)
        with open(args.log, "a") as f:
            f.write(json.dumps(row) + "\n")


if __name__ == "__main__":
    main()
