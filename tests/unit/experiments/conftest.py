"""Shared fixtures of the experiment tests."""

from __future__ import annotations

import textwrap
from collections.abc import Callable
from pathlib import Path

import pytest

MISSIONS = Path(__file__).resolve().parents[3] / "mission_files"


@pytest.fixture
def tiny(tmp_path: Path) -> Callable[..., Path]:
    """Writes a seconds-long experiment on Experiment 1's straight mission (2 sizes x 2 reps, seed 7)
    into ``tmp_path``, with ``extra`` YAML appended; returns its path."""
    def make(extra: str = "", name: str = "tiny.yaml") -> Path:
        text = textwrap.dedent(f"""\
            name: tiny
            mission_dir: {MISSIONS}
            missions: [exp1_straight.yaml]
            axes:
              n: [3, 4]
            set:
              sim.warmup_s: 2
            duration_s: 25
            reps: 2
            seed: 7
            metrics: [AMD, AVIR, collisions, settle_AMD_s]
            figures: [trajectories, time_curves, phase_curves, escape_phases, size]
            trajectory_period_s: 2
            """) + textwrap.dedent(extra)
        p = tmp_path / name
        p.write_text(text, encoding="utf-8")
        return p

    return make
