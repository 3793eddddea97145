"""The root exception of the core library and its few specialisations."""


class OrthosisError(Exception):
    """Root of every error the core library raises on purpose."""


class InvalidInputError(OrthosisError, ValueError):
    """Input data (a message, a vector, a file) is malformed; the message names what and where."""


class ModelFormatError(OrthosisError, ValueError):
    """A model document is not a valid model of a supported version."""
