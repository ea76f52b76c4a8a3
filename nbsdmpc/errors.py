"""The one error type for bad input: the CLI prints its message on one line and exits 2."""

from __future__ import annotations

import difflib
from collections.abc import Iterable


class InputError(ValueError):
    """Bad input from a user: a file, a key, an argument. The message names where and what was expected."""

    def __init__(self, message: str = ""):
        """Control characters (a key named "a\nb") are escaped, so the message stays one line."""
        super().__init__("".join(c if c.isprintable() else repr(c)[1:-1] for c in str(message)))


def did_you_mean(word: str, choices: Iterable[str]) -> str:
    """A ' (did you mean "x"?)' suffix for an unknown name, or '' when nothing is close."""
    close = difflib.get_close_matches(word, list(choices), n=1, cutoff=0.6)
    return f' (did you mean "{close[0]}"?)' if close else ""
