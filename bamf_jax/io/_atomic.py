"""Atomic file and folder writes: everything goes to a temporary sibling first and is moved into
place with ``os.replace`` only when complete, so an interrupt, a full disk or an error never
leaves a half-written trajectory or sequence behind, nor a mix of a new file with the previous
run's others: an output *set* (a run's folder) is one :func:`atomic_dir`, published by one
rename. Every failure path removes the temporary sibling (signals are turned into exceptions by
the ``bamf`` command, so the cleanup runs on SIGINT and SIGTERM too); a process that must end at
once (a second signal) deletes the siblings still in flight with ``remove_temporaries``."""

from __future__ import annotations

import contextlib
import os
import shutil
import signal
import tempfile
from pathlib import Path
from typing import Iterable, Iterator


# Temporary siblings in flight: what ``remove_temporaries`` deletes when the process must end
# at once (a second SIGINT/SIGTERM: ``commands._common.abort``), with no ``finally`` to run.
_LIVE: set[Path] = set()


def _tmp_sibling(path: Path, is_dir: bool) -> Path:
    path.parent.mkdir(parents=True, exist_ok=True)
    if is_dir:
        tmp = Path(tempfile.mkdtemp(prefix=f".{path.name}.tmp-", dir=path.parent))
    else:
        fd, name = tempfile.mkstemp(prefix=f".{path.name}.tmp-", dir=path.parent)
        os.close(fd)
        tmp = Path(name)
    _LIVE.add(tmp)
    return tmp


def remove_on_abort(path: str | os.PathLike, remove: bool = True) -> None:
    """Count ``path`` (a folder this process created and has not yet made a result of, e.g. a
    training run's OUT before its first checkpoint) among the temporaries that an abort
    removes; ``remove=False`` takes it off again (it now holds something to keep)."""
    (_LIVE.add if remove else _LIVE.discard)(Path(path))


def remove_temporaries() -> list[Path]:
    """Delete every temporary sibling still in flight (the process is about to end without
    unwinding); returns what was removed."""
    gone = []
    for tmp in list(_LIVE):
        if tmp.is_dir():
            shutil.rmtree(tmp, ignore_errors=True)
        else:
            tmp.unlink(missing_ok=True)
        _LIVE.discard(tmp)
        gone.append(tmp)
    return gone


@contextlib.contextmanager
def _signals_held():
    """SIGINT and SIGTERM wait (are blocked) while a published set is swapped in: an abort
    between the two renames would leave the previous set in its hidden ``.old-`` folder."""
    import threading

    if threading.current_thread() is not threading.main_thread():
        yield
        return
    sigs = {signal.SIGINT, signal.SIGTERM}
    old = signal.pthread_sigmask(signal.SIG_BLOCK, sigs)
    try:
        yield
    finally:
        signal.pthread_sigmask(signal.SIG_SETMASK, old)


@contextlib.contextmanager
def atomic_file(path: str | os.PathLike, mode: str = "w") -> Iterator:
    """Open a temporary sibling of ``path`` for writing; on success it replaces ``path``."""
    path = Path(path)
    tmp = _tmp_sibling(path, is_dir=False)
    try:
        with open(tmp, mode, **({} if "b" in mode else {"encoding": "utf-8", "newline": "\n"})) as f:
            yield f
            f.flush()
            os.fsync(f.fileno())
        os.chmod(tmp, 0o644)
        os.replace(tmp, path)
    except BaseException:
        tmp.unlink(missing_ok=True)
        raise
    finally:
        _LIVE.discard(tmp)


def write_bytes_atomic(path: str | os.PathLike, data: bytes) -> None:
    with atomic_file(path, "wb") as f:
        f.write(data)


def write_text_atomic(path: str | os.PathLike, text: str) -> None:
    with atomic_file(path, "w") as f:
        f.write(text)


@contextlib.contextmanager
def atomic_dir(path: str | os.PathLike, overwrite: bool = False) -> Iterator[Path]:
    """Yield a temporary sibling folder; on success it becomes ``path``.

    An existing non-empty ``path`` is an error unless ``overwrite``; then it is swapped out and
    removed only after the new folder is in place."""
    path = Path(path)
    if path.exists() and not path.is_dir():
        raise ValueError(f"{path}: exists and is not a folder")
    if path.is_dir() and any(path.iterdir()) and not overwrite:
        raise ValueError(f"{path}: folder exists and is not empty (pass overwrite=True to replace it)")
    tmp = _tmp_sibling(path, is_dir=True)
    try:
        yield tmp
    except BaseException:
        shutil.rmtree(tmp, ignore_errors=True)
        _LIVE.discard(tmp)
        raise
    try:
        _publish_dir(tmp, path)
    except BaseException:
        shutil.rmtree(tmp, ignore_errors=True)
        raise
    finally:
        _LIVE.discard(tmp)


def _publish_dir(tmp: Path, path: Path) -> None:
    """``tmp`` becomes ``path``; a previous ``path`` is removed only once ``tmp`` is in place."""
    with _signals_held():
        os.chmod(tmp, 0o755)
        if path.is_dir():
            old = Path(tempfile.mkdtemp(prefix=f".{path.name}.old-", dir=path.parent))
            os.replace(path, old / path.name)
            try:
                os.replace(tmp, path)
            except BaseException:
                os.replace(old / path.name, path)  # put the previous set back
                shutil.rmtree(old, ignore_errors=True)
                raise
            shutil.rmtree(old, ignore_errors=True)
        else:
            os.replace(tmp, path)


Inputs = Iterable["str | os.PathLike | tuple[str, str | os.PathLike] | None"]


def _labelled(inputs: Inputs) -> Iterator[tuple[str, str]]:
    for item in inputs:
        label, p = item if isinstance(item, tuple) else ("input", item)
        if p is not None and os.fspath(p) != "":
            yield label, os.fspath(p)


def _inside(a: str, b: str) -> bool:
    """Real path ``a`` lies strictly inside real path ``b``."""
    return a != b and os.path.commonpath([a, b]) == b


def _shown(p: str) -> str:
    """``p``, and its real path when that differs (a symlink on the way)."""
    real = os.path.realpath(p)
    return p if real == os.path.abspath(p) else f"{p} (= {real})"


def check_not_input(path: str | os.PathLike, inputs: Inputs, *, option: str = "--out") -> None:
    """Refuse an output ``path`` that is, holds, or lies inside one of ``inputs`` (paths, or
    ``(label, path)`` pairs such as ``("--calib", "cam.yaml")``; None entries are skipped), so
    that writing or replacing an output never changes an input. Paths are compared as real
    paths (``os.path.realpath``: symlinks resolved, whether the paths exist or not), so a
    symlink to the data counts as the data. Raises ValueError naming ``option``, the output
    and the input."""
    out = os.path.realpath(os.fspath(path))
    where = f"{option} {_shown(os.fspath(path))}"
    for label, p in _labelled(inputs):
        q = os.path.realpath(p)
        if q == out:
            raise ValueError(f"{where}: is the input {label} {_shown(p)} itself; write the outputs elsewhere")
        if _inside(q, out):
            raise ValueError(f"{where}: replacing it would remove {label} {_shown(p)}, which it holds; "
                             "write the outputs outside the inputs")
        if _inside(out, q):
            raise ValueError(f"{where}: lies inside the input {label} {_shown(p)}; outputs never go into an input, "
                             "write them outside it")


def check_output_dir(path: str | os.PathLike, *, overwrite: bool = False, option: str = "--out",
                     protect: Inputs = ()) -> Path:
    """Validate an output folder before any work, so that a run never computes results it
    cannot write and never touches its inputs: ``path`` is not, does not hold and does not lie
    inside any of ``protect`` (the inputs, :func:`check_not_input`) nor hold the current
    directory; it is not a file; an existing non-empty folder only with ``overwrite`` (it is
    then replaced as a whole by :func:`atomic_dir`); the nearest existing ancestor is a folder
    where a temporary sibling can be created (probed, so read-only mounts and missing
    permissions are found even as root). Raises ValueError naming ``option`` and the path."""
    path = Path(path)
    where = f"{option} {path}"
    check_not_input(path, protect, option=option)
    cwd, res = os.path.realpath(os.getcwd()), os.path.realpath(path)
    if cwd == res or _inside(cwd, res):
        raise ValueError(f"{where}: replacing it would remove the current directory {cwd}, which it holds")
    if path.exists() or path.is_symlink():
        if not path.is_dir():
            raise ValueError(f"{where}: exists and is not a folder")
        if any(path.iterdir()) and not overwrite:
            raise ValueError(f"{where}: folder exists and is not empty (pass --overwrite to replace it as a whole)")
    anc = path.absolute().parent
    while not anc.exists() and anc != anc.parent:
        anc = anc.parent
    if not anc.is_dir():
        raise ValueError(f"{where}: {anc} is not a folder")
    try:
        probe = tempfile.mkdtemp(prefix=f".{path.name}.probe-", dir=anc)
        os.rmdir(probe)
    except OSError as e:
        raise ValueError(f"{where}: cannot write in {anc} ({e.strerror or e})") from None
    return path


def leftover_temporaries(path: str | os.PathLike) -> list[Path]:
    """Hidden temporary siblings of ``path`` left by an interrupted writer (should be none)."""
    path = Path(path)
    parent = path.absolute().parent
    if not parent.is_dir():
        return []
    return sorted(p for p in parent.iterdir()
                  if p.name.startswith(f".{path.name}.") and any(t in p.name for t in (".tmp-", ".old-", ".probe-")))
