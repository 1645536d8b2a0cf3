"""Outputs as one set, interrupts that keep work (issue 14 acceptance).

* A signal during ``bamf run`` stops it after the current frame: the frames processed so far
  are written as a partial set (``stats.json``: ``complete: false``, ``frames_processed``),
  exit 130 (SIGINT) / 143 (SIGTERM), no temporary folder.
* A rerun into the same ``--out`` with ``--overwrite`` replaces the whole set (no stale files).
* A full disk while writing leaves the previous complete set, never a mix, and no temporaries.
* A non-finite flow stops the run with an error (exit 1) and a partial set, not a zero
  trajectory with exit 0.
* ``bamf synth`` killed by SIGTERM leaves nothing (it left a 19 MB hidden folder).

The SLAM runs here are a few frames of the 128×128 fixture sequence (compiled once per session).
"""

from __future__ import annotations

import errno
import json
import os
import signal
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from bamf_jax.cli import main
from bamf_jax.io import read_tum
from bamf_jax.io._atomic import atomic_dir, leftover_temporaries

RUN = ["--image-size", "128x128", "--mode", "vo", "--no-progress"]


def _signal_after(monkeypatch, k: int, signum: int) -> list[int]:
    """Deliver ``signum`` to this process at the first progress report of ``k`` or more frames
    done (the driver reports per frame, or per chunk); returns [frames done when it fired]."""
    from bamf_jax.slam import report

    fired: list[int] = []

    def progress(self, done, keyframes):
        if done >= k and not fired:
            fired.append(done)
            os.kill(os.getpid(), signum)

    monkeypatch.setattr(report.Progress, "__call__", progress)
    return fired


def _stats(out: Path) -> dict:
    return json.loads((out / "stats.json").read_text())


@pytest.mark.parametrize("signum, code", [(signal.SIGINT, 130), (signal.SIGTERM, 143)])
def test_interrupted_run_writes_a_partial_set_then_overwrite_replaces_it(signum, code, synth_dir, tmp_path, capsys,
                                                                           monkeypatch):
    out = tmp_path / "out"
    fired = _signal_after(monkeypatch, 5, signum)
    assert main(["run", str(synth_dir), "--out", str(out), "--max-frames", "30", *RUN]) == code
    err = capsys.readouterr().err
    k = fired[0]
    assert k < 30 and "Traceback" not in err and f"interrupted after {k} of 30 frames: partial result" in err, err
    s = _stats(out)
    assert s["complete"] is False and s["frames_processed"] == k and s["failure"] is None
    traj = read_tum(out / "trajectory.txt")
    assert len(traj) == k and np.isfinite(traj.wxyz_xyz).all()
    assert sorted(p.name for p in out.iterdir()) == ["keyframes.txt", "map.ply", "stats.json", "trajectory.png", "trajectory.txt"]
    assert leftover_temporaries(out) == []

    (out / "stale.txt").write_text("from a previous run")
    monkeypatch.undo()
    assert main(["run", str(synth_dir), "--out", str(out), "--max-frames", "8", "--overwrite", *RUN]) == 0
    s = _stats(out)
    assert s["complete"] is True and s["frames_processed"] == 8 and len(read_tum(out / "trajectory.txt")) == 8
    assert sorted(p.name for p in out.iterdir()) == ["keyframes.txt", "map.ply", "stats.json", "trajectory.png", "trajectory.txt"]
    assert leftover_temporaries(out) == []


def test_disk_full_while_writing_keeps_the_previous_set(synth_dir, tmp_path, capsys, monkeypatch):
    out = tmp_path / "out"
    assert main(["run", str(synth_dir), "--out", str(out), "--max-frames", "6", *RUN]) == 0
    before = {p.name: p.read_bytes() for p in out.iterdir()}
    import bamf_jax.io.outputs as outputs

    real = outputs.write_ply

    def full(path, *a, **k):  # the trajectory files are written already; the disk fills at map.ply
        real(path, *a, **k)
        raise OSError(errno.ENOSPC, os.strerror(errno.ENOSPC), str(path))

    monkeypatch.setattr(outputs, "write_ply", full)
    capsys.readouterr()
    assert main(["run", str(synth_dir), "--out", str(out), "--max-frames", "9", "--overwrite", *RUN]) == 1
    err = capsys.readouterr().err
    assert "Traceback" not in err and f"writing {out}: No space left on device; nothing was written" in err, err
    assert {p.name: p.read_bytes() for p in out.iterdir()} == before
    assert _stats(out)["frames_processed"] == 6
    assert leftover_temporaries(out) == []


def test_non_finite_flow_stops_the_run_with_an_error_and_a_partial_set(synth_dir, tmp_path, capsys, monkeypatch):
    """What a checkpoint with a NaN weight does at run time (NaN confidences everywhere),
    injected into the DIS provider's per-edge computation: from its 12th edge on, every weight
    is NaN."""
    from bamf_jax.flow.classical import ClassicalFlow

    real_edge = ClassicalFlow._edge
    calls = [0]

    def poisoned(self, *a, **k):
        tgt, wgt = real_edge(self, *a, **k)
        calls[0] += 1
        return (tgt, np.full_like(wgt, np.nan)) if calls[0] >= 12 else (tgt, wgt)

    monkeypatch.setattr(ClassicalFlow, "_edge", poisoned)
    out = tmp_path / "out"
    assert main(["run", str(synth_dir), "--out", str(out), *RUN]) == 1
    err = capsys.readouterr().err
    assert calls[0] >= 12 and "Traceback" not in err
    assert "bamf run: error: the run stopped at frame" in err and "non-finite" in err, err
    s = _stats(out)
    assert s["complete"] is False and 0 < s["frames_processed"] < s["frames"] and "non-finite" in s["failure"]
    traj = read_tum(out / "trajectory.txt")
    assert len(traj) == s["frames_processed"] and np.isfinite(traj.wxyz_xyz).all()
    assert leftover_temporaries(out) == []


def _signalled(argv: list[str], when, signals: int, stream: str, env: dict | None = None,
               signum: int = signal.SIGTERM, timing: dict | None = None) -> tuple[int, str]:
    """``bamf ARGV`` in a subprocess; at the first line of ``stream`` for which ``when(line)``,
    ``signals`` times ``signum`` one second apart. Returns (exit status, its stderr); ``timing``
    (if given) gets ``after_last_signal_s``, the seconds from the last signal to the exit."""
    import time

    proc = subprocess.Popen([sys.executable, "-m", "bamf_jax.cli", *argv], stdout=subprocess.PIPE,
                            stderr=subprocess.PIPE, text=True, env=env, cwd=Path(__file__).resolve().parents[2])
    seen = []
    sent = None
    try:
        for line in getattr(proc, stream):
            seen.append(line)
            if when(line):
                for k in range(signals):
                    time.sleep(1.0 if k else 0.0)
                    proc.send_signal(signum)
                sent = time.perf_counter()
                break
        out, err = proc.communicate(timeout=300)
    finally:
        if proc.poll() is None:
            proc.kill()
    if timing is not None and sent is not None:
        timing["after_last_signal_s"] = time.perf_counter() - sent
    return proc.returncode, ("".join(seen) if stream == "stderr" else "") + err


def test_synth_killed_by_sigterm_leaves_nothing(tmp_path):
    out = tmp_path / "seq"

    def started(line):  # writing has begun: the temporary folder exists
        hit = "frame 3/" in line
        assert not hit or leftover_temporaries(out), "expected a temporary folder while writing"
        return hit

    code, err = _signalled(["synth", str(out), "--size", "64x64", "--duration", "30", "--progress-every", "1"],
                           started, signals=1, stream="stdout")
    assert code == 143, err
    assert "Traceback" not in err and "bamf synth: interrupted (SIGTERM)" in err, err
    assert not out.exists() and leftover_temporaries(out) == []


def _tree_digest(root: Path) -> dict[str, str]:
    import hashlib

    return {str(p.relative_to(root)): hashlib.sha256(p.read_bytes()).hexdigest()
            for p in sorted(root.rglob("*")) if p.is_file()}


def test_two_signals_during_the_first_compile_exit_143_not_a_crash(synth_dir, tmp_path):
    """Two SIGTERMs while the step compiles (an empty compilation cache): the first asks to stop,
    the second ends the process at once: exit 143 (once a segmentation fault, 139, from an
    exception raised inside XLA), one line saying so, no traceback, nothing published or left
    behind, the input untouched."""
    out = tmp_path / "out"
    before = _tree_digest(synth_dir)
    env = {**os.environ, "BAMF_JAX_CACHE": str(tmp_path / "empty_cache")}
    code, err = _signalled(["run", str(synth_dir), "--out", str(out), "--image-size", "128x128", "--mode", "vo"],
                           lambda line: "compiling the SLAM step" in line, signals=2, stream="stderr", env=env)
    assert code == 143, err[-2000:]
    assert "Traceback" not in err and "second SIGTERM: exiting now" in err, err[-2000:]
    assert not out.exists() and leftover_temporaries(out) == []
    assert _tree_digest(synth_dir) == before


# ---------------------------------------------------------------------------------------------
# the transaction itself (io._atomic.atomic_dir)
# ---------------------------------------------------------------------------------------------
def _set(path: Path, tag: str, names=("a.txt", "b.txt")) -> None:
    for n in names:
        (path / n).write_text(f"{tag}:{n}")


def test_a_failure_half_way_leaves_the_previous_set(tmp_path):
    out = tmp_path / "out"
    with atomic_dir(out) as tmp:
        _set(tmp, "old")
    with pytest.raises(OSError, match="No space"):
        with atomic_dir(out, overwrite=True) as tmp:
            (tmp / "a.txt").write_text("new:a.txt")
            raise OSError(errno.ENOSPC, os.strerror(errno.ENOSPC))
    assert {p.name: p.read_text() for p in out.iterdir()} == {"a.txt": "old:a.txt", "b.txt": "old:b.txt"}
    assert leftover_temporaries(out) == []


def test_a_failed_publication_puts_the_previous_set_back(tmp_path, monkeypatch):
    out = tmp_path / "out"
    with atomic_dir(out) as tmp:
        _set(tmp, "old")
    import bamf_jax.io._atomic as atomic

    real = os.replace
    calls = []

    def flaky(src, dst):
        calls.append((src, dst))
        if len(calls) == 2:  # the new set's rename into place
            raise OSError(errno.EIO, "I/O error")
        return real(src, dst)

    monkeypatch.setattr(atomic.os, "replace", flaky)
    with pytest.raises(OSError, match="I/O error"):
        with atomic_dir(out, overwrite=True) as tmp:
            _set(tmp, "new")
    monkeypatch.undo()
    assert {p.name: p.read_text() for p in out.iterdir()} == {"a.txt": "old:a.txt", "b.txt": "old:b.txt"}
    assert leftover_temporaries(out) == []


def test_publication_replaces_the_whole_set(tmp_path):
    out = tmp_path / "out"
    with atomic_dir(out) as tmp:
        _set(tmp, "old", ("a.txt", "b.txt", "stale.txt"))
    with atomic_dir(out, overwrite=True) as tmp:
        _set(tmp, "new")
    assert {p.name: p.read_text() for p in out.iterdir()} == {"a.txt": "new:a.txt", "b.txt": "new:b.txt"}
    with pytest.raises(ValueError, match="not empty"):
        with atomic_dir(out) as tmp:
            pass
    assert leftover_temporaries(out) == []


def test_summary_says_whether_the_final_scale_was_applied(capsys):
    """The run's summary names the backend's metric scale, applied or (with its σ) not."""
    from types import SimpleNamespace

    from bamf_jax.commands._common import print_summary

    def stats(**backend):
        b = {"loops_rejected": {}, "timing_s": {"final_ba": 1.0}, "loops_accepted": 0, "loop_candidates": 0,
             "ba_calls": 1, "keyframes_stored": 10, "store_bytes_per_keyframe": 2048,
             "loops_accepted_by_detector": {}, "final_scale": 1.0, "final_scale_rejected": None,
             "ba_calls_detail": [{"scale_sigma": 0.0}], **backend}
        return SimpleNamespace(stats={"frames": 10, "keyframes": 5, "keyframe_ratio": 0.5, "fps": 1.0,
                                      "peak_memory_mb": 1.0, "timing_ms_per_frame": {"device": 1.0}, "mode": "vio",
                                      "imu_initialized": False, "events": {"imu_init_ok": 1}, "backend": b})

    print_summary(stats(final_scale=1.0023, ba_calls_detail=[{"scale_sigma": 0.00013}]), {})
    assert "map scale from the IMU of the whole run 1.00230 (σ 0.00013), applied" in capsys.readouterr().out
    print_summary(stats(final_scale_rejected={"scale": 0.23, "sigma": 0.021}), {})
    assert "0.23000 not applied: σ 0.02100" in capsys.readouterr().out
    print_summary(stats(), {})
    assert "map scale" not in capsys.readouterr().out
