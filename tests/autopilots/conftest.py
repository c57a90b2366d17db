"""Conformance targets: the emulated personalities and, when available, the real autopilots.

Every test of the battery takes the module-scoped ``target`` fixture, parametrised over

- ``emulated-px4`` and ``emulated-ardupilot``: a ``fcs-sitl vehicles`` process with one vehicle of
  that personality (PX4's ports: UDP to the client; ArduPilot's: serial0 on TCP), always run;
- ``px4-sih`` and ``arducopter-sitl``: the real PX4 SIH and ArduCopter SITL binaries, found at
  ``$PX4_SITL`` / ``$ARDUCOPTER_SITL`` or in ``../shared/autopilots/`` beside the project, each run in
  its own temporary working directory; skipped, with the reason, when not found. They carry the
  ``autopilot`` marker (``pytest -m autopilot tests/autopilots`` runs only them).

``PX4_SITL`` is the PX4 build's folder holding ``bin/px4`` and ``etc/`` (or the ``px4`` binary itself,
with ``etc`` beside its ``bin``); ``ARDUCOPTER_SITL`` is the ``arducopter`` binary (a ``copter.parm``
beside it is used as the defaults when present). One instance serves every test of the module and is
killed at the end whatever happens. ArduCopter's EKF needs about 40 s after boot, so when the real
ArduCopter is among the selected tests its instance is started as soon as the module starts, and
boots while the other targets are tested.
"""

from __future__ import annotations

from collections.abc import Callable, Iterator
from typing import Any

import pytest
from autopilot_targets import REAL_IDS, TARGET_IDS, Target, emulated, real_arducopter, real_px4

MEASURED: list[tuple[str, str]] = []
"""(test id, what was measured) of this run, printed at the end."""


@pytest.fixture
def measured(request: pytest.FixtureRequest) -> Callable[[str], None]:
    """Records a measurement of the running test (shown in the summary, and in junit properties)."""

    def note(text: str) -> None:
        MEASURED.append((request.node.name, text))
        request.node.user_properties.append(("measured", text))

    return note


def pytest_terminal_summary(terminalreporter: Any) -> None:
    if MEASURED:
        terminalreporter.section("conformance measurements")
        for name, text in MEASURED:
            terminalreporter.write_line(f"{name}: {text}")


@pytest.fixture(scope="module")
def _early_arducopter(request: pytest.FixtureRequest, tmp_path_factory: pytest.TempPathFactory,
                      ) -> Iterator[dict[str, Target | BaseException]]:
    """The real ArduCopter instance started when the module starts, if any selected test wants it."""
    started: dict[str, Target | BaseException] = {}
    wanted = any(getattr(item, "callspec", None) is not None
                 and item.callspec.params.get("target") == "arducopter-sitl"  # type: ignore[attr-defined]
                 and item.module is request.module for item in request.session.items)
    if wanted:
        try:
            started["arducopter-sitl"] = real_arducopter(tmp_path_factory.mktemp("arducopter"))
        except (AssertionError, pytest.skip.Exception, pytest.fail.Exception) as exc:
            started["arducopter-sitl"] = exc
    try:
        yield started
    finally:
        for value in started.values():
            if isinstance(value, Target):
                value.stop()


@pytest.fixture(scope="module", params=[
    pytest.param(name, marks=[pytest.mark.autopilot] if name in REAL_IDS else []) for name in TARGET_IDS])
def target(request: pytest.FixtureRequest, tmp_path_factory: pytest.TempPathFactory,
           _early_arducopter: dict[str, Target | BaseException]) -> Iterator[Target]:
    name = request.param
    if name == "arducopter-sitl":
        early = _early_arducopter.get(name)
        if early is None:
            early = real_arducopter(tmp_path_factory.mktemp("arducopter"))
            _early_arducopter[name] = early
        if isinstance(early, BaseException):
            raise early
        yield early  # stopped by _early_arducopter
        return
    if name == "px4-sih":
        t = real_px4(tmp_path_factory.mktemp("px4"))
    else:
        t = emulated(name.removeprefix("emulated-"))
    try:
        yield t
    finally:
        t.stop()
