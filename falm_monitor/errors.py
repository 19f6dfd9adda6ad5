"""Exceptions of falm_monitor: each carries a one-line message for the user.

The command line prints ``falm: error: <message>`` and exits 2 for any of them.
"""


class FalmError(Exception):
    """Base of the project's expected errors (bad input, bad usage)."""
