"""The one exception type for user-facing mistakes (bad input, missing files, refused overwrites).

The CLI turns it into a one-line `error: ...` message and exit code 2; anything else is a bug
and keeps its traceback.
"""


class CcrigError(Exception):
    """A problem the user can fix; the message names the problem and the fix."""


def check_range(flag: str, value: float, low: float, high: float) -> None:
    """Refuse a numeric option outside [low, high], naming the flag and the range."""
    if not low <= value <= high:
        raise CcrigError(f"{flag} must be between {low:g} and {high:g}, got {value:g}")
