"""The common package's exception base."""


class InputError(ValueError):
    """An array handed to a ``common`` helper has the wrong shape, dtype or values; the message
    names the argument and the expected form."""
