"""``bamf run-batch`` end to end: one process, and two processes under ``jax.distributed`` on
localhost (CPU collectives), which must write byte-identical trajectories.

Reference: the one-process run of the same command (the sequences' own single runs are the
reference of ``tests/slam/test_core.py``)."""

from __future__ import annotations

import json
import os
import signal
import socket
import subprocess
import sys
from pathlib import Path

import pytest

from bamf_jax.cli import main
from bamf_jax.io import read_tum
from bamf_jax.io._atomic import leftover_temporaries


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def _bamf(*args: str, env: dict) -> subprocess.Popen:
    return subprocess.Popen([sys.executable, "-m", "bamf_jax.cli", *args], env=env, stdout=subprocess.PIPE,
                            stderr=subprocess.PIPE, text=True)


@pytest.mark.slow
def test_two_processes_write_what_one_process_writes(synth_dir, tmp_path):
    common = [str(synth_dir), str(synth_dir), "--mode", "vo", "--no-progress"]
    env = {**os.environ, "JAX_PLATFORMS": "cpu"}
    one = _bamf("run-batch", *common, "--out", str(tmp_path / "one"), env=env)
    port = _free_port()
    procs = [_bamf("run-batch", *common, "--out", str(tmp_path / "two"), "--coordinator", f"127.0.0.1:{port}",
                   "--num-processes", "2", "--process-id", str(i), env=env) for i in range(2)]
    outs = [p.communicate(timeout=1500) for p in [one, *procs]]
    for p, (out, err) in zip([one, *procs], outs):
        assert p.returncode == 0, err[-3000:]
    names = [line.split("\t")[0] for line in (tmp_path / "one" / "summary.tsv").read_text().splitlines()[1:]]
    assert len(names) == 2
    assert (tmp_path / "two" / "summary.tsv").read_text() == (tmp_path / "one" / "summary.tsv").read_text()
    for n in names:
        a = (tmp_path / "one" / n / "trajectory.txt").read_bytes()
        b = (tmp_path / "two" / n / "trajectory.txt").read_bytes()
        assert a == b and len(a) > 0, n
    summary = json.loads((tmp_path / "two" / "summary.json").read_text())
    assert summary["batch"]["processes"] == 2 and summary["batch"]["size"] == 2
    assert not list(tmp_path.glob("two.part-*")), "process 0 removes the parts it gathered"
    assert "process 1 of 2" in outs[2][1] and "handed to process 0" in outs[2][0]


@pytest.mark.parametrize("flags, words", [
    (["--num-processes", "2"], "--num-processes needs --coordinator"),
    (["--coordinator", "localhost"], "expected HOST:PORT"),
    (["--coordinator", "localhost:1234", "--num-processes", "2"], "needs --num-processes N and --process-id I"),
    (["--coordinator", "localhost:1234", "--num-processes", "2", "--process-id", "2"], "must be in 0..1"),
    (["--coordinator", "localhost:1234", "--num-processes", "3", "--process-id", "0"], "for 2 sequences"),
])
def test_process_flags_are_checked_before_any_work(synth_dir, tmp_path, capsys, flags, words):
    out = tmp_path / "out"
    assert main(["run-batch", str(synth_dir), str(synth_dir), "--out", str(out), "--mode", "vo", *flags]) == 2
    err = capsys.readouterr().err
    assert words in err and "Traceback" not in err and len(err.strip().splitlines()) == 1, err
    assert not out.exists()


def test_keyframe_slots_outside_the_batch_are_refused(synth_dir, tmp_path, capsys):
    out = tmp_path / "out"
    assert main(["run-batch", str(synth_dir), str(synth_dir), "--out", str(out), "--mode", "vo",
                 "--keyframe-slots", "3"]) == 2
    err = capsys.readouterr().err
    assert "keyframe_slots=3 must be in 1..2" in err and "Traceback" not in err, err
    assert not Path(out).exists()


@pytest.mark.parametrize("signum, code", [(signal.SIGINT, 130), (signal.SIGTERM, 143)])
def test_a_signal_mid_batch_keeps_every_sequence_partial(synth_dir, tmp_path, capsys, monkeypatch, signum, code):
    """The first signal stops every sequence after the device call in flight; each keeps its
    partial set (``complete: false``, the frames that ran), and the summary counts them."""
    from tests.commands.test_outputs import _signal_after

    out = tmp_path / "out"
    fired = _signal_after(monkeypatch, 10, signum)
    assert main(["run-batch", str(synth_dir), str(synth_dir), "--out", str(out), "--mode", "vo", "--no-progress"]) == code
    err = capsys.readouterr().err
    assert fired and "Traceback" not in err and "2 of 2 sequences are partial sets" in err, err
    rows = [line.split("\t") for line in (out / "summary.tsv").read_text().splitlines()]
    head = rows[0]
    for row in rows[1:]:
        r = dict(zip(head, row))
        s = json.loads((out / r["sequence"] / "stats.json").read_text())
        assert s["complete"] is False and r["complete"] == "False" and 0 < s["frames_processed"] < s["frames"]
        assert int(r["frames_processed"]) == s["frames_processed"] == len(read_tum(out / r["sequence"] / "trajectory.txt"))
    assert leftover_temporaries(out) == []


def test_two_signals_while_the_batch_compiles_exit_143(synth_dir, tmp_path):
    """An empty compilation cache: the first SIGTERM while the batched program compiles asks
    to stop, the second ends the process at once (143, one line, nothing left behind)."""
    from tests.commands.test_outputs import _signalled

    out = tmp_path / "out"
    env = {**os.environ, "BAMF_JAX_CACHE": str(tmp_path / "empty_cache")}
    code, err = _signalled(["run-batch", str(synth_dir), str(synth_dir), "--out", str(out), "--mode", "vo"],
                           lambda line: "compiling the SLAM step" in line, signals=2, stream="stderr", env=env)
    assert code == 143, err[-2000:]
    assert "Traceback" not in err and "second SIGTERM: exiting now" in err, err[-2000:]
    assert not out.exists() and leftover_temporaries(out) == []


def test_process_0_waits_for_the_parts_on_the_file_system(tmp_path, capsys):
    """Process 0 gathers the other processes' parts once each is published (its summary.json
    exists), however long after its own work they come: a device barrier timed out at 30 s
    (JAX 0.12's gloo) and left the second process waiting forever. A signal ends the wait with
    the missing ranks."""
    import threading
    import time

    from bamf_jax.commands.run_batch import _Processes

    procs, out = _Processes(0, 3), tmp_path / "out"

    def publish(rank):
        part = procs.part(out, rank)
        part.mkdir(parents=True)
        (part / "summary.json").write_text("{}")

    timers = [threading.Timer(0.4, publish, (2,)), threading.Timer(0.9, publish, (1,))]
    for t in timers:
        t.start()
    t0 = time.monotonic()
    assert procs.wait_for_parts(out, lambda: False, poll_s=0.05, say_every_s=0.3) == []
    assert time.monotonic() - t0 >= 0.9
    err = capsys.readouterr().err
    assert "process 0: waiting for the part(s) of process(es) 1, 2" in err, err
    other = tmp_path / "other"
    assert _Processes(0, 3).wait_for_parts(other, lambda: True) == [1, 2]
