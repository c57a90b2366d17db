"""``fcs-sitl experiment`` on the command line: messages for bad input, a run, the command it records."""

from __future__ import annotations

import json
from collections.abc import Callable
from pathlib import Path

import pytest

from sitl_harness.experiments.cli import main


def test_cli_main(tiny: Callable[..., Path], tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    assert main(["exp9"]) == 1
    assert "no such experiment" in capsys.readouterr().err
    bad = tmp_path / "bad.yaml"
    bad.write_text("name: x\nmissions: [a.yaml]\nrepz: 1\n")
    assert main([str(bad)]) == 1
    assert "bad.yaml:3: repz: unknown field" in capsys.readouterr().err
    src = tiny()
    src.write_text(src.read_text().replace("n: [3, 4]", "n: [3]"))
    assert main([str(src), "--reps", "1", "--workers", "1", "--out", str(tmp_path / "o")]) == 0
    stdout = capsys.readouterr().out
    assert "exp1_straight  3" in stdout and "1 runs computed, 0 already on disk" in stdout
    results = json.loads((tmp_path / "o" / "results.json").read_text())
    assert results["settings"]["command"] == f"fcs-sitl experiment {src} --reps 1"
