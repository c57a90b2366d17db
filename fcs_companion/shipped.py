"""The mission files, experiment definitions and mission JSON Schema shipped with the package.

They are package data of ``fcs_companion.mission_files`` (the repository's
``mission_files/`` directory, mapped into the package when it is built), found
through ``importlib.resources``: the same code finds them in a checkout with an
editable install and in an installed wheel. ``fcs-mission examples`` lists them
and ``fcs-mission examples --out DIR`` copies them out for editing
(:func:`copy_shipped`); the copies keep the layout, so a copied experiment
definition still finds its missions beside it.
"""

from __future__ import annotations

import importlib.resources
import shutil
from pathlib import Path

from fcs_companion.errors import MissionError

__all__ = ["SHIPPED_PACKAGE", "copy_shipped", "experiments_dir", "shipped_dir", "shipped_files"]

SHIPPED_PACKAGE = "fcs_companion.mission_files"
_PATTERNS = ("*.yaml", "*.json", "experiments/*.yaml")


def shipped_dir() -> Path:
    """The directory holding the shipped files, as ``importlib.resources`` finds it.

    Raises:
        MissionError: the package is installed where its files are not plain files (a zip), which
            the mission loader cannot read.
    """
    root = importlib.resources.files(SHIPPED_PACKAGE)
    # The loaders and the experiment runner read plain files (and name them in messages); pip
    # installs a wheel unzipped, so this holds for every ordinary install.
    if not isinstance(root, Path) or not root.is_dir():
        raise MissionError([f"{SHIPPED_PACKAGE}: the shipped mission files are not a directory on disk "
                            f"({root}); install the package with pip"])
    return root


def experiments_dir() -> Path:
    """Where ``fcs-sitl experiment NAME`` finds ``NAME.yaml``."""
    return shipped_dir() / "experiments"


def shipped_files() -> list[Path]:
    """Every shipped file, relative to :func:`shipped_dir`, sorted (missions, schema, experiments)."""
    root = shipped_dir()
    return sorted(p.relative_to(root) for pattern in _PATTERNS for p in root.glob(pattern) if p.is_file())


def copy_shipped(out: str | Path, *, overwrite: bool = False) -> list[Path]:
    """Copy every shipped file into ``out`` (created if missing), keeping the layout.

    Returns the written paths. Raises :class:`MissionError` if any of the files is already there
    (nothing is written then) unless ``overwrite``, and for a directory that cannot be written.
    """
    root, dest = shipped_dir(), Path(out)
    files = shipped_files()
    if not overwrite:
        clash = [f.as_posix() for f in files if (dest / f).exists()]
        if clash:
            shown = ", ".join(clash[:3]) + (f" and {len(clash) - 3} more" if len(clash) > 3 else "")
            raise MissionError([f"{dest}: {shown} already there; nothing copied (--force overwrites)"])
    written = []
    try:
        for f in files:
            target = dest / f
            target.parent.mkdir(parents=True, exist_ok=True)
            shutil.copyfile(root / f, target)
            written.append(target)
    except OSError as exc:
        raise MissionError([f"{dest}: cannot copy the shipped files: {exc}"]) from None
    return written
