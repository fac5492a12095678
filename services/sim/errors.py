"""The renderer's one exception type."""

from __future__ import annotations


class SynthError(ValueError):
    """Bad input to the synthetic renderer; the message names the field or file."""
