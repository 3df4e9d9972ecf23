"""Another source tree of this project, as the benches' baselines run it (``--baseline-src``):
the commit it is, and the environment of a child interpreter that imports its packages first."""

from __future__ import annotations

import os
import subprocess
import sys
from pathlib import Path


def describe(src: Path | None) -> str | None:
    """``src`` as its git commit (``git rev-parse HEAD``) where it is a checkout, else its path;
    None without a tree."""
    if src is None:
        return None
    out = subprocess.run(["git", "-C", str(src), "rev-parse", "HEAD"], capture_output=True,
                         text=True, check=False)
    return out.stdout.strip() if out.returncode == 0 else str(src)


def child_env(src: Path | None) -> dict[str, str]:
    """This process's environment with ``PYTHONPATH`` = ``src`` (if any), then this
    interpreter's own import path: the child imports ``src``'s packages before these."""
    path = ([str(src)] if src else []) + [p for p in sys.path if p]
    return {**os.environ, "PYTHONPATH": os.pathsep.join(path)}
