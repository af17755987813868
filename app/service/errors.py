"""The service's own error types (the rest are ``core.errors`` types); the API maps each to
its HTTP status."""

from __future__ import annotations

from shapespace.core.errors import ShapespaceError


class ServiceBusyError(ShapespaceError):
    """All fit workers are busy and none became free in time. HTTP 503."""


class FitTimeoutError(ShapespaceError):
    """A fit ran past the per-request time limit and was stopped. HTTP 504."""


class PayloadTooLargeError(ShapespaceError):
    """An upload is larger than ``max_upload_bytes``. HTTP 413."""


class FitFailedError(ShapespaceError):
    """The fit worker crashed (a bug, not bad input). HTTP 500."""
