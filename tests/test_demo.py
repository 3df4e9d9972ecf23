"""``inhand demo``: the embedded default simulates held-out data, evaluates and reports."""

from __future__ import annotations

import json

import pytest

from eval.cli import main
from eval.commands.evaluate import DEMO_OBJECTS, shipped_checkpoints
from eval.experiments.runner import check_metrics_schema

torch = pytest.importorskip("torch")


def test_demo_objects_are_held_out():
    from eval.sim.catalog import load_catalog

    catalog = load_catalog([])
    assert all(not catalog[o].known for o in DEMO_OBJECTS)


def test_shipped_checkpoints_are_checkpoint_files():
    for path in shipped_checkpoints():
        assert path.suffix == ".pt" and path.is_file()


@pytest.mark.slow
def test_demo_end_to_end(tmp_path, capsys):
    from test_eval_cli import _tiny_checkpoint

    torch.set_num_threads(1)
    ckpts = [_tiny_checkpoint(tmp_path / f"{v}.pt", v) for v in ("image", "tactile", "nogate", "dgml")]
    out = tmp_path / "demo"
    args = ["demo", "--out", str(out), "--long-steps", "40", "--max-sequences", "2",
            "--checkpoints", ",".join(map(str, ckpts))]
    assert main(args) == 0
    m = json.loads((out / "metrics.json").read_text())
    assert check_metrics_schema(m) == []
    assert set(m["table1"]["dgml"]["normal"]) == {"unknown"}  # the demo holds unknown objects only
    assert (out / "report.md").is_file() and (out / "config.json").is_file()
    assert "report.md written" in capsys.readouterr().out
