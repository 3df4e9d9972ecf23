"""The estimators package's exception base."""


class EstimatorError(Exception):
    """Base class of known errors raised by ``estimators`` (bad configuration, wrong input form)."""
