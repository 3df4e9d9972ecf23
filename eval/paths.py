"""Confined paths: every path that comes from data (manifest ``file`` entries, sequence names,
grasp folder names, mapping-file paths) is checked here before it is joined to a directory.

A *safe name* is one path component matching :data:`SAFE_NAME` (letters, digits, ``.``, ``_``
and ``-``, starting with a letter or digit, at most 128 characters): no separators, no ``..``,
no hidden files, nothing a shell or another OS reads specially. A *confined path* is relative,
made of safe names, and stays inside its root after resolving symbolic links. Anything else
is refused with one :class:`PathError` naming the field.
"""

from __future__ import annotations

import re
from pathlib import Path, PurePosixPath

from eval.errors import EvalError

#: one path component: what a sequence name or a file name from data may look like
SAFE_NAME = re.compile(r"^[A-Za-z0-9][A-Za-z0-9._-]{0,127}$")


class PathError(EvalError):
    """A path or name from data is absolute, escapes its root or has unsafe characters."""


def safe_name(name: object, *, field: str) -> str:
    """``name`` itself when it is one safe path component, else :class:`PathError`."""
    if not isinstance(name, str) or not SAFE_NAME.match(name):
        raise PathError(f"{field}: {name!r} is not a safe name (expected letters, digits, '.', "
                        f"'_' or '-', starting with a letter or digit, at most 128 characters)")
    return name


def confined(root: Path | str, rel: object, *, field: str) -> Path:
    """``root / rel`` for a relative path of safe names that stays inside ``root`` (symbolic
    links resolved), else :class:`PathError` naming ``field``."""
    if not isinstance(rel, str) or not rel:
        raise PathError(f"{field}: expected a relative path inside {root}, got {rel!r}")
    pure = PurePosixPath(rel)
    if pure.is_absolute() or "\\" in rel or rel.startswith("~"):
        raise PathError(f"{field}: {rel!r} must be a relative path inside {root}")
    for part in pure.parts:
        safe_name(part, field=field)
    root = Path(root)
    path = root.joinpath(*pure.parts)
    base = root.resolve()
    if not path.resolve().is_relative_to(base):
        raise PathError(f"{field}: {rel!r} leads outside {root} (a symbolic link?)")
    return path


def sanitise(text: str, *, fallback: str = "grasp") -> str:
    """A safe name made from ``text`` (unsafe characters become ``_``; what an importer uses to
    name sequences after folders or bags). Distinct inputs of safe characters stay distinct."""
    out = re.sub(r"[^A-Za-z0-9._-]", "_", text).lstrip("._-")[:128]
    return out if SAFE_NAME.match(out) else fallback
