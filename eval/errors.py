"""The eval package's exception base."""


class EvalError(Exception):
    """Base class of known errors raised by ``eval`` (bad dataset, bad file, bad config)."""


class DatasetError(EvalError):
    """A dataset directory, manifest or sequence file is missing, malformed or inconsistent."""
