"""``inhand train`` interrupted while it writes its run directory: no checkpoint is ever read
half-written, ``metrics.json`` never claims an epoch ``last.pt`` lacks, and the rerun
(``--resume`` where ``last.pt`` exists, else the same command) ends with the files of an
uninterrupted run: the same weights in ``last.pt`` and ``best.pt``, history, curves and metrics
(times aside), and no ``.tmp-*`` left.

The configuration's best validation epoch is the first of several, so a resume that skipped
the epoch which set ``best.pt`` would be seen. In the default run the interruption is an
exception thrown into the writer (leaving a planted partial temporary, as a kill would) at
three points; the slow test SIGKILLs the CLI before 6 seeded file-system changes
(:mod:`tests.faults.killer`).
"""

from __future__ import annotations

import csv
import json

import numpy as np
import pytest

torch = pytest.importorskip("torch")

from dgml.checkpoint import load_checkpoint  # noqa: E402
from tests.faults import killer  # noqa: E402
from tests.faults.util import cli  # noqa: E402

TIMES = ("seconds", "frames_per_s", "train_seconds", "train_frames_per_s")
OPTIONS = dict(preset="tiny", window=5, epochs=3, windows_per_epoch=8, batch_size=4, lr=0.03,
               seed=0, threads=1, device="cpu")


@pytest.fixture(scope="module")
def data(tmp_path_factory):
    from tests.test_dgml_train import synthetic_dataset

    return synthetic_dataset(tmp_path_factory.mktemp("train_faults"), [f"q{i}" for i in range(4)],
                             seed=1, t=16, splits={"train": slice(3), "eval": slice(3, None)})


def _fit(data, out, *, resume=False):
    from dgml.train import TrainConfig
    from eval.pipelines.train_data import train

    torch.set_num_threads(1)
    return train(TrainConfig(data=str(data), out=str(out), **OPTIONS), resume=resume,
                 progress=False)


@pytest.fixture(scope="module")
def reference(data, tmp_path_factory):
    out = tmp_path_factory.mktemp("train_ref") / "run"
    _fit(data, out)
    assert json.loads((out / "metrics.json").read_text())["best_epoch"] < OPTIONS["epochs"]
    return out


def _untimed(obj):
    if isinstance(obj, dict):
        return {k: _untimed(v) for k, v in obj.items() if k not in TIMES and k != "out"}
    if isinstance(obj, list):
        return [_untimed(v) for v in obj]
    return obj


def _close(a, b) -> bool:
    """Equal containers, numbers to a relative 1e-6."""
    if isinstance(a, dict) and isinstance(b, dict):
        return a.keys() == b.keys() and all(_close(a[k], b[k]) for k in a)
    if isinstance(a, (list, tuple)) and isinstance(b, (list, tuple)):
        return len(a) == len(b) and all(_close(x, y) for x, y in zip(a, b))
    if isinstance(a, float) or isinstance(b, float):
        return a == pytest.approx(b, rel=1e-6)
    return a == b


def _curves(run):
    with open(run / "curves.csv") as f:
        return [{k: v for k, v in row.items() if k not in TIMES} for row in csv.DictReader(f)]


def assert_same_run(run, ref) -> None:
    """``run`` holds what the uninterrupted ``ref`` holds (weights to float rounding)."""
    assert sorted(p.name for p in run.iterdir()) == sorted(p.name for p in ref.iterdir())
    for name in ("last.pt", "best.pt"):
        a, b = load_checkpoint(run / name), load_checkpoint(ref / name)
        assert a["epoch"] == b["epoch"], name
        for key, value in b["state_dict"].items():
            torch.testing.assert_close(a["state_dict"][key], value, rtol=1e-6, atol=1e-7)
        assert _close(_untimed(a["history"]), _untimed(b["history"])), name
    for name in ("metrics.json", "config.json"):
        got, want = (_untimed(json.loads((r / name).read_text())) for r in (run, ref))
        assert _close(got, want), (name, got, want)
    assert _close([{k: float(v) for k, v in row.items()} for row in _curves(run)],
                  [{k: float(v) for k, v in row.items()} for row in _curves(ref)])


def assert_interrupted_state_sound(run) -> None:
    """What an interrupted run leaves: every checkpoint loads whole, and ``metrics.json``
    (written last) claims no epoch that ``last.pt`` lacks."""
    for name in ("last.pt", "best.pt"):
        if (run / name).exists():
            load_checkpoint(run / name)
    if (run / "metrics.json").exists():
        assert (run / "last.pt").exists()
        done = json.loads((run / "metrics.json").read_text())["epochs_completed"]
        assert done <= load_checkpoint(run / "last.pt")["epoch"]


class _Crash(BaseException):
    """Stands in for a SIGKILL: nothing in the training loop catches it."""


def _crash_at(monkeypatch, name: str, nth: int) -> None:
    """Make the ``nth`` write of run file ``name`` leave a partial temporary and crash."""
    import dgml.checkpoint
    import dgml.train

    real, seen = dgml.checkpoint.atomic_write_bytes, {}

    def write(path, data, **kw):
        seen[path.name] = seen.get(path.name, 0) + 1
        if (path.name, seen[path.name]) == (name, nth):
            (path.parent / f".tmp-{name}-killed").write_bytes(data[: len(data) // 2])
            raise _Crash(name)
        real(path, data, **kw)

    monkeypatch.setattr(dgml.checkpoint, "atomic_write_bytes", write)
    monkeypatch.setattr(dgml.train, "atomic_write_bytes", write)


@pytest.mark.parametrize("name,nth", [("best.pt", 1), ("last.pt", 3), ("metrics.json", 3)])
def test_train_interrupted_while_writing_resumes_exactly(data, reference, tmp_path, monkeypatch,
                                                         name, nth):
    """best.pt #1: before the first epoch is committed; last.pt #3 and metrics.json #3: the
    last epoch (a resume with nothing left to train must still finish the summary)."""
    out = tmp_path / "run"
    with monkeypatch.context() as m:
        _crash_at(m, name, nth)
        with pytest.raises(_Crash):
            _fit(data, out)
    assert_interrupted_state_sound(out)
    _fit(data, out, resume=(out / "last.pt").exists())
    assert_same_run(out, reference)
    assert not list(out.glob(".tmp-*"))


def _args(data, out) -> list[str]:
    opts = [f"--{k.replace('_', '-')}={v}" for k, v in OPTIONS.items()]
    return ["train", "--data", str(data), "--out", str(out), *opts, "--no-progress"]


@pytest.mark.slow
def test_train_sigkilled_at_6_moments_resumes_exactly(data, tmp_path):
    ref = tmp_path / "ref" / "run"
    rc, changes = killer.run(_args(data, ref), watch=ref.parent, at=0, log=tmp_path / "ref.log")
    assert rc == 0 and len(changes) > 20, changes
    rng = np.random.default_rng(4)
    moments = sorted({*map(int, rng.choice(np.arange(1, len(changes)), 5, replace=False)),
                      len(changes)})
    for i, moment in enumerate(moments):
        out = tmp_path / f"k{i}" / "run"
        rc, done = killer.run(_args(data, out), watch=out.parent, at=moment,
                              log=tmp_path / "k.log")
        assert rc == -9, (moment, done[-1:])
        assert_interrupted_state_sound(out)
        resume = ["--resume"] if (out / "last.pt").exists() else []
        proc = cli(*_args(data, out), *resume, timeout=600)
        assert proc.returncode == 0, (moment, done[-1:], proc.stderr[-2000:])
        assert_same_run(out, ref)
        assert not [p for p in (out, out.parent) for q in p.iterdir() if q.name.startswith(".tmp-")]
