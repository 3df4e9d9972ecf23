"""The fusion package's exception base."""


class FusionError(Exception):
    """Base class of known errors raised by ``fusion`` (bad configuration, bad state)."""
