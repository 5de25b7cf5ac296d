"""The one family of user-facing errors.

Every error that a user can fix (a bad file, a bad value, a missing model, a machine that cannot do what is
asked) is a `CarpeError` of one of four kinds. The CLI prints those as one line and exits 1; anything else is a
bug in carpe and is shown with its traceback. Each module's own error class (`SessionError`, `TargetError`, ...)
derives from one kind, so a caller can catch as narrowly or as broadly as it needs. The kinds keep the builtin
base their errors had before the family existed (a bad value is still a ValueError, a model problem a
RuntimeError), so `except ValueError` around a parse still means what it says.
"""

from __future__ import annotations


class CarpeError(Exception):
    """A problem the user can fix; its message says what to do."""


class InputError(CarpeError, ValueError):
    """A file given to carpe cannot be used: a video, a session, a bag, a dataset, a harvest, a decisions file."""


class UsageError(CarpeError, ValueError):
    """A bad config value or argument: an unknown key, a --target that names nobody, an output that exists."""


class ModelError(CarpeError, RuntimeError):
    """A model file is missing, corrupt (sha256), or of another architecture."""


class EnvironmentProblem(CarpeError):
    """The machine cannot do what is asked: an unwritable folder, a full disk, a camera that does not open."""
