"""Run records: what every harness command writes with its results so that a run can be
reproduced (the versions of everything that shapes a result) and read by any JSON reader."""

from __future__ import annotations

import json
import platform
import sys
from pathlib import Path
from typing import Any

import numpy as np

from fcs_companion import __version__
from fcs_companion.cli_args import (
    STDOUT,
)

__all__ = ["json_safe", "versions", "write_json"]


def versions() -> dict[str, str]:
    """Versions of everything that shapes a result."""
    import scipy

    return {"fcs_companion": __version__, "python": sys.version.split()[0], "numpy": np.__version__,
            "scipy": scipy.__version__, "platform": platform.platform()}


def json_safe(obj: Any) -> Any:
    """The object with non-finite floats as None, so strict JSON writers and readers take it."""
    if isinstance(obj, float) and not np.isfinite(obj):
        return None
    if isinstance(obj, dict):
        return {k: json_safe(v) for k, v in obj.items()}
    if isinstance(obj, (list, tuple)):
        return [json_safe(v) for v in obj]
    return obj


def write_json(path: Path | str, payload: dict[str, Any]) -> None:
    """Write a result file, or standard output for ``-`` (NaN as null, so any JSON reader takes it)."""
    text = json.dumps(json_safe(payload), indent=2) + "\n"
    if str(path) == STDOUT:
        sys.stdout.write(text)
        sys.stdout.flush()
        return
    target = Path(path)
    target.parent.mkdir(parents=True, exist_ok=True)
    target.write_text(text, encoding="utf-8")



