"""The one atomic writer: a temporary sibling, fsync, ``os.replace``; files end up mode 0644.

``tempfile.mkstemp`` creates files 0600; results and shipped data are meant to be readable by
the group and others (as an ordinary ``open(..., "w")`` under the usual umask 022 would make
them), so the mode is set before the rename. A failed write leaves no temporary file behind.
"""

from __future__ import annotations

import os
import tempfile
from contextlib import contextmanager
from pathlib import Path
from typing import Callable, Iterator

FILE_MODE = 0o644


def atomic_write_bytes(path: Path | str, data: bytes, *, mode: int = FILE_MODE) -> None:
    """Write ``data`` to ``path`` whole or not at all (readers never see a partial file)."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(prefix=f".tmp-{path.name}-", dir=path.parent)
    try:
        with os.fdopen(fd, "wb") as f:
            f.write(data)
            f.flush()
            os.fsync(f.fileno())
        os.chmod(tmp, mode)
        os.replace(tmp, path)
    except OSError as exc:  # a full disk names the file it could not write
        Path(tmp).unlink(missing_ok=True)
        if exc.filename is None:
            raise OSError(exc.errno, exc.strerror, str(path)) from None
        raise
    except BaseException:
        Path(tmp).unlink(missing_ok=True)
        raise


def atomic_write_text(path: Path | str, text: str, *, mode: int = FILE_MODE) -> None:
    """:func:`atomic_write_bytes` of ``text`` encoded as UTF-8."""
    atomic_write_bytes(path, text.encode("utf-8"), mode=mode)


def emit_json(result: object, out: Path | str | None = None, *, indent: int = 1) -> str:
    """Print ``result`` as JSON (what every bench does) and, with ``out``, write the same text
    there atomically; returns the text."""
    import json

    text = json.dumps(result, indent=indent)
    if out:
        atomic_write_text(out, text + "\n")
    print(text)
    return text


# -- whole directories -------------------------------------------------------------------------
#: prefix of every temporary sibling this module creates; ``clean_stale`` removes leftovers
TMP_PREFIX = ".tmp-"


def _exchange(a: Path, b: Path) -> bool:
    """Swap two existing paths in one step (Linux ``renameat2(RENAME_EXCHANGE)``); False where
    the system or file system does not offer it."""
    import ctypes
    import ctypes.util

    try:
        libc = ctypes.CDLL(ctypes.util.find_library("c") or "libc.so.6", use_errno=True)
        fn = libc.renameat2
    except (OSError, AttributeError):
        return False
    at_fdcwd, rename_exchange = -100, 2
    rc = fn(at_fdcwd, os.fsencode(str(a)), at_fdcwd, os.fsencode(str(b)), rename_exchange)
    return rc == 0


def clean_stale(out: Path | str) -> list[Path]:
    """Remove temporary siblings of ``out`` left by a killed writer (``.tmp-<name>-*``); a kill
    between the two renames of the fallback swap leaves ``out`` absent and the previous state in
    ``.tmp-<name>-old-*``: that one is put back first. Returns the paths removed."""
    import shutil

    out = Path(out)
    if not out.parent.is_dir():
        return []
    stale = sorted(out.parent.glob(f"{TMP_PREFIX}{out.name}-*"))
    olds = [p for p in stale if p.name.startswith(f"{TMP_PREFIX}{out.name}-old-")]
    if olds and not out.exists():
        os.replace(olds[0], out)
        stale.remove(olds[0])
    for p in stale:
        if p.is_dir() and not p.is_symlink():
            shutil.rmtree(p, ignore_errors=True)
        else:
            p.unlink(missing_ok=True)
    return stale


@contextmanager
def staged_dir(out: Path | str, *, keep: Callable[[Path], None] | None = None,
               markers: tuple[str, ...] = (), inputs: tuple[Path | str, ...] = ()) -> Iterator[Path]:
    """Build a result directory in a temporary sibling and swap it in whole on success.

    Yields the temporary directory. ``keep(tmp)`` (optional) runs first, to seed it from the
    previous ``out`` (e.g. hard links of immutable files). On success ``out`` is replaced in one
    ``renameat2`` exchange where the system has it (else two renames; :func:`clean_stale`
    repairs a kill between them); on any error, or a kill, ``out`` is left as it was and the
    temporary is removed (now, or by the next run's :func:`clean_stale`). ``markers``: an
    existing non-empty ``out`` is replaced only when it holds one of these files (a previous
    result), never a directory of something else (``FileExistsError``). ``inputs``: paths the
    writer reads; one inside ``out`` is refused (the swap would delete it).
    """
    import shutil

    out = Path(out)
    for src in inputs:
        if Path(src).resolve().is_relative_to(out.resolve()):
            raise FileExistsError(f"{out}: holds the input {src}; the result would replace it "
                                  f"(choose another output directory)")
    if out.exists() and not out.is_dir():
        raise FileExistsError(f"{out}: exists and is not a directory; refusing to replace it")
    if markers and out.is_dir() and any(out.iterdir()) and not any((out / m).exists() for m in markers):
        raise FileExistsError(f"{out}: exists, is not empty and holds none of {', '.join(markers)} "
                              f"(not a previous result); refusing to replace it")
    out.parent.mkdir(parents=True, exist_ok=True)
    clean_stale(out)
    tmp = Path(tempfile.mkdtemp(prefix=f"{TMP_PREFIX}{out.name}-", dir=out.parent))
    os.chmod(tmp, 0o755)
    try:
        if keep is not None:
            keep(tmp)
        yield tmp
        _fsync_dir(tmp)
        if not out.exists():
            os.replace(tmp, out)
        elif out.is_dir() and _exchange(tmp, out):
            shutil.rmtree(tmp, ignore_errors=True)  # tmp now holds the previous result
        else:
            old = Path(tempfile.mkdtemp(prefix=f"{TMP_PREFIX}{out.name}-old-", dir=out.parent))
            os.rmdir(old)  # a unique name for the previous result
            os.replace(out, old)
            os.replace(tmp, out)
            shutil.rmtree(old, ignore_errors=True)
        _fsync_dir(out.parent)
    except BaseException:
        shutil.rmtree(tmp, ignore_errors=True)
        raise


def _fsync_dir(path: Path) -> None:
    """fsync a directory entry list (so a rename survives a power cut); best effort."""
    try:
        fd = os.open(path, os.O_RDONLY)
    except OSError:
        return
    try:
        os.fsync(fd)
    except OSError:
        pass
    finally:
        os.close(fd)
