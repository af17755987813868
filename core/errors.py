"""Exceptions raised by ``core``; ``app`` maps them to HTTP status codes."""


class ShapespaceError(Exception):
    """Base class of every error shapespace raises on purpose."""


class InvalidInputError(ShapespaceError, ValueError):
    """Readable but unusable input (empty, too few points, NaN/inf, wrong shape). HTTP 422."""


class UnsupportedFormatError(InvalidInputError):
    """The file format is unknown or not supported. HTTP 415."""


class ModelFormatError(ShapespaceError):
    """A model folder is broken, incomplete, or from an incompatible version."""


class NotFoundError(ShapespaceError, KeyError):
    """An unknown model, instance or job name. HTTP 404."""

    def __str__(self) -> str:  # KeyError quotes its message; keep it readable
        return str(self.args[0]) if self.args else ""


class ConflictError(ShapespaceError):
    """A write based on a stale version (e.g. grasp annotations). HTTP 409."""
