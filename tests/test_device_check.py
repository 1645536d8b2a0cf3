"""benchmarks/device_check.sh and its driver: the cases, the fields every row has, the row check
and the refusal without a GPU. Fast: no case runs here (CI runs the whole dry run after the
tests, .ci/run)."""

from __future__ import annotations

import json
import os
import subprocess
import sys
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT / "benchmarks"))
import _device_check as dc


def test_every_kind_has_the_common_fields_and_its_figures():
    figures = {
        "step": ("fps", "keyframe_ms", "non_keyframe_ms", "compile_s", "peak_device_memory_mb"),
        "batch": ("batch", "seq_frames_per_s", "compile_s", "peak_device_memory_mb"),
        "train": ("steps_per_s", "compile_s", "peak_device_memory_mb"),
    }
    assert set(dc.FIELDS) == set(figures)
    for kind, fields in dc.FIELDS.items():
        assert fields[: len(dc.COMMON)] == dc.COMMON
        assert len(set(fields)) == len(fields), kind
        assert set(figures[kind]) <= set(fields), kind
        assert dc.required_fields(kind) == fields
    assert {"case", "device", "device_kind", "platform", "jax_version", "peak_device_memory_source"} <= set(dc.COMMON)


def test_the_cases_are_the_issues():
    by = {c.name: c for c in dc.CASES}
    assert len(by) == len(dc.CASES)
    steps = {(c.full["rig"], c.full["flow"], tuple(c.full["size"])) for c in dc.CASES if c.kind == "step"}
    assert steps == {("tumvi", "rft", (440, 440)), ("hilti2022_4cam", "rft", (512, 384)),
                     ("tumvi", "classical", (440, 440)), ("hilti2022_4cam", "classical", (512, 384))}
    batches = {(c.full["flow"], tuple(c.full["size"])): c.full["batches"] for c in dc.CASES if c.kind == "batch"}
    assert batches == {(f, (s, s)): (1, 8, 32, 64) for f in ("oracle", "rft") for s in (128, 256)}
    (train,) = [c for c in dc.CASES if c.kind == "train"]
    assert tuple(train.full["size"]) == (512, 384) and train.full["clip_frames"] == 7
    for c in dc.CASES:  # the dry run: the smallest sizes the RFT network takes, B = 1, 2, a short run
        w, h = c.dry["size"]
        assert min(w, h) >= 128 and w % 8 == 0 and h % 8 == 0, c.name
        assert c.kind != "batch" or c.dry["batches"] == (1, 2)
        assert c.dry.get("duration_s", 0) <= 2 and c.dry_budget_s >= c.budget_s
    assert [c.kind for c in dc.CASES if c.kind == "step"] == ["step"] * 4 and dc.CASES[0].kind == "step"


def test_list_fields_prints_them_without_jax():
    out = subprocess.run([sys.executable, str(ROOT / "benchmarks" / "_device_check.py"), "--list-fields"],
                         capture_output=True, text=True, timeout=60, check=True)
    doc = json.loads(out.stdout)
    assert {k: tuple(v) for k, v in doc["fields"].items()} == dc.FIELDS
    assert [c["name"] for c in doc["cases"]] == [c.name for c in dc.CASES]
    assert "import jax" not in Path(dc.__file__).read_text().split("# parent side")[1]


def _complete_rows(dry: bool) -> list[dict]:
    rows = []
    for c in dc.CASES:
        rows += [dc._placeholder(j, dry, {"commit": None, "gpu_name": None}, "skipped", "test", None) for j in c.jobs(dry)]
    return rows


def _write(path: Path, rows: list[dict]) -> Path:
    path.write_text("".join(json.dumps(r) + "\n" for r in rows))
    return path


def test_check_rows_passes_complete_rows_and_names_what_is_missing(tmp_path):
    rows = _complete_rows(dry=True)
    assert dc.check_rows(_write(tmp_path / "ok.jsonl", rows)) == []
    bad = [dict(r) for r in rows]
    del bad[0]["fps"]
    bad[1]["status"] = "fine"
    problems = dc.check_rows(_write(tmp_path / "bad.jsonl", bad[:-1]))
    assert any("missing fps" in p for p in problems)
    assert any("status 'fine'" in p for p in problems)
    assert any(f"no row for case {rows[-1]['case']}" in p for p in problems)
    assert dc.check_rows(_write(tmp_path / "one.jsonl", rows[:1]), only=["step_rft_tumvi"]) == []
    assert dc.check_rows(_write(tmp_path / "empty.jsonl", [])) == [f"{tmp_path / 'empty.jsonl'}: no rows"]


def test_placeholder_rows_have_every_field():
    for c in dc.CASES:
        for j in c.jobs(False):
            r = dc._placeholder(j, False, {"commit": "x", "gpu_name": None}, "timeout", "killed", 1.0)
            assert set(r) == set(dc.FIELDS[c.kind]) and r["status"] == "timeout" and r["case"] == j.name
    assert [dc._placeholder(j, False, {}, "skipped", "", None)["batch"] for j in dc.CASES[-1].jobs(False)] == [1, 8, 32, 64]
    assert dc.CASES[-1].row_names(True) == [f"{dc.CASES[-1].name}_b1", f"{dc.CASES[-1].name}_b2"]


def test_the_script_lists_its_wheels_and_the_download_command():
    text = (ROOT / "benchmarks" / "device_check.sh").read_text()
    assert ("python3 -m pip download --no-deps --only-binary=:all: --python-version 3.12 --implementation cp" in text)
    for dist in ("jaxlie", "optimistix", "lineax", "equinox", "opencv-python-headless"):
        assert f"{dist}==" in text and f":{dist}" in text, dist
    assert ".whl/" in (ROOT / ".gitignore").read_text().splitlines()
    for old in ("gpu_vio.sh", "gpu_train.sh", "_gpu_check.sh"):
        assert not (ROOT / "benchmarks" / old).exists()
        for doc in ("README.md", "benchmarks/RESULTS.md"):
            assert old not in (ROOT / doc).read_text(), (doc, old)


def test_the_full_check_refuses_on_the_cpu(tmp_path):
    import jax

    if jax.devices()[0].platform != "cpu":
        pytest.skip("JAX sees a device here")
    r = subprocess.run(["bash", str(ROOT / "benchmarks" / "device_check.sh"), "--out", str(tmp_path)],
                       capture_output=True, text=True, timeout=120, env={**os.environ, "PYTHON": sys.executable})
    assert r.returncode == 2, r.stdout + r.stderr
    err = [ln for ln in (r.stdout + r.stderr).splitlines() if ln.startswith("device_check:")]
    assert err == ["device_check: JAX sees no GPU or TPU (platform cpu); the full check needs one (--dry-run runs on the CPU)"]
    assert not (tmp_path / "device_check.jsonl").exists()


def test_jobs_that_do_not_fit_the_deadline_get_skipped_rows(tmp_path):
    """No time left: no process starts, and every job still has its row (status skipped)."""
    assert dc.orchestrate(tmp_path, dry=False, deadline_s=0.0, jobs=2, only=None) == 0
    rows = [json.loads(line) for line in (tmp_path / dc.LOG).read_text().splitlines()]
    assert [r["case"] for r in rows] == [j.name for c in dc.CASES for j in c.jobs(False)]
    assert {r["status"] for r in rows} == {"skipped"} and all("not started" in r["error"] for r in rows)
    assert dc.check_rows(tmp_path / dc.LOG) == []
    assert len({r["run_id"] for r in rows}) == 1 and rows[0]["jobs"] == 2


def test_a_program_is_compiled_once_per_process():
    job, twin = dc.CASES[6].jobs(True)[0], dc.CASES[7].jobs(True)[0]  # batch_rft_256 and _128: one dry program
    assert job.case.dry == twin.case.dry and job.name != twin.name
    calls = []
    dc._COMPILED.clear()
    try:
        assert dc._compile_once(job, job.case.dry, lambda: calls.append(1) or 3.0) == {"compile_s": 3.0}
        assert dc._compile_once(twin, twin.case.dry, lambda: calls.append(1) or 4.0) == {"compile_s": 3.0,
                                                                                          "program_of": job.name}
        assert calls == [1]
    finally:
        dc._COMPILED.clear()
