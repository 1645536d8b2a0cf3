"""One default ``bamf train`` step, end to end, as a user runs it (issue 27: "bamf train with its
defaults crashes here").

    python benchmarks/bench_train_default.py [--seed 5] [--log benchmarks/logs/issue27/bench_train_default.jsonl]

Runs ``bamf train OUT --steps 1 --seed SEED`` (every other setting the command's default: 7-frame
clips, 15 update + BA iterations unrolled, DROID's edge graph, 128x128, batch 1, one TUM-VI
camera) in a subprocess on an empty compilation cache, and samples the child every 0.5 s: its
resident memory and its memory mappings (``/proc/PID/maps``; XLA's CPU backend loads each
compiled kernel with about three, and the kernel caps them at ``vm.max_map_count``). Recorded:
exit status, wall time, the compile time the command printed ("compiling the training step ...:
done in X s"), peak RSS (the child's ``ru_maxrss``), peak mappings against the limit, the
step's loss. One JSON row with provenance."""

from __future__ import annotations

import argparse
import json
import os
import re
import resource
import subprocess
import sys
import tempfile
import threading
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT / "benchmarks"))
from _provenance import provenance  # noqa: E402


def _sample(pid: int, peak: dict, done: threading.Event) -> None:
    while not done.wait(0.5):
        try:
            with open(f"/proc/{pid}/maps", "rb") as f:
                peak["maps"] = max(peak["maps"], sum(1 for _ in f))
            with open(f"/proc/{pid}/status") as f:
                rss = next(int(ln.split()[1]) for ln in f if ln.startswith("VmRSS:"))
            peak["rss_kb"] = max(peak["rss_kb"], rss)
        except (OSError, StopIteration):
            pass


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--seed", type=int, default=5)
    ap.add_argument("--log", default=str(ROOT / "benchmarks" / "logs" / "issue27" / "bench_train_default.jsonl"))
    args = ap.parse_args()
    with tempfile.TemporaryDirectory() as tmp:
        out, cache = Path(tmp) / "run", Path(tmp) / "cache"
        argv = [sys.executable, "-m", "bamf_jax.cli", "train", str(out), "--steps", "1", "--seed", str(args.seed)]
        env = {**os.environ, "BAMF_JAX_CACHE": str(cache)}
        t0 = time.perf_counter()
        proc = subprocess.Popen(argv, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, env=env, cwd=ROOT)
        peak, done = {"maps": 0, "rss_kb": 0}, threading.Event()
        th = threading.Thread(target=_sample, args=(proc.pid, peak, done), daemon=True)
        th.start()
        err_lines = []
        for line in proc.stderr:  # shown as it comes (the command says what it does)
            sys.stderr.write(line)
            err_lines.append(line)
        stdout = proc.stdout.read()
        code = proc.wait()
        done.set()
        wall = time.perf_counter() - t0
    err = "".join(err_lines)
    compile_s = re.search(r"compiling the training step[^\n]*: done in ([0-9.]+) s", err)
    loss = re.search(r"loss ([0-9.]+)", stdout)
    header = next((ln for ln in err.splitlines() if ln.startswith("training ")), "")
    with open("/proc/sys/vm/max_map_count") as f:
        limit = int(f.read())
    row = {"bench": "bench_train_default", "argv": argv[3:], "config": header, "exit_code": code, "wall_s": wall,
           "compile_s": float(compile_s.group(1)) if compile_s else None,
           "peak_rss_mb": resource.getrusage(resource.RUSAGE_CHILDREN).ru_maxrss / 1024,
           "peak_rss_sampled_mb": peak["rss_kb"] / 1024, "peak_maps": peak["maps"], "max_map_count": limit,
           "loss": float(loss.group(1)) if loss else None, "load_avg": os.getloadavg()[0], **provenance()}
    print(f"exit {code}, {wall:.0f} s wall, compile {row['compile_s']} s, peak RSS {row['peak_rss_mb']:.0f} MB, "
          f"peak mappings {peak['maps']} of {limit}, loss {row['loss']}")
    Path(args.log).parent.mkdir(parents=True, exist_ok=True)
    with open(args.log, "a") as f:
        f.write(json.dumps(row) + "\n")
    sys.exit(0 if code == 0 else 1)


if __name__ == "__main__":
    main()
