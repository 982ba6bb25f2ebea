"""The one exception type for user-facing mistakes (bad input, missing files, refused overwrites).

The CLI turns it into a one-line `error: ...` message and exit code 2; anything else is a bug
and keeps its traceback.
"""


class CcrigError(Exception):
    """A problem the user can fix; the message names the problem and the fix."""
