"""The one error type of a user's mistake, and the translation of the library's input errors.

A `UsageError` names the argument, file or key that is wrong and what was expected; `main()`
prints it as one line on stderr (`sdt6d COMMAND: message`) and exits with status 2. Anything else
is an internal failure: status 1 with the traceback.

The library raises its own types for bad input it finds while working (BopFormatError,
ConfigError, CheckpointError, ...), each naming the file; `as_usage_errors(...)` turns the ones a
command names into UsageErrors, so a command lists the types it expects and no others are hidden.
"""
from __future__ import annotations

import contextlib


class UsageError(Exception):
    """The user's mistake: names the argument, file or key, and what was expected."""


@contextlib.contextmanager
def as_usage_errors(*types: type, prefix: str = ""):
    """Inside the block, an exception of one of `types` becomes a UsageError with the same
    message (after `prefix`, e.g. the argument it came from)."""
    try:
        yield
    except types as exc:
        raise UsageError(f"{prefix}{one_line(exc)}") from None


def one_line(exc: BaseException) -> str:
    """An exception's message on one line (KeyError's quotes dropped)."""
    text = exc.args[0] if isinstance(exc, KeyError) and exc.args else str(exc)
    return " ".join(str(text).split())
