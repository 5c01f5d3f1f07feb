"""Errors raised at ftjax's boundary (files, bags, configuration).

Every error names the file (or topic), the field or line, and what the user can do about it, so that bad input
never surfaces as a traceback from deep inside JAX.
"""


class FtjaxError(Exception):
    """Base class: a user-facing error with a complete, actionable message."""


class InputError(FtjaxError, ValueError):
    """A file or message is malformed or inconsistent (missing column, NaN, unsorted times, ...)."""


class CapacityError(FtjaxError, RuntimeError):
    """A padded structure would overflow and cannot grow further (e.g. a ray longer than any step bucket)."""
