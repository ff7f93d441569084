"""Errors the command line reports in one line (exit status 2, no traceback)."""


class UsageError(Exception):
    """A problem with the user's input: the message names the problem and the fix."""
