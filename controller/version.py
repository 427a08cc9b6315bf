"""The software version string, from the installed package metadata."""

from __future__ import annotations

from importlib import metadata

__all__ = ["software_version"]

_UNKNOWN = "0+unknown"


def software_version() -> str:
    """Version of the installed ``chipcell`` distribution (``"0+unknown"`` if not installed)."""
    try:
        return metadata.version("chipcell")
    except metadata.PackageNotFoundError:
        return _UNKNOWN


#: The version at import time (what reports and calibration files record).
__version__ = software_version()
