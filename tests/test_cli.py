"""CLI smoke tests: help lists the sub-commands; exit 0 / 1 (run-time error) / 2 (usage, a bad
choice included); positional inputs with the hidden old ``--data``; a failing command leaves --out
untouched."""

from __future__ import annotations

import subprocess
import sys

from eval.cli import main


def test_help_lists_subcommands(capsys):
    assert main(["--help"]) == 0
    assert "validate" in capsys.readouterr().out


def test_console_script_runs():
    out = subprocess.run([sys.executable, "-m", "eval.cli", "--help"], capture_output=True, text=True)
    assert out.returncode == 0 and "validate" in out.stdout


def test_unknown_command_is_a_usage_error():
    assert main(["no-such-command"]) == 2


import pytest  # noqa: E402

BAD_CHOICES = [  # every Enum option: a value outside the choice is a usage error, before any work
    ["track", "D", "--out", "O", "--tracker", "kalman"],
    ["track", "D", "--out", "O", "--bag-format", "zip"],
    ["export", "D", "--out", "O", "--bag-format", "zip"],
    ["slip", "D", "--out", "O", "--tracker", "kalman"],
    ["simulate", "--out", "O", "--preset", "huge"],
    ["simulate", "--out", "O", "--tactile-renderer", "magic"],
    ["simulate", "--out", "O", "--gel", "moon"],
    ["sim-preview", "--out", "O.png", "--motion", "spin"],
    ["sim-preview", "--out", "O.png", "--shader-lights", "sun"],
    ["train", "D", "--out", "O", "--preset", "huge"],
    ["train", "D", "--out", "O", "--variant", "lidar"],
    ["train", "D", "--out", "O", "--mode", "online"],
    ["train", "D", "--out", "O", "--lr-schedule", "step"],
    ["train", "D", "--out", "O", "--device", "tpu"],
    ["calibrate", "R", "--data", "D", "--out", "O.pt", "--kind", "spline"],
    ["calibrate", "R", "--data", "D", "--out", "O.pt", "--target", "mse"],
]


@pytest.mark.parametrize("argv", BAD_CHOICES, ids=lambda a: f"{a[0]}{a[-2]}")
def test_bad_choice_is_a_usage_error_and_writes_nothing(argv, tmp_path, monkeypatch, capsys):
    monkeypatch.chdir(tmp_path)
    assert main(argv) == 2
    assert "is not one of" in capsys.readouterr().err
    assert not any(tmp_path.iterdir())


def test_input_is_positional_and_the_old_data_flag_still_works(tmp_path, capsys):
    missing = str(tmp_path / "nothing")
    flow = ["--estimators", "optical_flow"]
    for argv in (["track", missing, *flow], ["track", "--data", missing, *flow], ["eval", missing],
                 ["eval", "--data", missing]):
        assert main([*argv, "--out", str(tmp_path / "o")]) == 1, argv
        assert "nothing" in capsys.readouterr().err  # reached the command: a run-time error naming the input
    assert main(["track", "--out", str(tmp_path / "o")]) == 2
    assert main(["track", missing, "--data", missing, "--out", str(tmp_path / "o")]) == 2
    assert not (tmp_path / "o").exists()


def test_failing_command_leaves_its_out_untouched(tmp_path):
    out = tmp_path / "o"
    out.mkdir()
    (out / "metrics.json").write_text("{}")  # a previous result
    assert main(["track", str(tmp_path / "nothing"), "--out", str(out), "--estimators", "optical_flow"]) == 1
    assert main(["eval", str(tmp_path / "nothing"), "--out", str(out), "--checkpoint", str(tmp_path)]) == 1
    assert sorted(p.name for p in out.iterdir()) == ["metrics.json"] and (out / "metrics.json").read_text() == "{}"


def test_shared_options_have_one_definition():
    from eval.commands import options

    assert options.THREADS == 1
    assert [t.value for t in options.Tracker] == ["graph", "ekf"]
    assert [f.value for f in options.BagFormat] == ["ros1", "ros2", "mcap", "none"]


def test_a_missing_extra_is_refused_at_the_start(tmp_path, monkeypatch, capsys):
    from eval.commands import options

    monkeypatch.setattr(options, "_have", lambda module: module != "rosbags")
    out = tmp_path / "o"
    assert main(["track", str(tmp_path), "--out", str(out), "--estimators", "optical_flow"]) == 1
    assert "--bag-format ros2 (or give --bag-format none) needs the optional extra" in capsys.readouterr().err
    assert main(["export", str(tmp_path), "--out", str(out), "--formats", "tum,bag"]) == 1
    assert "inhand[ros]" in capsys.readouterr().err
    assert not out.exists()


def test_train_choices_are_the_tables_they_name():
    from dgml.presets import PRESETS
    from dgml.train import TrainConfig
    from eval.commands import options
    from fusion.gate_covariance import KINDS

    assert [p.value for p in options.NetPreset] == list(PRESETS)
    literal = {name: set(TrainConfig.model_fields[name].annotation.__args__)
               for name in ("variant", "mode", "device", "lr_schedule")}
    assert {v.value for v in options.Variant} == literal["variant"]
    assert {v.value for v in options.TrainMode} == literal["mode"]
    assert {v.value for v in options.Device} == literal["device"]
    assert {v.value for v in options.LrSchedule} == literal["lr_schedule"]
    assert [k.value for k in options.CalibrationKind] == ["auto", *KINDS]


def test_train_threads_keeps_its_documented_default(tmp_path, capsys):
    from dgml.train import TrainConfig

    assert TrainConfig.model_fields["threads"].default == 2  # the recorded training timings' setting
    assert main(["train", str(tmp_path), "--out", str(tmp_path / "o"), "--threads", "0"]) == 2
    assert "--threads" in capsys.readouterr().err and not (tmp_path / "o").exists()
