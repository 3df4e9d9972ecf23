"""SIGKILL of ``import-bag`` just before its N-th change to the output's folder
(:mod:`tests.faults.killer`): the output is the previous state byte for byte or the complete
result of an uninterrupted run, byte for byte; the rerun succeeds (or, without ``--overwrite``
over a finished import, is refused with one line) and leaves no ``.tmp-*`` behind.

Kills at 6 seeded moments of an ``--overwrite`` import (the harder case: a previous dataset
to keep, the exchange, the removal of the old one), and before every change of a fresh and of
an ``--overwrite`` import. Slow (two child processes per moment); the refused rerun's cleaning
is also checked in process, in the default run.
"""

from __future__ import annotations

import shutil

import numpy as np
import pytest

from eval.validate import validate_dataset
from tests.faults import killer
from tests.faults.util import cli, one_error, snapshot, tiny

TOPICS = ["--camera-topic", "/camera/image_raw", "--tactile-topic", "/tactile/image_raw",
          "--pose-topic", "/gripper/pose"]


def _bag(path, length, seed):
    from eval.export_sensors import write_sequence_bag

    return write_sequence_bag(path, tiny("g", length=length, seed=seed), ros=1)


@pytest.fixture
def bags(tmp_path):
    """(previous bag, new bag, the new bag's uninterrupted import as a snapshot)."""
    old, new = _bag(tmp_path / "old.bag", 12, 1), _bag(tmp_path / "new.bag", 20, 2)
    ref = tmp_path / "ref" / "ds"
    rc, _ = killer.run(["import-bag", str(new), "--out", str(ref), *TOPICS], watch=ref.parent,
                       at=0, log=tmp_path / "ref.log")
    assert rc == 0
    return old, new, snapshot(ref)


def _no_tmp(parent) -> bool:
    return not [p.name for p in parent.iterdir() if p.name.startswith(".tmp-")]


def _kill_and_rerun(args, out, moment, previous: dict, reference: dict, log) -> str:
    """One kill before change ``moment``; checks the state and the rerun; returns the state."""
    rc, changes = killer.run(args, watch=out.parent, at=moment, log=log)
    now = snapshot(out)
    if now == previous:
        state = "previous"
    else:
        assert now == reference, f"kill before {changes[-1:]}: neither previous nor complete"
        assert validate_dataset(out) == []
        state = "complete"
    proc = cli(*args)
    if state == "complete" and "--overwrite" not in args:
        assert proc.returncode == 1 and "--overwrite" in one_error(proc.stderr)
    else:
        assert proc.returncode == 0, proc.stderr[-2000:]
    assert snapshot(out) == reference and _no_tmp(out.parent), changes[-1:]
    return state


def _moments(args, out, log, count=None, seed=0) -> list[int]:
    """Change numbers to kill before: ``count`` seeded ones and the last, or all of them."""
    rc, changes = killer.run(args, watch=out.parent, at=0, log=log)
    assert rc == 0 and len(changes) >= 6, changes
    total = len(changes)
    if count is None:  # total + 1: no kill, the command ends (a kill after it finished)
        return list(range(1, total + 2))
    rng = np.random.default_rng(seed)
    picked = rng.choice(np.arange(1, total), size=count - 1, replace=False)
    return sorted({*map(int, picked), total})


def _setup(old, out, tmp_path):
    """A function that puts the previous state back at ``out`` (a copy of the import of
    ``old``; None: no dataset) and returns its snapshot."""
    if old is None:
        return lambda: (shutil.rmtree(out, ignore_errors=True), out.parent.mkdir(exist_ok=True),
                        {})[-1]
    saved = tmp_path / "saved" / "ds"
    saved.parent.mkdir()
    assert cli("import-bag", str(old), "--out", str(saved), *TOPICS).returncode == 0

    def put_back() -> dict:
        shutil.rmtree(out, ignore_errors=True)
        shutil.copytree(saved, out)
        return snapshot(out)
    return put_back


@pytest.mark.slow
def test_import_bag_overwrite_killed_at_6_moments(tmp_path, bags):
    old, new, reference = bags
    out = tmp_path / "o" / "ds"
    args = ["import-bag", str(new), "--out", str(out), *TOPICS, "--overwrite"]
    setup = _setup(old, out, tmp_path)
    setup()
    seen = []
    for moment in _moments(args, out, tmp_path / "count.log", count=6):
        seen.append(_kill_and_rerun(args, out, moment, setup(), reference, tmp_path / "k.log"))
    assert "previous" in seen, seen


@pytest.mark.slow
@pytest.mark.parametrize("overwrite", [False, True])
def test_import_bag_killed_before_every_change(tmp_path, bags, overwrite):
    old, new, reference = bags
    out = tmp_path / "o" / "ds"
    args = ["import-bag", str(new), "--out", str(out), *TOPICS, *(["--overwrite"] * overwrite)]
    setup = _setup(old if overwrite else None, out, tmp_path)
    setup()
    seen = []
    for moment in _moments(args, out, tmp_path / "count.log"):
        seen.append(_kill_and_rerun(args, out, moment, setup(), reference, tmp_path / "k.log"))
    assert {"previous", "complete"} <= set(seen), seen


def test_refused_import_removes_a_killed_runs_leftovers(tmp_path):
    """Without ``--overwrite`` over a finished import the rerun is refused; the temporaries a
    kill left beside the output (here: planted) go all the same."""
    from eval.importers.mapping import load_mapping
    from eval.importers.rosbag import BagImportError, import_bag

    bag = _bag(tmp_path / "rec.bag", 12, 0)
    mapping = load_mapping(None, camera_topic="/camera/image_raw",
                           tactile_topic="/tactile/image_raw", pose_topic="/gripper/pose")
    out = tmp_path / "o" / "ds"
    import_bag(bag, out, mapping)
    before = snapshot(out)
    (tmp_path / "o" / ".tmp-ds-killed" / "sequences").mkdir(parents=True)
    (tmp_path / "o" / ".tmp-ds-killed" / "sequences" / "x.h5").write_bytes(b"half")
    with pytest.raises(BagImportError, match="--overwrite"):
        import_bag(bag, out, mapping)
    assert snapshot(out) == before and _no_tmp(tmp_path / "o")
