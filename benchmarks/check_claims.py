"""Every figure in the README's results table and in benchmarks/RESULTS.md's tables is backed
by a committed log row.

``python benchmarks/check_claims.py [--readme README.md] [--results RESULTS.md] [--logs benchmarks/logs]
[--tracked] [--no-results] [-v]``

Two checks: the README's results table (below), where each figure names its one row; and every
table of RESULTS.md (``check_results``; the rules are at the top of RESULTS.md, section "How the
tables' figures are backed"), where a table names its rows and each figure must be a value of
them, or follow from such figures by a stated rule (a ratio, a mean).

Where the table is: between the lines ``<!-- results-table:start -->`` and
``<!-- results-table:end -->`` of the README (a GitHub-flavoured Markdown table).

Which cells are figures: every cell outside the descriptive columns (headers ``sequence``,
``mode``, ``hardware``, ``notes``, compared lower-case) whose visible text (HTML comments,
Markdown emphasis and link targets removed) holds a digit. A figure cell holds exactly one
figure: a decimal number, optionally followed by a unit (``cm``, ``mm``, ``m``, ``fps``, ``%``);
a cell without a digit (``–``) is not a figure. Descriptive cells are not checked.

How a figure names its row: the cell carries one HTML comment (hidden on GitHub)

    <!-- claim: benchmarks/logs/issue13/bench_slam.jsonl mode=slam traj=room1 commit=0589367 field=ate_m unit=cm -->

* the first word is the log file, a path under ``benchmarks/logs/`` (resolved against
  ``--logs``; a path elsewhere is an error, since only ``benchmarks/logs/`` is committed:
  ``benchmarks/*.jsonl`` is git-ignored);
* ``key=value`` words select rows of that JSON-lines file: a row is selected when every key
  (dotted keys reach into nested objects: ``hilti.score``) holds the value. A string in the row
  compares with the value's text (``commit=6595783``, ``blockage=30,35``); anything else with
  the value read as JSON (``120`` = ``120.0``, ``null``, ``{}``, ``true``), numbers as numbers.
  No spaces inside a value. The selector must select **exactly one** row;
* ``field=`` is the value's key (dotted allowed), or ``A/B``: the ratio of two fields of that
  row (e.g. ``frames/wall_s`` for whole-run frames per second);
* ``unit=`` converts the value before comparing: ``cm`` (metres × 100), ``mm`` (× 1000),
  ``m``, ``fps``, ``%`` or ``1`` (as is). The unit printed in the cell, if any, must equal it
  (``unit=1`` wants no printed unit).

The matching rule: the figure is backed when the selected row's value, after the unit
conversion, rounded to the figure's printed number of decimals (Python's ``f"{v:.{d}f}"``),
prints as the figure's number. ``--tracked`` further requires each named log file (of both
checks) to be tracked by git (``git ls-files``) in the repository holding ``--logs``, and no
.gitignore pattern to match it.

Links in the table that point into ``benchmarks/RESULTS.md#anchor`` are checked too: the
anchor must be the GitHub slug of one of RESULTS.md's headings (lower case; characters other
than letters, digits, spaces, ``-`` and ``_`` dropped; spaces to ``-``; repeats get ``-1``,
``-2``, ...).

Exit status 0 when every figure is backed; 1 otherwise, with one line per problem naming the
figure, its table row and why. ``-v`` prints what backs each figure (the row and key, or the
derivation).
"""

from __future__ import annotations

import argparse
import itertools
import json
import re
import shlex
import subprocess
import sys
from pathlib import Path

REPO = Path(__file__).resolve().parent.parent
START, END = "<!-- results-table:start -->", "<!-- results-table:end -->"
DESCRIPTIVE = {"sequence", "mode", "hardware", "notes"}
UNITS = {"cm": 100.0, "mm": 1000.0, "m": 1.0, "fps": 1.0, "%": 1.0, "1": 1.0}
CLAIM = re.compile(r"<!--\s*claim:(.*?)-->", re.S)
COMMENT = re.compile(r"<!--.*?-->", re.S)
FIGURE = re.compile(r"^(-?\d+(?:\.\d+)?)\s*(cm|mm|m|fps|%)?$")
LINK = re.compile(r"\[([^\]]*)\]\(([^)]*)\)")


def slug(heading: str) -> str:
    s = heading.strip().lower()
    s = "".join(ch for ch in s if ch.isalnum() or ch in " -_")
    return s.replace(" ", "-")


def anchors(results_md: Path) -> set[str]:
    seen: dict[str, int] = {}
    out = set()
    in_code = False
    for line in results_md.read_text().splitlines():
        if line.startswith("```"):
            in_code = not in_code
        if in_code:
            continue
        m = re.match(r"^#{1,6}\s+(.*?)\s*#*\s*$", line)
        if m:
            s = slug(re.sub(r"`", "", m.group(1)))
            n = seen.get(s, 0)
            out.add(s if n == 0 else f"{s}-{n}")
            seen[s] = n + 1
    return out


def split_row(line: str) -> list[str]:
    """Cells of a Markdown table row (pipes inside HTML comments or backticks do not split)."""
    line = line.strip()
    if line.startswith("|"):
        line = line[1:]
    if line.endswith("|"):
        line = line[:-1]
    cells, cur, i, code = [], "", 0, False
    while i < len(line):
        if not code and line.startswith("<!--", i):
            j = line.find("-->", i)
            j = len(line) if j < 0 else j + 3
            cur += line[i:j]
            i = j
            continue
        ch = line[i]
        if ch == "`":
            code = not code
        if ch == "|" and not code and (i == 0 or line[i - 1] != "\\"):
            cells.append(cur.strip())
            cur = ""
        else:
            cur += ch
        i += 1
    cells.append(cur.strip())
    return cells


def visible(cell: str) -> str:
    text = COMMENT.sub("", cell)
    text = LINK.sub(lambda m: m.group(1), text)
    return text.replace("**", "").replace("*", "").replace("`", "").strip()


def table(readme: Path) -> tuple[list[str], list[tuple[int, list[str]]]]:
    lines = readme.read_text().splitlines()
    try:
        a = next(i for i, l in enumerate(lines) if l.strip() == START)
        b = next(i for i, l in enumerate(lines) if l.strip() == END and i > a)
    except StopIteration:
        raise SystemExit(f"{readme}: no results table between {START!r} and {END!r}") from None
    rows = [(i + 1, lines[i]) for i in range(a + 1, b) if lines[i].lstrip().startswith("|")]
    if len(rows) < 2:
        raise SystemExit(f"{readme}: the results table has no rows")
    header = [visible(c).lower() for c in split_row(rows[0][1])]
    body = [(n, split_row(l)) for n, l in rows[2:]]  # rows[1] is the |---| line
    return header, body


def printed_as(v: float, number: str) -> str:
    """``v`` printed with as many decimals as the figure ``number`` shows (the matching rule)."""
    digits = len(number.split(".", 1)[1]) if "." in number else 0
    return f"{v:.{digits}f}"


def prints_as(v: float, number: str) -> bool:
    """Does ``v``, rounded to the decimals of ``number``, print as ``number``? (-0.0 = 0.0)"""
    printed = printed_as(v, number)
    return printed == number or float(printed) == 0.0 == float(number)


def parse_value(s: str):
    try:
        return json.loads(s)
    except ValueError:
        return s


def get(row: dict, key: str):
    cur = row
    for part in key.split("."):
        if not isinstance(cur, dict) or part not in cur:
            raise KeyError(key)
        cur = cur[part]
    return cur


def same(a, raw: str) -> bool:
    """Does the row's value ``a`` equal the selector's text ``raw``?"""
    if isinstance(a, str):
        return a == raw
    b = parse_value(raw)
    if isinstance(a, bool) or isinstance(b, bool):
        return a is b or a == b and type(a) is type(b)
    if isinstance(a, (int, float)) and isinstance(b, (int, float)):
        return float(a) == float(b)
    if isinstance(b, str):
        return False
    return a == b


def select(rows: list[dict], selectors: dict[str, str]) -> list[tuple[int, dict]]:
    """(index, row) of the rows in which every selector key holds its value (see ``same``)."""
    sel = []
    for i, r in enumerate(rows):
        try:
            if all(same(get(r, k), v) for k, v in selectors.items()):
                sel.append((i, r))
        except KeyError:
            pass
    return sel


class Claim:
    def __init__(self, text: str):
        words = text.split()
        if not words:
            raise ValueError("empty claim")
        self.path = words[0]
        self.select: dict[str, str] = {}
        self.field = None
        self.unit = "1"
        for w in words[1:]:
            if "=" not in w:
                raise ValueError(f"claim word {w!r} is not key=value")
            k, v = w.split("=", 1)
            if k == "field":
                self.field = v
            elif k == "unit":
                if v not in UNITS:
                    raise ValueError(f"unit {v!r} (known: {', '.join(UNITS)})")
                self.unit = v
            else:
                self.select[k] = v
        if self.field is None:
            raise ValueError("claim has no field=")

    def value(self, row: dict) -> float:
        if "/" in self.field:
            a, b = self.field.split("/", 1)
            v = float(get(row, a)) / float(get(row, b))
        else:
            v = float(get(row, self.field))
        return v * UNITS[self.unit]


def load_rows(path: Path, cache: dict) -> list[dict]:
    if path not in cache:
        rows = []
        for n, line in enumerate(path.read_text().splitlines(), 1):
            if line.strip():
                try:
                    rows.append(json.loads(line))
                except ValueError as e:
                    raise ValueError(f"{path}:{n}: not JSON ({e})") from None
        cache[path] = rows
    return cache[path]


def open_log(name: str, logs: Path, git: set[Path] | None, cache: dict) -> list[dict]:
    """The rows of the log ``name`` (``benchmarks/logs/...``, resolved against ``logs``); ValueError
    when it is not under benchmarks/logs/, missing, or not JSON lines, and with ``git`` (from
    ``tracked_files``) when git does not track it or a .gitignore pattern matches it."""
    parts = Path(name).parts
    if len(parts) < 3 or parts[:2] != ("benchmarks", "logs") or ".." in parts:
        raise ValueError(f"log {name} is not under benchmarks/logs/")
    path = logs.joinpath(*parts[2:])
    if not path.is_file():
        raise ValueError(f"log {name} not found")
    if git is not None and path.resolve() not in git:
        raise ValueError(f"log {name} is not tracked by git")
    if git is not None and path.resolve() in getattr(git, "ignored", ()):
        raise ValueError(f"log {name} is matched by a .gitignore pattern (a new log beside it would "
                         f"stay out of git)")
    return load_rows(path, cache)


class Tracked(set):
    """The files git tracks; ``ignored``: those of them a .gitignore pattern matches."""

    def __init__(self, files=(), ignored=()):
        super().__init__(files)
        self.ignored = set(ignored)


def tracked_files(logs: Path) -> set[Path] | None:
    try:
        top = subprocess.run(["git", "-C", str(logs), "rev-parse", "--show-toplevel"], capture_output=True,
                             text=True, check=True).stdout.strip()
        out = subprocess.run(["git", "-C", top, "ls-files", "-z"], capture_output=True, text=True, check=True).stdout
        ign = subprocess.run(["git", "-C", top, "ls-files", "-z", "-c", "-i", "--exclude-standard"],
                             capture_output=True, text=True, check=True).stdout
    except (OSError, subprocess.CalledProcessError):
        return None
    return Tracked(((Path(top) / p).resolve() for p in out.split("\0") if p),
                   ((Path(top) / p).resolve() for p in ign.split("\0") if p))


def check(readme: Path, logs: Path, tracked: bool = False, results: Path | None = None) -> tuple[list[str], list[str]]:
    """(problems, backed): one line per figure."""
    header, body = table(readme)
    results = results or readme.parent / "benchmarks" / "RESULTS.md"
    known = anchors(results) if results.is_file() else None
    git = tracked_files(logs) if tracked else None
    if tracked and git is None:
        return [f"--tracked: {logs} is not in a git repository"], []
    problems, backed, cache = [], [], {}
    for line_no, cells in body:
        name = " / ".join(visible(c) for c, h in zip(cells, header) if h in ("sequence", "mode"))
        for col, cell in enumerate(cells):
            h = header[col] if col < len(header) else f"column {col + 1}"
            where = f"README line {line_no} ({name}), column {h!r}"
            for _, target in LINK.findall(cell):
                if "RESULTS.md#" in target:
                    anchor = target.split("#", 1)[1]
                    if known is not None and anchor not in known:
                        problems.append(f"{where}: link anchor #{anchor} is not a heading of {results.name}")
            if h in DESCRIPTIVE:
                continue
            text = visible(cell)
            if not re.search(r"\d", text):
                continue
            m = FIGURE.match(text)
            if not m:
                problems.append(f"{where}: {text!r} is not one figure (a number, optionally a unit)")
                continue
            number, printed_unit = m.group(1), m.group(2)
            claims = CLAIM.findall(cell)
            if len(claims) != 1:
                problems.append(f"{where}: figure {text!r} has {len(claims)} claim comments (needs exactly one)")
                continue
            try:
                claim = Claim(claims[0])
            except ValueError as e:
                problems.append(f"{where}: figure {text!r}: bad claim: {e}")
                continue
            if (printed_unit or "1") != claim.unit:
                problems.append(f"{where}: figure {text!r} is printed in {printed_unit or 'no unit'} "
                                f"but its claim says unit={claim.unit}")
                continue
            try:
                rows = open_log(claim.path, logs, git, cache)
            except ValueError as e:
                problems.append(f"{where}: figure {text!r}: {e}")
                continue
            sel = select(rows, claim.select)
            if len(sel) != 1:
                what = "no row" if not sel else f"{len(sel)} rows (lines {', '.join(str(i + 1) for i, _ in sel)})"
                problems.append(f"{where}: figure {text!r}: the selector {claim.select} matches {what} "
                                f"of {claim.path}")
                continue
            i, row = sel[0]
            try:
                v = claim.value(row)
            except (KeyError, TypeError, ValueError, ZeroDivisionError) as e:
                problems.append(f"{where}: figure {text!r}: field {claim.field} unreadable in "
                                f"{claim.path}:{i + 1} ({type(e).__name__}: {e})")
                continue
            if not prints_as(v, number):
                problems.append(f"{where}: figure {text!r} has no row: {claim.path}:{i + 1} gives "
                                f"{claim.field} = {v:.6g} {claim.unit}, which prints as {printed_as(v, number)}")
                continue
            backed.append(f"{text:>10}  <- {claim.path}:{i + 1} {claim.field} = {v:.6g} {claim.unit}")
    return problems, backed


# ---------------------------------------------------------------------------------------------
# benchmarks/RESULTS.md: every table that shows figures names the log rows they come from (the
# rules, for the reader of RESULTS.md, are in its section "How the tables' figures are backed").

NOTE = re.compile(r"^\s*<!--\s*(figures|not-figures|labels)\s*:(.*?)-->\s*$", re.S)
ROW_NOTE = re.compile(r"<!--\s*row:(.*?)-->", re.S)
SEPARATOR = re.compile(r"^\s*\|?\s*:?-{3,}:?\s*(\|\s*:?-{3,}:?\s*)*\|?\s*$")
LABEL_HEADERS = {"case", "mode", "sequence", "trajectory", "photometry", "seed", "seeds", "commit", "code", "run",
                 "setting", "goal", "notes", "date", "machine", "stage", "capture", "old", "flow", "frontend"}
# A number: optional sign, digits (thousands separated by commas), decimals, an exponent.
NUMBER = re.compile(r"(?<![\w.,·×/^])([+\-−±]?)(\d{1,3}(?:,\d{3})+(?![\d,])|\d+)(\.\d+)?(?:e([+\-−]?\d+))?")
UNIT = re.compile(r"\s?(cm|mm|km|m/s|m|µs|ms|min|s|%|×|fps|MiB|MB|GiB|GB|KiB|KB|kB|px|°|Hz|DN)(?![A-Za-z0-9])")
RATIO_KEY = re.compile(r"ratio|_over_|scale| / |mean over")  # the keys a printed ratio (×) may come from
HEX = re.compile(r"\b(?=[0-9a-f]*[a-f])(?=[0-9a-f]*\d)[0-9a-f]{7,40}\b")
# What a log value is multiplied by to print in the figure's unit (the log's own unit varies:
# metres or centimetres, seconds or milliseconds, bytes or megabytes).
SCALES = {None: (1.0,), "cm": (100.0, 1.0), "mm": (1000.0, 1.0, 10.0), "m": (1.0,), "km": (1e-3,),
          "%": (1.0, 100.0), "×": (1.0,), "s": (1.0, 1e-3), "ms": (1.0, 1e3), "µs": (1.0, 1e3, 1e6),
          "min": (1.0, 1 / 60), "MB": (1.0, 1e-6, 2.0 ** -20), "MiB": (1.0, 1e-6, 2.0 ** -20),
          "GB": (1.0, 1e-3, 1 / 1024, 1e-9, 2.0 ** -30), "GiB": (1.0, 1e-3, 1 / 1024, 1e-9, 2.0 ** -30),
          "KB": (1.0, 1e-3, 1 / 1024), "KiB": (1.0, 1e-3, 1 / 1024), "kB": (1.0, 1e-3, 1 / 1024)}


class Figure:
    """One number printed in a table cell: ``text`` as printed, ``number`` its plain form
    (``-0.057``, ``1197``; the mantissa when it has an exponent), ``unit``, ``kind``: ``value``,
    ``ratio`` (printed with ×) or ``change`` (a signed percentage)."""

    def __init__(self, sign, digits, decimals, exp, unit, header_unit):
        self.number = ("-" if sign in ("-", "−") else "") + digits.replace(",", "") + (decimals or "")
        self.exp = int(exp.replace("−", "-")) if exp else 0
        self.unit = unit or header_unit
        self.text = f"{sign}{digits}{decimals or ''}{'e' + exp if exp else ''}{' ' + unit if unit else ''}"
        signed = sign in ("+", "-", "−")
        self.kind = "ratio" if self.unit == "×" else "change" if signed and self.unit == "%" else "value"
        self.value = float(self.number) * 10.0 ** self.exp
        d = len(self.number.split(".", 1)[1]) if "." in self.number else 0
        self.half = 0.5 * 10.0 ** (self.exp - d)  # half a unit of the last printed digit

    def prints(self, v: float) -> bool:
        for scale in SCALES.get(self.unit, (1.0,)):
            if prints_as(v * scale / 10.0 ** self.exp, self.number):
                return True
        return False


def figure_text(cell: str) -> str:
    """A cell's text as figures are read from it: comments and code spans (configuration) dropped,
    links by their text, emphasis marks and commit hashes removed."""
    text = COMMENT.sub("", cell)
    text = re.sub(r"`[^`]*`", " ", text)
    text = LINK.sub(lambda m: m.group(1), text)
    text = text.replace("**", "").replace("*", "").replace("\\|", "|")
    return HEX.sub(" ", text)


def figures_in(cell: str, header_unit: str | None) -> list[Figure]:
    text = figure_text(cell)
    found = []  # (start, end of the number and its unit, groups, unit)
    for m in NUMBER.finditer(text):
        rest = text[m.end():]
        if re.match(r"[²³⁴]|\s*×\s*\d|:|[A-Za-z]", rest) and not UNIT.match(rest):
            continue  # 256×192, 128², a "0:" label, an identifier (room1 is caught before: exp06 ...)
        if re.search(r"[≤≥<>]\s*$", text[:m.start()]):
            continue  # a bound (≤ 0.5×, < 2 cm): the goal, not a measurement
        u = UNIT.match(rest)
        found.append([m.start(), m.end() + (u.end() if u else 0), m.groups(), u.group(1) if u else None])
    # "2.83 / 4.02 cm", "27.64 → 2.61 cm", "150–190 ms": a bare number takes the unit of the next one
    for a, b in reversed(list(itertools.pairwise(found))):
        if a[3] is None and b[3] is not None and re.fullmatch(r"\s*(/|→|–|to)\s*", text[a[1]:b[0]]):
            a[3] = b[3]
    return [Figure(*g, u, header_unit) for _, _, g, u in found]


def header_unit(header: str) -> str | None:
    """The unit a column's header gives its bare numbers: ``time [s]``, ``KiB / keyframe``, ``wall s``."""
    m = re.search(r"\[([^\]]+)\]", header)
    if m and m.group(1).strip() in SCALES:
        return m.group(1).strip()
    m = re.search(r"(?<![\w/])(cm|mm|ms|s|min|MB|MiB|GB|GiB|KB|KiB|kB|fps)(?![\w/])", header)
    return m.group(1) if m else None


class Table:
    def __init__(self, line: int, notes: list[tuple[int, str, str]], header: list[str], body):
        self.line, self.notes, self.header, self.body = line, notes, header, body


def results_tables(results_md: Path) -> list[Table]:
    """The Markdown tables of RESULTS.md (a header row, a ``|---|`` row, body rows), each with the
    notes (``<!-- figures: ... -->`` ...) on the comment lines right above its header."""
    lines = results_md.read_text().splitlines()
    out, i, in_code = [], 0, False
    while i < len(lines):
        line = lines[i]
        if line.startswith("```"):
            in_code = not in_code
        if not in_code and line.lstrip().startswith("|") and i + 1 < len(lines) and SEPARATOR.match(lines[i + 1]):
            notes, k = [], i - 1
            while k >= 0 and lines[k].strip().startswith("<!--") and lines[k].strip().endswith("-->"):
                m = NOTE.match(lines[k])
                if m:
                    notes.insert(0, (k + 1, m.group(1), m.group(2).strip()))
                k -= 1
            header = [visible(c) for c in split_row(line)]
            j = i + 2
            body = []
            while j < len(lines) and lines[j].lstrip().startswith("|"):
                body.append((j + 1, split_row(lines[j])))
                j += 1
            out.append(Table(i + 1, notes, header, body))
            i = j
            continue
        i += 1
    return out


LONG_LIST = 16  # longer lists (per-loop details, every d²) are not read: a table quotes no element of them


def leaves(obj, path: str = ""):
    """(dotted key, number) for every number in a row, nested objects and short lists included,
    and the total of each object's numbers (``sum(key)``)."""
    if isinstance(obj, bool):
        return
    if isinstance(obj, (int, float)):
        yield path, float(obj)
    elif isinstance(obj, dict):
        for k, v in obj.items():
            yield from leaves(v, f"{path}.{k}" if path else str(k))
        nums = [v for v in obj.values() if isinstance(v, (int, float)) and not isinstance(v, bool)]
        if len(nums) >= 2:  # an object's total: backend seconds over its stages, rejections over reasons
            yield f"sum({path or '.'})", float(sum(nums))
    elif isinstance(obj, list) and len(obj) <= LONG_LIST:
        for n, v in enumerate(obj):
            yield from leaves(v, f"{path}.{n}")


def aggregates(rows: list[dict], fields: list[str]) -> list[tuple[str, float]]:
    """Over the rows a row note selects: the mean and the spread (max − min) of each ``of=`` field."""
    out = []
    for k in fields:
        vs = [float(get(r, k)) for r in rows]
        if len(vs) >= 2:
            out += [(f"mean({k})", sum(vs) / len(vs)), (f"spread({k})", max(vs) - min(vs))]
    return out


def paired(a: list, b: list, fields: list[str]) -> list[tuple[str, float]]:
    """Two row notes' rows paired by ``seed`` (the same world in both): each ``of=`` field's
    ratio a/b per seed, and the mean of those ratios (realistic against ideal, per seed)."""
    by_seed = {row.get("seed"): (lg, n, row) for lg, n, row in b}
    out = []
    for k in fields:
        ratios = []
        for lg, n, row in a:
            other = by_seed.get(row.get("seed"))
            if other is not None and float(get(other[2], k)):
                ratios.append(float(get(row, k)) / float(get(other[2], k)))
                out.append((f"{lg}:{n} {k} / {other[0]}:{other[1]} {k}", ratios[-1]))
        if len(ratios) >= 2:
            out.append((f"mean over seeds of {k} / {k}", sum(ratios) / len(ratios)))
    return out


def matching_keys(f: Figure, values: list[tuple[str, float]]) -> str | None:
    """The keys (at most 3 named) whose value prints as ``f``; a ratio only from a ratio's key."""
    keys = list(dict.fromkeys(k for k, v in values if f.prints(v) and (f.kind != "ratio" or RATIO_KEY.search(k))))
    if not keys:
        return None
    return " | ".join(keys[:3]) + (f" | +{len(keys) - 3}" if len(keys) > 3 else "")


def quotient_range(a: Figure, b: Figure) -> tuple[float, float] | None:
    lo_b, hi_b = b.value - b.half, b.value + b.half
    if lo_b <= 0 or a.value - a.half < 0:
        return None
    return (a.value - a.half) / hi_b, (a.value + a.half) / lo_b


def derived(f: Figure, pos, figs: dict, cells: dict) -> str | None:
    """How ``f``, at table position ``pos`` = (row, column), follows from other figures of the
    table (``figs``: position -> figures; ``cells``: those of its row), within their rounding: a
    ratio or a change as the quotient of two figures of its row or column; the mean of another
    cell's figures in its row, or of the same figure of its column's other rows; a % as
    100 × |s − 1| of a scale s in its cell. None when it does not."""
    r, c = pos
    lo, hi = f.value - f.half, f.value + f.half
    if f.kind in ("ratio", "change"):
        near = [(p, g) for p, gs in sorted(figs.items(), key=lambda x: x[0][0] != r)  # its row first
                if (p[0] == r or p[1] == c) for g in gs if g is not f and g.kind == "value"]
        for pa, a in near:
            for pb, b in near:
                if a is b or a.unit != b.unit or (pa[0] != pb[0] and pa[1] != pb[1]):
                    continue
                q = quotient_range(a, b)
                if q is None:
                    continue
                qlo, qhi = q if f.kind == "ratio" else (100 * (q[0] - 1), 100 * (q[1] - 1))
                if qlo <= hi and lo <= qhi:
                    return f"{a.text} / {b.text}" + (" − 1" if f.kind == "change" else "")
    def mean_fits(gs):
        m = sum(g.value for g in gs) / len(gs)
        e = sum(g.half for g in gs) / len(gs)
        return m - e <= hi and lo <= m + e

    for (rr, cc), gs in cells.items():  # "per seed 0.076%, 0.066%, 0.063% | mean 0.068%"
        same_kind = all(g.kind == f.kind and g.unit == f.unit for g in gs)
        if rr == r and cc != c and len(gs) >= 2 and same_kind and mean_fits(gs):
            return f"mean of column {cc + 1}'s {len(gs)} figures"
    k = figs[pos].index(f)  # "mean of the two" rows: the k-th figure of every other row of the column
    column = [figs[p][k] for p in figs if p[1] == c and p[0] != r and len(figs[p]) > k]
    if len(column) >= 2 and all(g.unit == f.unit for g in column) and mean_fits(column):
        return f"mean of the column's {len(column)} other rows"
    if f.unit == "%":  # "1.0028 (0.28%)": a scale or ratio as a change
        for g in figs[pos]:
            if g is not f and g.unit is None and g.value > 0:
                d = 100 * abs(g.value - 1)
                if d - 100 * g.half <= hi and lo <= d + 100 * g.half:
                    return f"100 × |{g.text} − 1|"
    return None


EXEMPT = "not figures: "  # how check_results lists a table exempted by its not-figures note


def check_results(results: Path, logs: Path, tracked: bool = False) -> tuple[list[str], list[str]]:
    """(problems, backed) for RESULTS.md's tables; the rules are in RESULTS.md's first lines."""
    git = tracked_files(logs) if tracked else None
    if tracked and git is None:
        return [f"--tracked: {logs} is not in a git repository"], []
    problems, backed, cache = [], [], {}
    name = results.name
    for t in results_tables(results):
        where_t = f"{name} line {t.line} (table '{' | '.join(t.header)[:60]}')"
        kinds = {k for _, k, _ in t.notes}
        if "not-figures" in kinds:
            reason = next(x for _, k, x in t.notes if k == "not-figures")
            if "figures" in kinds or not reason:
                problems.append(f"{where_t}: a not-figures note needs a reason and no figures note")
            else:
                backed.append(f"{EXEMPT}{where_t}: {reason}")
            continue
        labels = {h.strip().lower() for _, k, x in t.notes if k == "labels" for h in x.split(";") if h.strip()}
        heads = [h.lower() for h in t.header]
        label_cols = {0} | {i for i, h in enumerate(heads) if h in LABEL_HEADERS or h in labels}
        unknown = labels - set(heads)
        if unknown:
            problems.append(f"{where_t}: labels note names no column: {sorted(unknown)}")
        units = [header_unit(h) for h in t.header]
        figs = {}  # (row, col) -> figures
        for r, (line_no, cells) in enumerate(t.body):
            for c, cell in enumerate(cells):
                if c in label_cols:
                    continue
                fs = figures_in(cell, units[c] if c < len(units) else None)
                if fs:
                    figs[(r, c)] = fs
        if not figs:
            continue
        sources = [x for _, k, x in t.notes if k == "figures"]
        if not sources:
            problems.append(f"{where_t}: {sum(map(len, figs.values()))} figures but no "
                            f"<!-- figures: benchmarks/logs/... --> note above the table")
            continue
        pool: list[tuple[str, int, dict]] = []  # (log, line, row)
        bad = False
        for src in sources:
            try:
                words = shlex.split(src)
            except ValueError as e:
                problems.append(f"{where_t}: figures note {src!r}: {e}")
                bad = True
                continue
            sel = {}
            for w in words[1:]:
                if "=" not in w:
                    problems.append(f"{where_t}: figures note word {w!r} is not key=value")
                    bad = True
                    continue
                k, v = w.split("=", 1)
                sel[k] = v
            try:
                rows = open_log(words[0], logs, git, cache)
            except (ValueError, IndexError) as e:
                problems.append(f"{where_t}: {e}")
                bad = True
                continue
            chosen = select(rows, sel)
            if not chosen:
                problems.append(f"{where_t}: the selector {sel} matches no row of {words[0]}")
                bad = True
            pool += [(words[0], i + 1, row) for i, row in chosen]
        if bad:
            continue
        table_values = [(f"{log}:{n} {k}", v) for log, n, row in pool for k, v in leaves(row)]
        for r, (line_no, cells) in enumerate(t.body):
            values = table_values
            row_notes = [m for cell in cells for m in ROW_NOTE.findall(cell)]
            label = visible(cells[0])[:40] if cells else ""
            if row_notes:
                values, groups, bad_row = [], [], False
                for note in row_notes:
                    try:
                        words = shlex.split(note)
                    except ValueError as e:
                        problems.append(f"{name} line {line_no} ({label}): row note {note.strip()!r}: {e}")
                        bad_row = True
                        continue
                    log = words.pop(0) if words and "=" not in words[0] else None
                    sel = dict(w.partition("=")[::2] for w in words)
                    fields = [k for k in sel.pop("of", "").split(",") if k]
                    mine = [(lg, n, row) for lg, n, row in pool if log is None or lg == log]
                    chosen = [mine[i] for i, _ in select([row for _, _, row in mine], sel)]
                    if not chosen:
                        problems.append(f"{name} line {line_no} ({label}): the row note {note.strip()!r} "
                                        f"selects none of the table's rows")
                        bad_row = True
                        continue
                    groups.append((chosen, fields))
                    values += [(f"{lg}:{n} {k}", v) for lg, n, row in chosen for k, v in leaves(row)]
                    at = f"{chosen[0][0]}:{','.join(str(n) for _, n, _ in chosen)}"
                    try:
                        values += [(f"{at} {k}", v) for k, v in aggregates([row for _, _, row in chosen], fields)]
                    except (KeyError, TypeError, ValueError) as e:
                        problems.append(f"{name} line {line_no} ({label}): of= field unreadable: {e}")
                        bad_row = True
                if bad_row:
                    continue
                for (ga, fa), (gb, _) in zip(groups[::2], groups[1::2]):  # notes 1 and 2, 3 and 4, ...
                    try:
                        values += paired(ga, gb, fa)
                    except (KeyError, TypeError, ValueError) as e:
                        problems.append(f"{name} line {line_no} ({label}): of= field unreadable: {e}")
            for c in range(len(cells)):
                for f in figs.get((r, c), []):
                    col = t.header[c] if c < len(t.header) else f"column {c + 1}"
                    where = f"{name} line {line_no} ({label}), column {col[:30]!r}"
                    how = matching_keys(f, values) if f.kind == "value" else None
                    how = how or derived(f, (r, c), figs, {p: g for p, g in figs.items() if p[0] == r})
                    how = how or (matching_keys(f, values) if f.kind != "value" else None)
                    if how:
                        backed.append(f"{f.text:>12}  <- {how}  ({where})")
                        continue
                    problems.append(f"{where}: figure {f.text!r} has no row in the table's "
                                    f"{', '.join(sorted({s.split()[0] for s in sources}))}")
    return problems, backed


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--readme", type=Path, default=REPO / "README.md")
    p.add_argument("--logs", type=Path, default=REPO / "benchmarks" / "logs",
                   help="the folder that claim paths benchmarks/logs/... resolve against")
    p.add_argument("--results", type=Path, default=None,
                   help="RESULTS.md whose headings the table's links must name (default: next to the README)")
    p.add_argument("--tracked", action="store_true", help="each named log must be tracked by git")
    p.add_argument("--no-results", action="store_true", help="check the README's table only, not RESULTS.md's")
    p.add_argument("-v", "--verbose", action="store_true", help="print the row behind each figure")
    a = p.parse_args(argv)
    problems, backed = check(a.readme, a.logs, a.tracked, a.results)
    results = a.results or a.readme.parent / "benchmarks" / "RESULTS.md"
    if not a.no_results:
        p2, b2 = check_results(results, a.logs, a.tracked)
        problems, backed = problems + p2, backed + b2
    if a.verbose:
        print("\n".join(backed))
    exempt = sum(1 for b in backed if b.startswith(EXEMPT))
    n = len(backed) - exempt
    for line in problems:
        print(f"check_claims: {line}", file=sys.stderr)
    if problems:
        print(f"check_claims: {len(problems)} figure(s) not backed ({n} backed)", file=sys.stderr)
        return 1
    print(f"check_claims: all {n} figures backed by rows under benchmarks/logs/"
          + (f" ({exempt} tables exempt as not claims)" if exempt else ""))
    return 0


if __name__ == "__main__":
    sys.exit(main())
