"""The CLI's one error type: a bad input or a refused run, printed as one line (exit code 2)."""

from __future__ import annotations


class CLIError(Exception):
    """A problem with the command's input, reported in one line with exit code 2 before any work starts."""
