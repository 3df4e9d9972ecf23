"""Another source tree of this project, as the benches' baselines run it (``--baseline-src``):
the commit it is, the environment of a child interpreter that imports its packages first, and
its modules imported beside this tree's in one process."""

from __future__ import annotations

import importlib
import os
import subprocess
import sys
from pathlib import Path
from types import ModuleType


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


def import_beside(src: Path, package: str, modules: tuple[str, ...]) -> dict[str, ModuleType]:
    """``modules`` of ``package`` as the tree ``src`` has them, imported beside this
    interpreter's own, so that two versions run in one process (a lock-step benchmark): this
    tree's ``package`` modules are set aside in ``sys.modules``, ``src``'s imported with ``src``
    first on the path and taken out again, and this tree's put back. Each set keeps the objects
    its own modules imported at module level; a module that ``src``'s code imports only later,
    at call time, would be this tree's, so ``modules`` should name every one it uses."""
    def ours() -> list[str]:
        return [k for k in sys.modules if k == package or k.startswith(package + ".")]

    mine = {k: sys.modules.pop(k) for k in ours()}
    sys.path.insert(0, str(src))
    try:
        got = {name: importlib.import_module(name) for name in modules}
    finally:
        sys.path.remove(str(src))
        for k in ours():
            del sys.modules[k]
        sys.modules.update(mine)
        importlib.invalidate_caches()
    return got
