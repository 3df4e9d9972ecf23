"""The eval package's exception base, and the one rule for reporting known errors on a
command line: one line on stderr and exit code 1, never a traceback."""

from __future__ import annotations

import sys
from typing import Callable

from common.errors import InputError
from dgml.errors import DGMLError
from estimators.errors import EstimatorError
from fusion.errors import FusionError


class EvalError(Exception):
    """Base class of known errors raised by ``eval`` (bad dataset, bad file, bad config)."""


class DatasetError(EvalError):
    """A dataset directory, manifest or sequence file is missing, malformed or inconsistent."""


#: the packages' own error bases: bad input named with its file, field and expected form
KNOWN_ERRORS = (EvalError, DGMLError, EstimatorError, FusionError, InputError)


def error_line(exc: BaseException) -> str:
    """The one-line message of a known error or an I/O error (ENOSPC, EACCES, a missing file:
    the file name first)."""
    if isinstance(exc, OSError):
        where = f"{exc.filename}: " if getattr(exc, "filename", None) else ""
        return where + " ".join(str(exc.strerror or exc).split())
    return " ".join(str(exc).split())


def reporting_errors(prog: str, main: Callable[[], int]) -> int:
    """``main()``, with a known error or an I/O error reported as ``PROG: error: ...`` on
    stderr and exit code 1 (the module entry points of ``eval.experiments``)."""
    try:
        return main()
    except (*KNOWN_ERRORS, OSError) as exc:
        print(f"{prog}: error: {error_line(exc)}", file=sys.stderr)
        return 1
