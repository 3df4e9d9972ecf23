"""The ``inhand`` command line. Known errors and I/O errors (a full disk, a missing file)
become one line on stderr and exit code 1; usage errors exit 2 (click)."""

from __future__ import annotations

import sys

import typer

from eval.commands import calibrate_estimators as calibrate_estimators_cmd
from eval.commands import data
from eval.commands import evaluate as eval_cmd
from eval.commands import importers as importer_cmds
from eval.commands import ros as ros_commands
from eval.commands import sim as sim_commands
from eval.commands import slip as slip_cmd
from eval.commands import train as train_cmd
from eval.errors import KNOWN_ERRORS, error_line

app = typer.Typer(
    name="inhand",
    help="In-hand object pose estimation: simulate, train DGML, estimate, track, evaluate.\n\n"
         "Example: inhand demo --out inhand-demo",
    no_args_is_help=True,
    add_completion=False,
    pretty_exceptions_enable=False,
    context_settings={"help_option_names": ["-h", "--help"]},
)


def version() -> str:
    """The installed distribution's version, else the one in the source tree's
    ``pyproject.toml`` (a checkout run as ``python -m eval.cli`` without ``pip install``)."""
    from importlib import metadata

    try:
        return metadata.version("inhand")
    except metadata.PackageNotFoundError:
        import re
        from pathlib import Path

        pyproject = Path(__file__).resolve().parents[1] / "pyproject.toml"
        text = pyproject.read_text() if pyproject.is_file() else ""
        found = re.search(r'^version\s*=\s*"([^"]+)"', text, re.MULTILINE)
        return found.group(1) if found else "unknown"


def _print_version(value: bool) -> None:
    if value:
        typer.echo(f"inhand {version()}")
        raise typer.Exit()


@app.callback()
def _root(
    show_version: bool = typer.Option(False, "--version", callback=_print_version, is_eager=True,
                                      help="Print the version and exit."),
) -> None:
    """In-hand object pose estimation: simulate, train DGML, estimate, track, evaluate."""


app.command("validate")(data.validate)
app.command("import-folder")(importer_cmds.import_folder)
app.command("import-bag")(ros_commands.import_bag)
app.command("track")(ros_commands.track)
app.command("export")(ros_commands.export)
app.command("simulate")(sim_commands.simulate)
app.command("sim-preview")(sim_commands.sim_preview)
app.command("train")(train_cmd.train)
app.command("calibrate")(train_cmd.calibrate)
app.command("calibrate-estimators")(calibrate_estimators_cmd.calibrate_estimators)
app.command("export-onnx")(train_cmd.export_onnx)
app.command("eval")(eval_cmd.evaluate)
app.command("demo")(eval_cmd.demo)
app.command("slip")(slip_cmd.slip)


def main(argv: list[str] | None = None) -> int:
    """Entry point of the ``inhand`` console script; returns the exit code."""
    try:
        app(args=argv, prog_name="inhand")
    except (*KNOWN_ERRORS, OSError) as exc:  # one line, never a traceback (ENOSPC, EACCES, ...)
        typer.echo(f"inhand: error: {error_line(exc)}", err=True)
        return 1
    except MemoryError:
        typer.echo("inhand: error: out of memory (see docs/guarantees.md for the input bounds)", err=True)
        return 1
    except SystemExit as exc:  # click's own exits: 0 for help, 2 for usage errors
        return exc.code if isinstance(exc.code, int) else (0 if exc.code is None else 1)
    return 0


if __name__ == "__main__":  # pragma: no cover
    sys.exit(main())
