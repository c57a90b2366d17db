"""Shared by every test: the safety invariants of every emulated vehicle a test flies (docs/sitl.md).

Each :class:`~sitl_harness.emulator.vehicle.EmulatedVehicle` judges what its companion sends as it
arrives (:mod:`sitl_harness.emulator.invariants`). This file gathers those verdicts and fails the
test, at the end of its teardown, that broke one: the vehicles of this process through the module's
sink, and those of the ``fcs-sitl vehicles`` / ``fcs-sitl swarm`` processes the test started through
the reports they write, when they exit, to the folder named by ``FCS_SITL_INVARIANTS_DIR``. A test
whose sender breaks the rules on purpose (the checker's own probes) carries the ``breaks_invariants``
marker and judges the violations itself.
"""

from __future__ import annotations

import os
import shutil
import tempfile
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import pytest

from sitl_harness.emulator import invariants

_STATE: dict[str, Any] = {}


def pytest_configure(config: pytest.Config) -> None:
    folder = Path(tempfile.mkdtemp(prefix="fcs-invariants-"))
    os.environ[invariants.REPORT_DIR_ENV] = str(folder)  # inherited by every process a test starts
    _STATE["folder"] = folder
    _STATE["sink"] = invariants.start_sink()


def pytest_unconfigure(config: pytest.Config) -> None:
    folder = _STATE.pop("folder", None)
    if folder is not None:
        shutil.rmtree(folder, ignore_errors=True)


def _broken() -> list[str]:
    """Every violation since the last call, in this process and in the reports of exited processes."""
    sink: list[invariants.Violation] = _STATE["sink"]
    lines = [str(v) for v in sink]
    sink.clear()
    for report in invariants.read_reports(_STATE["folder"]):
        lines += [f"sysid {v['sysid']} t={v['time_s']:.3f} s {v['rule']}: {v['detail']} (another process)"
                  for v in report["first"]]
        if report.get("checker_errors"):
            lines.append(f"{report['checker_errors']} messages the checker failed on (another process)")
    return lines


@pytest.hookimpl(wrapper=True)
def pytest_runtest_teardown(item: pytest.Item, nextitem: pytest.Item | None) -> Iterator[None]:
    result = yield  # every fixture torn down first: processes stopped, their reports written
    broken = _broken()
    if broken and item.get_closest_marker("breaks_invariants") is None:
        shown = "\n  ".join(broken[:20])
        pytest.fail(f"safety invariants broken {len(broken)} times (docs/sitl.md, 'Safety invariants'):"
                    f"\n  {shown}", pytrace=False)
    return result
