"""Errors the example reports to its user as one line (``error: ...``, exit status 2).

``python -m examples.pose3d`` prints these without a traceback: a bad file, a bad option,
missing data, a refused checkpoint, a run folder that is taken. Everything else is a bug
and keeps its traceback. Each class also derives from the builtin a caller would expect
(``ValueError``, ``FileExistsError``), so ``except ValueError`` keeps working.
"""

from __future__ import annotations

__all__ = ["PoseError", "InputError", "RunExistsError", "is_user_error", "one_line"]


class PoseError(Exception):
    """Base of the errors that are the user's to fix (reported without a traceback)."""


class InputError(PoseError, ValueError):
    """A bad file, option or value; the message names what was expected and what came."""


class RunExistsError(PoseError, FileExistsError):
    """The run folder is taken: it holds a run, or another process is writing it."""


def is_user_error(exc: BaseException) -> bool:
    """True for errors reported as one line: ours, and the operating system's refusals.

    A missing file, a full disk or a permission problem (``OSError``) is the user's
    environment, not a bug in this code.
    """
    return isinstance(exc, (PoseError, OSError))


def one_line(exc: BaseException) -> str:
    """The message of ``exc`` on one line (a ``KeyError`` without its quotes)."""
    text = str(exc.args[0]) if isinstance(exc, KeyError) and exc.args else str(exc)
    if isinstance(exc, OSError) and not isinstance(exc, PoseError) and exc.filename:
        text = f"{exc.strerror or text}: {exc.filename}" if exc.strerror else text
    text = " ".join(part.strip() for part in text.splitlines() if part.strip())
    return text or type(exc).__name__
