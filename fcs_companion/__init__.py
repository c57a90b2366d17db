"""fcs-companion: a MAVLink companion-computer flight stack for large non-uniform swarms.

The formation control module (FCM) of Hu, He and Wei (2025) lives in
:mod:`fcs_companion.core`; mission files in :mod:`fcs_companion.mission`.
"""

from importlib.metadata import PackageNotFoundError, version

try:
    __version__ = version("fcs-companion")
except PackageNotFoundError:  # running from a source tree that is not installed
    __version__ = "0.0.0+unknown"

__all__ = ["__version__"]
