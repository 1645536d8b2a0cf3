"""Signals in ``bamf train`` and ``bamf synth`` (issue 27): the first SIGINT/SIGTERM sets a flag the
loop polls (nothing is raised inside XLA), the second ends the process at once; sent during the
first compile (an empty compilation cache) and mid-run, to a subprocess, as a user's Ctrl-C or a
scheduler's SIGTERM would be.

* ``train``, two signals while the step compiles: 143 within seconds (not after the compile),
  one line, no traceback, nothing left (OUT was made by the command).
* ``train``, one SIGINT while the step compiles: its line at once (before the compile ends); the
  step finishes, its checkpoint is kept and readable, 130, a resume hint.
* ``train --resume``, one SIGTERM mid-run: 143, the checkpoint of a later step kept.
* ``train``, a compile that would exhaust ``vm.max_map_count``: exit 1 with one line that names
  it and the remedy, nothing left (the limit is lowered for the test).
* ``synth``, one SIGTERM while the renderer compiles: 143, nothing left.
"""

from __future__ import annotations

import os
import signal
import subprocess
import sys
from pathlib import Path

from bamf_jax.io._atomic import leftover_temporaries
from tests.commands.test_outputs import _signalled

TINY = ["--steps", "40", "--frames", "3", "--iters", "1", "--edges", "6", "--size", "128x128", "--checkpoint-every", "1"]
COMPILING = "compiling the training step"


def _env(cache: Path) -> dict:
    return {**os.environ, "BAMF_JAX_CACHE": str(cache)}


def test_train_two_signals_while_compiling_exit_at_once(tmp_path):
    out = tmp_path / "run"
    timing: dict = {}
    code, err = _signalled(["train", str(out), *TINY], lambda line: COMPILING in line, signals=2, stream="stderr",
                           env=_env(tmp_path / "empty_cache"), timing=timing)
    assert code == 143, err[-2000:]
    assert "Traceback" not in err and "second SIGTERM: exiting now" in err, err[-2000:]
    assert "nothing of this run was kept" in err, err[-2000:]
    assert "done in" not in err  # it did not wait for the compile
    assert timing["after_last_signal_s"] < 20, timing
    assert not out.exists() and leftover_temporaries(out) == []


def test_train_first_signal_while_compiling_keeps_the_first_step_then_resume_stops_mid_run(tmp_path):
    from bamf_jax.train.checkpoint import read_checkpoint

    out, cache = tmp_path / "run", tmp_path / "cache"
    code, err = _signalled(["train", str(out), *TINY], lambda line: COMPILING in line, signals=1, stream="stderr",
                           env=_env(cache), signum=signal.SIGINT)
    assert code == 130, err[-2000:]
    assert "Traceback" not in err, err[-2000:]
    said, done = err.find("bamf train: SIGINT: stopping after this step"), err.find("done in")
    assert 0 <= said < done, err[-2000:]  # the first signal's line came during the compile, not after it
    assert "kept the checkpoint of step 1" in err and "--resume" in err, err[-2000:]
    _, step, _, _ = read_checkpoint(out / "checkpoint.msgpack")
    assert step == 1

    # Mid-run: resumed (the step now loads from the cache), a SIGTERM once steps are running.
    code, err = _signalled(["train", str(out), "--resume", *TINY], lambda line: "done in" in line, signals=1,
                           stream="stderr", env=_env(cache))
    assert code == 143, err[-2000:]
    assert "Traceback" not in err and "stopping after this step" in err, err[-2000:]
    _, step2, _, _ = read_checkpoint(out / "checkpoint.msgpack")
    assert 2 <= step2 < 40 and f"kept the checkpoint of step {step2}" in err, err[-2000:]
    assert leftover_temporaries(out / "checkpoint.msgpack") == []


def test_train_stops_with_an_error_before_the_memory_maps_run_out(tmp_path):
    """XLA segfaults when the process reaches vm.max_map_count (its compiled kernels hold about
    three mappings each); the command watches the count while the step compiles and ends with
    an error first. The limit is lowered to just above what the process holds at start."""
    out = tmp_path / "run"
    code = ("import bamf_jax.commands._memory as m, sys\n"
            "base = m.map_count()\n"
            "m.map_limit = lambda: int((base + 400) / 0.92)\n"
            "from bamf_jax.cli import main\n"
            f"sys.exit(main(['train', {str(out)!r}, *{TINY!r}]))\n")
    res = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=600,
                         env=_env(tmp_path / "empty_cache"), cwd=Path(__file__).resolve().parents[2])
    assert res.returncode == 1, res.stderr[-2000:]
    assert "Traceback" not in res.stderr and "bamf train: error: the compile holds" in res.stderr, res.stderr[-2000:]
    assert "vm.max_map_count" in res.stderr and "sysctl" in res.stderr
    assert not out.exists() and leftover_temporaries(out) == []


def test_synth_first_signal_while_the_renderer_compiles(tmp_path):
    out = tmp_path / "seq"
    code, err = _signalled(["synth", str(out), "--size", "64x64", "--duration", "5", "--progress-every", "1"],
                           lambda line: line.startswith("bamf synth:"), signals=1, stream="stdout",
                           env=_env(tmp_path / "empty_cache"))
    assert code == 143, err
    assert "Traceback" not in err and "bamf synth: SIGTERM: stopping after this frame" in err, err
    assert "bamf synth: interrupted (SIGTERM)" in err, err
    assert not out.exists() and leftover_temporaries(out) == []
