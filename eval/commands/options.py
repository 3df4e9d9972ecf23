"""One definition of each option that several ``inhand`` commands share, and the choices as Enums.

A choice is an :class:`enum.Enum` of strings: click lists the values in ``-h`` and refuses any
other with a usage error (exit 2) before the command runs. Option factories return a fresh
``typer.Option`` so that every command shows the same name, default and help:

- ``--checkpoint`` (one DGML checkpoint: ``track``, ``slip``) and ``--checkpoints`` (several,
  compared side by side: ``eval``, ``demo``; ``--checkpoint`` is accepted there too). Either
  names a ``.pt`` file or a training run directory, resolved by
  :func:`dgml.checkpoint.resolve_checkpoint` (calibrated.pt, else best.pt, else last.pt).
- ``--threads``: torch threads for DGML inference, default :data:`THREADS` (1: results do not
  depend on the machine's core count and parallel runs do not oversubscribe a small machine).
- ``--rate-hz``: the target or recording rate in Hz.
- ``--tracker``: :class:`Tracker`; ``--out``: the result directory, replaced whole.

Inputs are positional (``inhand track BAG``); :func:`input_argument` with
:func:`deprecated_input_flag` keeps the old ``--data PATH`` spelling working, hidden from ``-h``.
"""

from __future__ import annotations

from enum import Enum
from pathlib import Path
from typing import Any, Optional

import typer

#: default torch threads of every command that runs DGML inference (see the module docstring)
THREADS = 1


class Tracker(str, Enum):
    """Back-end of ``estimators.factory``: GTSAM iSAM2 factor graph, or filterpy EKF."""

    graph = "graph"
    ekf = "ekf"


class BagFormat(str, Enum):
    """Pose / sensor bag written: ROS 1 ``.bag``, ROS 2 sqlite3, ROS 2 mcap, or none."""

    ros1 = "ros1"
    ros2 = "ros2"
    mcap = "mcap"
    none = "none"


class Preset(str, Enum):
    """Simulator preset (``eval.sim.config.preset``)."""

    paper = "paper"
    small = "small"
    long = "long"


class Renderer(str, Enum):
    """Tactile renderer of the simulator: the built-in shader, or Taxim (optional extra)."""

    shader = "shader"
    taxim = "taxim"


class Lights(str, Enum):
    """Shader lighting: the default, or the one fitted on a real GelSight's ball presses."""

    default = "default"
    gelsight = "gelsight"


class Gel(str, Enum):
    """Shader gel profile: the default, or the one fitted on real GelSight frames."""

    default = "default"
    real = "real"


class Motion(str, Enum):
    """Kind of simulated in-hand motion."""

    translation = "translation"
    rotation = "rotation"
    combined = "combined"
    long = "long"


class NetPreset(str, Enum):
    """DGML network preset (``dgml.presets.PRESETS``; a test keeps the two lists equal)."""

    paper = "paper"
    half = "half"
    half_lite = "half-lite"
    quarter = "quarter"
    quarter_motion = "quarter-motion"
    tiny = "tiny"
    tiny_motion = "tiny-motion"


class Variant(str, Enum):
    """DGML variant: one modality, both without the gate, or both gated (the paper's DGML)."""

    image = "image"
    tactile = "tactile"
    nogate = "nogate"
    dgml = "dgml"


class TrainMode(str, Enum):
    """``paper``: LSTM state carried, truncated BPTT; ``windowed``: state reset every W steps."""

    paper = "paper"
    windowed = "windowed"


class LrSchedule(str, Enum):
    """Learning rate over the epochs: constant, or cosine down to ``--lr-min``."""

    constant = "constant"
    cosine = "cosine"


class Device(str, Enum):
    """Torch device: ``auto`` (cuda when torch sees one, else cpu), ``cpu`` or ``cuda``."""

    auto = "auto"
    cpu = "cpu"
    cuda = "cuda"


class CalibrationKind(str, Enum):
    """Gate -> covariance model of ``inhand calibrate`` (``fusion.gate_covariance.KINDS``; auto:
    the best held-out fit)."""

    auto = "auto"
    logit_quadratic = "logit_quadratic"
    binned = "binned"
    constant = "constant"


class CalibrationTarget(str, Enum):
    """What the final inflation matches: 95 % coverage of the 95 % ellipse, or mean NEES 3."""

    coverage = "coverage"
    nees = "nees"


def out_option(help: str = "results directory (written in a temporary sibling, swapped in whole)",
               default: Any = ...) -> Any:
    return typer.Option(default, "--out", help=help)


def checkpoint_option() -> Any:
    return typer.Option(None, "--checkpoint", help="DGML checkpoint: a .pt file or a training run "
                        "directory (calibrated.pt, else best.pt, else last.pt)")


def checkpoints_option(help: str = "DGML checkpoints compared side by side: .pt files or run "
                       "directories (repeat, or comma-separate)") -> Any:
    return typer.Option([], "--checkpoints", "--checkpoint", help=help)


def threads_option() -> Any:
    return typer.Option(THREADS, min=1, help="torch threads for DGML inference")


def rate_hz_option(default: Any, help: str) -> Any:
    return typer.Option(default, "--rate-hz", help=help)


def tracker_option() -> Any:
    return typer.Option(Tracker.graph, help="graph (GTSAM iSAM2) or ekf (filterpy)")


def bag_format_option(help: str = "pose bag written beside the TUM/CSV files") -> Any:
    return typer.Option(BagFormat.ros2, help=help)


def _input_callback(key: str, *, flag: bool):
    """Merge the positional input and its hidden ``--data`` alias into one value. click
    processes the parameters given on the command line first, so when the positional's
    callback sees neither, neither was given (a usage error, exit 2)."""

    def merge(ctx: typer.Context, value: Optional[Path]) -> Optional[Path]:
        if ctx.resilient_parsing:
            return value
        seen = ctx.meta.setdefault("inhand.inputs", {})
        other = seen.get(key)
        if value is not None and other is not None:
            raise typer.BadParameter(f"give {key.upper()} or --{key}, not both")
        if value is not None:
            seen[key] = value
        elif other is None and not flag:
            raise typer.BadParameter(f"missing input {key.upper()} (the first argument)")
        return value if value is not None else other

    return merge


def input_argument(help: str, *, key: str = "data") -> Any:
    """The command's input as a positional argument (``--data`` is its deprecated alias)."""
    return typer.Argument(None, help=help, metavar=key.upper(), show_default=False,
                          callback=_input_callback(key, flag=False))


def deprecated_input_flag(key: str = "data") -> Any:
    """Hidden ``--data PATH``: the old spelling of the positional input, still accepted."""
    return typer.Option(None, f"--{key}", hidden=True, callback=_input_callback(key, flag=True))


def _have(module: str) -> bool:
    import importlib.util

    return importlib.util.find_spec(module) is not None


def require_extra(module: str, *, extra: str, why: str) -> None:
    """Refuse to start (exit 1, nothing written) when the optional ``module`` is missing,
    rather than failing after the work is done."""
    if not _have(module):
        from eval.errors import EvalError

        raise EvalError(f"{why} needs the optional extra: pip install 'inhand[{extra}]'")
