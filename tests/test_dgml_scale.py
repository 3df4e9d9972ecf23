"""Training as separate processes: a run killed with SIGKILL and resumed ends with the weights of
an uninterrupted run; 2-process DDP (gloo, torchrun) keeps both ranks identical and the loss falls."""

from __future__ import annotations

import json
import os
import signal
import socket
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest

torch = pytest.importorskip("torch")

from dgml.checkpoint import load_checkpoint  # noqa: E402
from eval.cli import main  # noqa: E402
from tests.test_dgml_train import synthetic_dataset  # noqa: E402

REPO = Path(__file__).resolve().parents[1]


@pytest.fixture(scope="module")
def dataset(tmp_path_factory):
    return synthetic_dataset(tmp_path_factory.mktemp("dgml_scale_data"),
                             [f"q{i:02d}" for i in range(7)], seed=11, t=24,
                             splits={"train": slice(5), "eval": slice(5, None)})


def _args(data, out, epochs, extra=()):
    return ["train", "--data", str(data), "--out", str(out), "--preset", "tiny", "--window", "5",
            "--epochs", str(epochs), "--windows-per-epoch", "32", "--batch-size", "8",
            "--lr", "0.01", "--seed", "5", "--threads", "1", "--device", "cpu", "--no-progress",
            *extra]


def _env():
    return {**os.environ, "OMP_NUM_THREADS": "1", "PYTHONPATH": str(REPO)}


def _cli(args) -> list[str]:
    return [sys.executable, "-c", "import sys; from eval.cli import main; sys.exit(main(sys.argv[1:]))",
            *args]


@pytest.mark.slow  # ~40 s on the loaded CI box; the in-process variant is in test_dgml_train
def test_resume_after_sigkill_equals_uninterrupted(dataset, tmp_path):
    epochs = 6
    ref, killed = tmp_path / "ref", tmp_path / "killed"
    torch.set_num_threads(1)  # the reference in this process (same code path as the CLI)
    assert main(_args(dataset, ref, epochs)) == 0
    proc = subprocess.Popen(_cli(_args(dataset, killed, epochs)), env=_env(), cwd=REPO,
                            stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    deadline = time.monotonic() + 240
    while not (killed / "last.pt").exists() and proc.poll() is None and time.monotonic() < deadline:
        time.sleep(0.02)
    proc.send_signal(signal.SIGKILL)  # mid-run: the first checkpoint has just been written
    proc.wait(timeout=30)
    assert proc.returncode == -signal.SIGKILL
    done = load_checkpoint(killed / "last.pt")["epoch"]
    assert 1 <= done < epochs, "the kill must land before the run's end"
    subprocess.run(_cli(_args(dataset, killed, epochs, ["--resume"])), check=True, env=_env(),
                   cwd=REPO, capture_output=True, timeout=300)
    a, b = (load_checkpoint(r / "last.pt") for r in (ref, killed))
    assert a["epoch"] == b["epoch"] == epochs
    for key, value in a["state_dict"].items():
        torch.testing.assert_close(b["state_dict"][key], value, rtol=1e-6, atol=1e-7)
    assert [h["train_loss"] for h in a["history"]] == pytest.approx(
        [h["train_loss"] for h in b["history"]], rel=1e-6)


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def test_ddp_two_cpu_ranks_identical_and_loss_falls(dataset, tmp_path):
    out = tmp_path / "ddp"
    cmd = [sys.executable, "-m", "torch.distributed.run", "--nproc_per_node", "2",
           "--master_addr", "127.0.0.1", "--master_port", str(_free_port()),
           str(Path(sys.executable).parent / "inhand"), *_args(dataset, out, 4)]
    proc = subprocess.run(cmd, env=_env(), cwd=REPO, capture_output=True, text=True, timeout=300)
    assert proc.returncode == 0, proc.stderr[-2000:]
    metrics = json.loads((out / "metrics.json").read_text())
    assert metrics["world_size"] == 2
    assert metrics["rank_weight_spread"] == 0.0  # whole state_dict, BN statistics included
    history = load_checkpoint(out / "last.pt")["history"]
    assert all(h["rank_weight_spread"] == 0.0 for h in history)
    assert history[-1]["train_loss"] < 0.8 * history[0]["train_loss"]
    assert json.loads((out / "config.json").read_text())["world_size"] == 2
    assert history[0]["frames"] == 2 * 32 * 5  # both ranks' windows counted


def test_bf16_channels_last_training_runs_and_learns(dataset, tmp_path):
    from dgml.train import TrainConfig
    from eval.pipelines.train_data import train

    torch.set_num_threads(1)
    cfg = TrainConfig(data=str(dataset), out=str(tmp_path / "bf16"), preset="tiny", window=5,
                      epochs=3, windows_per_epoch=32, batch_size=8, lr=1e-2, threads=1, seed=5,
                      bf16=True, channels_last=True)
    train(cfg, progress=False)
    ckpt = load_checkpoint(tmp_path / "bf16" / "last.pt")
    assert ckpt["config"]["bf16"] and ckpt["config"]["channels_last"]
    assert all(v.dtype in (torch.float32, torch.int64) for v in ckpt["state_dict"].values())
    hist = ckpt["history"]
    assert np.isfinite(hist[-1]["val_loss"]) and hist[-1]["train_loss"] < hist[0]["train_loss"]
