"""benchmarks/check_claims.py: every figure of the README's results table has a committed log row."""

from __future__ import annotations

import re
import shutil
import subprocess
import sys
from pathlib import Path

import pytest

REPO = Path(__file__).resolve().parent.parent
SCRIPT = REPO / "benchmarks" / "check_claims.py"
CI_LINE = ("python3 -m venv .venv && . .venv/bin/activate && pip install -U pip && "
           "pip install -e '.[test,convert]' && pytest -q")


def run(*args) -> subprocess.CompletedProcess:
    return subprocess.run([sys.executable, str(SCRIPT), *map(str, args)], capture_output=True, text=True, timeout=60)


def table_lines(text: str) -> list[int]:
    lines = text.splitlines()
    a = lines.index("<!-- results-table:start -->")
    b = lines.index("<!-- results-table:end -->")
    return [i for i in range(a + 3, b) if lines[i].startswith("|")]


def edit_row(copy, which: int, edit) -> subprocess.CompletedProcess:
    """Row ``which`` of the copied README's results table through ``edit(line) -> line``, then
    the checker on the copy."""
    readme = copy / "README.md"
    text = readme.read_text()
    lines = text.splitlines()
    i = table_lines(text)[which]
    lines[i] = edit(lines[i])
    readme.write_text("\n".join(lines) + "\n")
    return run("--readme", readme, "--logs", copy / "logs")


@pytest.fixture
def copy(tmp_path):
    """The README, RESULTS.md and the logs, copied (the real files are never touched)."""
    shutil.copy(REPO / "README.md", tmp_path / "README.md")
    (tmp_path / "benchmarks").mkdir()
    shutil.copy(REPO / "benchmarks" / "RESULTS.md", tmp_path / "benchmarks" / "RESULTS.md")
    shutil.copytree(REPO / "benchmarks" / "logs", tmp_path / "logs")
    return tmp_path


def test_passes_on_the_real_readme():
    r = run("--readme", REPO / "README.md", "--logs", REPO / "benchmarks" / "logs", "-v")
    assert r.returncode == 0, r.stderr
    assert re.search(r"all \d+ figures backed", r.stdout)
    n = len(re.findall(r"<-", r.stdout))
    assert n >= 10, r.stdout  # the table is not empty


def test_the_logs_behind_the_readme_are_tracked_by_git():
    if shutil.which("git") is None or not (REPO / ".git").exists():
        pytest.skip("not a git checkout")
    r = run("--readme", REPO / "README.md", "--logs", REPO / "benchmarks" / "logs", "--tracked")
    assert r.returncode == 0, r.stderr


def test_fails_on_one_changed_figure(copy):
    changed = []

    def bump(line):  # the first figure in cm, its last digit + 1
        m = re.search(r"\[(\d+)\.(\d+) cm\]", line)
        assert m, line
        old = f"{m.group(1)}.{m.group(2)} cm"
        changed.append(f"{m.group(1)}.{m.group(2)[:-1]}{(int(m.group(2)[-1]) + 1) % 10} cm")
        return line.replace(f"[{old}]", f"[{changed[0]}]", 1)

    r = edit_row(copy, 0, bump)
    assert r.returncode == 1
    assert f"figure '{changed[0]}' has no row" in r.stderr, r.stderr
    assert r.stderr.count("has no row") == 1


def test_fails_when_a_selector_matches_no_row(copy):
    def other_commit(line):
        assert "commit=" in line
        return re.sub(r"commit=\w+", "commit=0000000", line, count=1)

    r = edit_row(copy, -1, other_commit)
    assert r.returncode == 1
    assert "matches no row" in r.stderr, r.stderr


def test_fails_on_a_figure_without_a_claim(copy):
    r = edit_row(copy, 0, lambda line: re.sub(r"<!--\s*claim:.*?-->", "", line, count=1))
    assert r.returncode == 1
    assert "0 claim comments" in r.stderr, r.stderr


def test_fails_when_the_row_is_not_under_the_logs(copy):
    readme = copy / "README.md"
    (copy / "logs").rename(copy / "elsewhere")
    r = run("--readme", readme, "--logs", copy / "logs")
    assert r.returncode == 1
    assert "not found" in r.stderr


def test_fails_on_a_broken_results_anchor(copy):
    readme = copy / "README.md"
    text = readme.read_text()
    lines = text.splitlines()
    i = table_lines(text)[0]
    lines[i] = re.sub(r"RESULTS\.md#[\w-]+", "RESULTS.md#no-such-section", lines[i], count=1)
    readme.write_text("\n".join(lines) + "\n")
    r = run("--readme", readme, "--logs", copy / "logs")
    assert r.returncode == 1
    assert "#no-such-section" in r.stderr


def test_ci_runs_the_install_line():
    """.ci/run greps the first README line that starts with 'python3 -m venv .venv && '."""
    first = next(l for l in (REPO / "README.md").read_text().splitlines() if l.startswith("python3 -m venv .venv && "))
    assert first == CI_LINE


# benchmarks/RESULTS.md's tables (check_results; the rules are at the top of RESULTS.md).

def edit_results(copy, old: str, new: str) -> subprocess.CompletedProcess:
    """``old`` (once in the copied RESULTS.md) replaced by ``new``, then the checker on the copy."""
    results = copy / "benchmarks" / "RESULTS.md"
    text = results.read_text()
    assert text.count(old) == 1, old
    results.write_text(text.replace(old, new))
    return run("--readme", copy / "README.md", "--logs", copy / "logs")


def test_passes_on_the_real_results():
    r = run("--readme", REPO / "README.md", "--logs", REPO / "benchmarks" / "logs", "-v")
    assert r.returncode == 0, r.stderr
    backed = [line for line in r.stdout.splitlines() if "RESULTS.md line" in line and "<-" in line]
    assert len(backed) >= 1000, len(backed)  # every table with figures is checked
    assert any(" <- benchmarks/logs/issue13/bench_slam.jsonl:" in line for line in backed)
    assert any("mean(ate_pct)" in line for line in backed)  # a seed sweep's mean from its rows
    assert any(" cm / " in line and "×" in line for line in backed)  # a ratio from two backed figures


def test_results_tables_all_name_their_rows():
    """No table of RESULTS.md shows figures without a figures note (or an explicit exemption)."""
    r = run("--readme", REPO / "README.md", "--logs", REPO / "benchmarks" / "logs")
    assert "note above the table" not in r.stderr
    text = (REPO / "benchmarks" / "RESULTS.md").read_text()
    exempt = re.findall(r"^<!--\s*not-figures:\s*(.*?)-->", text, re.M)
    assert len(exempt) <= 3 and all(len(reason.split()) >= 5 for reason in exempt), exempt  # rare, with a reason


def test_results_fails_on_a_figure_with_no_row(copy):
    row = "| `vio` | 0.39 cm | 20 | 24.7 s (6.5 fps; 13.6 after the first chunk) | 35.6 s | 1421 MB |"
    r = edit_results(copy, row, row + "\n" + row.replace("0.39 cm", "987.65 cm"))
    assert r.returncode == 1
    assert "figure '987.65 cm' has no row" in r.stderr, r.stderr
    assert r.stderr.count("has no row") == 1  # the copied row's other figures are backed


def test_results_fails_on_one_changed_digit(copy):
    r = edit_results(copy, "| 1421 MB |", "| 1422 MB |")
    assert r.returncode == 1
    assert "figure '1422 MB' has no row in the table's benchmarks/logs/readme/demo.jsonl" in r.stderr, r.stderr


def test_results_fails_on_a_table_without_its_rows(copy):
    r = edit_results(copy, "<!-- figures: benchmarks/logs/readme/demo.jsonl -->\n", "")
    assert r.returncode == 1
    assert "but no <!-- figures: benchmarks/logs/... --> note above the table" in r.stderr, r.stderr


def test_results_fails_when_the_rows_note_selects_nothing(copy):
    r = edit_results(copy, "<!-- figures: benchmarks/logs/readme/demo.jsonl -->",
                     "<!-- figures: benchmarks/logs/readme/demo.jsonl commit=0000000 -->")
    assert r.returncode == 1
    assert "matches no row of benchmarks/logs/readme/demo.jsonl" in r.stderr, r.stderr


def test_results_fails_on_a_log_outside_the_logs(copy):
    r = edit_results(copy, "<!-- figures: benchmarks/logs/readme/demo.jsonl -->",
                     "<!-- figures: benchmarks/demo.jsonl -->")
    assert r.returncode == 1
    assert "is not under benchmarks/logs/" in r.stderr, r.stderr


def test_results_fails_on_a_ratio_its_figures_do_not_give(copy):
    r = edit_results(copy, "| **2.62 cm** (0.09×) |", "| **2.62 cm** (7.77×) |")
    assert r.returncode == 1
    assert "figure '7.77 ×' has no row" in r.stderr, r.stderr


def test_results_fails_on_a_mean_its_rows_do_not_give(copy):
    r = edit_results(copy, "| exp04 | ideal | 3 | 0.218% |", "| exp04 | ideal | 3 | 0.228% |")
    assert r.returncode == 1
    assert "figure '0.228 %' has no row" in r.stderr, r.stderr


def test_results_exemption_needs_a_reason(copy):
    r = edit_results(copy, "<!-- figures: benchmarks/logs/readme/demo.jsonl -->", "<!-- not-figures: -->")
    assert r.returncode == 1
    assert "a not-figures note needs a reason" in r.stderr, r.stderr


def test_tracked_fails_on_an_ignored_log(tmp_path):
    """--tracked: a log git tracks but a .gitignore pattern matches is refused (a new log beside it
    would stay out of git)."""
    if shutil.which("git") is None:
        pytest.skip("no git")
    shutil.copy(REPO / "README.md", tmp_path / "README.md")
    (tmp_path / "benchmarks").mkdir()
    shutil.copy(REPO / "benchmarks" / "RESULTS.md", tmp_path / "benchmarks" / "RESULTS.md")
    shutil.copytree(REPO / "benchmarks" / "logs", tmp_path / "benchmarks" / "logs")
    git = ["git", "-C", str(tmp_path), "-c", "user.name=t", "-c", "user.email=t@t"]
    subprocess.run([*git, "init", "-q"], check=True)
    subprocess.run([*git, "add", "-A"], check=True)
    subprocess.run([*git, "commit", "-qm", "copy"], check=True)
    args = ("--readme", tmp_path / "README.md", "--logs", tmp_path / "benchmarks" / "logs", "--tracked")
    assert run(*args).returncode == 0, run(*args).stderr
    (tmp_path / ".gitignore").write_text("benchmarks/logs/readme/\n")
    r = run(*args)
    assert r.returncode == 1
    assert "log benchmarks/logs/readme/demo.jsonl is matched by a .gitignore pattern" in r.stderr, r.stderr
