"""The root of odomlab's own errors, and how the command lines end on one.

Every error the project raises on purpose derives from :class:`OdomlabError`,
down one of three branches, so a command line can tell the user's mistake
from a failing device or link, and both from a bug:

- :class:`UserError`: bad input, a wrong or damaged file, a bad config. The
  message names the file/key/field; the CLI prints it on one line and exits 2.
- :class:`DeviceError`: a device on the robot failed (opening, framing, I/O).
- :class:`LinkError`: the robot link, or the robot's reply to a request.

Classes that callers catch by a standard base (``ValueError``,
``RuntimeError``, ...) keep that base beside the branch. Anything else that
reaches a CLI is a bug: :func:`report_bug` prints its traceback and says so.
"""

from __future__ import annotations

import sys
import traceback

from shared import __version__


class OdomlabError(Exception):
    """An error odomlab raises on purpose (never a bug)."""


class UserError(OdomlabError):
    """The user's input is wrong: the CLI prints the message alone and exits 2."""


class DeviceError(OdomlabError):
    """A device on the robot failed or sent something it should not."""


class LinkError(OdomlabError):
    """The robot link failed, or the robot refused a request."""


class InputError(UserError, ValueError):
    """A bad value on the command line or in a file (a ``ValueError`` for old callers)."""


class MissingFileError(UserError, FileNotFoundError):
    """A file or folder the user named is not there."""


#: the exit code of a user error (argparse uses it for bad arguments too)
USER_ERROR_EXIT = 2
#: the exit code of a bug (an uncaught exception in Python exits 1 too)
BUG_EXIT = 1


def report_bug(prog: str, exc: BaseException) -> int:
    """Print ``exc``'s traceback and a line saying it is a bug to report; the exit code."""
    traceback.print_exception(type(exc), exc, exc.__traceback__, file=sys.stderr)
    print(
        f"{prog}: this is a bug in odomlab {__version__} ({type(exc).__name__}), not your "
        "mistake: please report it on the project's issue tracker with the traceback above "
        f"and the output of `{prog} --version`",
        file=sys.stderr,
    )
    return BUG_EXIT


def exit_code_for(prog: str, exc: Exception) -> int:
    """Say what ended a command on stderr; its exit code.

    The user's mistakes (and a file the user named that cannot be opened) are
    one line and 2; a device or the link failing is one line and 1; anything
    else is a bug, with its traceback.
    """
    named_file = isinstance(exc, FileNotFoundError) or (
        isinstance(exc, OSError) and exc.filename is not None
    )
    if isinstance(exc, UserError) or named_file:
        print(f"{prog}: {exc}", file=sys.stderr)
        return USER_ERROR_EXIT
    if isinstance(exc, DeviceError | LinkError):
        print(f"{prog}: {exc}", file=sys.stderr)
        return 1
    return report_bug(prog, exc)
