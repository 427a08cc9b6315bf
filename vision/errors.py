"""Errors raised by vision functions on bad input."""

from __future__ import annotations


class VisionInputError(ValueError):
    """Raised when an image, template, point set or parameter cannot be used.

    The message names the argument and what is wrong with it (shape, dtype, size, range).
    """
