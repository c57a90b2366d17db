"""Progress bars for long jobs (on stderr, so tables on stdout stay clean)."""

from __future__ import annotations

import sys
from typing import Any

from tqdm import tqdm

__all__ = ["progress_bar"]


def progress_bar(total: float, unit: str, desc: str, **kwargs: Any) -> tqdm:
    """A tqdm bar with an ETA; silent when stderr is not a terminal unless forced by ``disable=False``."""
    kwargs.setdefault("disable", None)  # None: off when not a tty (CI logs stay readable)
    return tqdm(total=total, unit=unit, desc=desc, file=sys.stderr, dynamic_ncols=True,
                bar_format="{l_bar}{bar}| {n:.0f}/{total:.0f} {unit} [{elapsed}<{remaining}]", **kwargs)
