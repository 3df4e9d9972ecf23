"""ruff, as configured in pyproject.toml, is clean on every package, the benches and the tests;
mypy on fusion/, estimators/, common/.

Each runs only when installed (the ``test`` extra lists both) and skips cleanly otherwise.
"""

from __future__ import annotations

import importlib.util
import subprocess
import sys
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
PACKAGES = ("fusion", "estimators", "common")   # mypy
LINTED = PACKAGES + ("dgml", "eval", "bench", "tests")   # ruff


def _run(tool: str, *args: str) -> subprocess.CompletedProcess:
    if importlib.util.find_spec(tool) is None:
        pytest.skip(f"{tool} not installed (pip install 'inhand[test]')")
    return subprocess.run([sys.executable, "-m", tool, *args], cwd=ROOT, capture_output=True,
                          text=True, timeout=600)


def test_ruff_is_clean():
    res = _run("ruff", "check", "--no-cache", *LINTED)
    assert res.returncode == 0, res.stdout + res.stderr


@pytest.mark.slow
def test_mypy_is_clean(tmp_path):
    res = _run("mypy", "--cache-dir", str(tmp_path / "cache"), *PACKAGES)
    assert res.returncode == 0, res.stdout + res.stderr
    assert "Success" in res.stdout


def test_every_package_ships_py_typed_and_exports_what_all_names():
    for pkg in ("common", "fusion", "estimators", "dgml", "eval"):
        assert (ROOT / pkg / "py.typed").is_file()
        mod = importlib.import_module(pkg)
        assert mod.__all__ and all(getattr(mod, n) is not None for n in mod.__all__)
