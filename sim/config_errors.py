"""The error raised for a bad simulator config file or option."""

from __future__ import annotations


class SimConfigError(ValueError):
    """A config key that is missing, unknown, of the wrong type or out of range.

    The message starts with the dotted key path, e.g. ``axes.x.soft_max: must be > soft_min``.
    """
