"""Dataset commands: ``validate``."""

from __future__ import annotations

from pathlib import Path

import typer


def validate(directory: Path = typer.Argument(..., help="Dataset directory (holds manifest.json).")) -> None:
    """Check a dataset: files, checksums, shapes, dtypes, stamps, NaN in ground truth.

    Example: inhand validate DATA/small
    """
    from eval.validate import validate_dataset

    problems = validate_dataset(directory)
    for line in problems:
        typer.echo(line)
    if problems:
        typer.echo(f"{directory}: {len(problems)} problem(s)", err=True)
        raise typer.Exit(1)
    typer.echo(f"{directory}: ok")
