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


class OutputError(UsageError):
    """An output cannot be written as asked: it exists (without --overwrite), or its folder is missing or read-only.
    Checked before any work starts (carpe.files.check_output)."""


# Exit statuses of every command (the README's table; `carpe --help` says them too).
EXIT_OK = 0  # done, and what was asked holds
EXIT_ERROR = 1  # refused or failed, one `Error: ...` line: a bad value, input or output, or the machine
EXIT_USAGE = 2  # the command line itself (click): an unknown option, a missing argument
EXIT_NOTHING = 3  # it ran to its end, but there is no result to trust: the target was never picked, no frame was done
EXIT_DIFFERS = 4  # a check ran and failed: `--verify` found decisions that differ from the recording's
EXIT_SIGINT = 130  # stopped by Ctrl-C; every output holds what was done until then
EXIT_SIGTERM = 143  # stopped by SIGTERM, likewise
