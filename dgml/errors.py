"""The dgml package's exception base."""


class DGMLError(Exception):
    """Base class of known errors raised by ``dgml`` (bad checkpoint, bad preset, bad data)."""
