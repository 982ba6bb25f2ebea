"""The one exception type for user-facing mistakes (bad input, missing files, refused overwrites).

The CLI turns it into a one-line `error: ...` message and exit code 2; anything else is a bug
and keeps its traceback.
"""


class CcrigError(Exception):
    """A problem the user can fix; the message names the problem and the fix."""


def check_range(flag: str, value: float, low: float, high: float) -> None:
    """Refuse a numeric option outside [low, high] (or NaN), naming the flag and the range."""
    if value != value:  # NaN compares false with every bound
        raise CcrigError(f"{flag} must be a number in [{low:g}, {high:g}], got nan")
    if value < low:
        bound = "positive" if low == 1 else f"at least {low:g}"
        raise CcrigError(f"{flag} must be {bound}, got {_short(value)}")
    if value > high:
        raise CcrigError(f"{flag} must be at most {high:g}, got {_short(value)}")


def _short(value: float) -> str:
    """A number for a message: a 400-digit integer is its first digits and its length."""
    text = str(value) if isinstance(value, int) else f"{value:g}"
    return text if len(text) <= 20 else f"{text[:8]}... ({len(text)} digits)"
