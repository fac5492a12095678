"""Errors a user can fix: they name the file, field or key, and services exit with status 2."""

from __future__ import annotations


class BadInput(Exception):
    """Bad user input (missing file, bad calibration, bad config key). Exit status 2, no traceback."""

    exit_code = 2
