"""The exception the learning library raises for bad input."""

from __future__ import annotations


class LearningError(ValueError):
    """Input the learning routines cannot use: wrong shapes, non-finite values, no data.

    The message names the offending field first (``"t_in_c: ..."``) so that a command
    line or an API can print it as a one-line error.
    """
