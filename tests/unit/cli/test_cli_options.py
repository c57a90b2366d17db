"""The three command lines check their options before any work: bad values are usage errors (exit 2,
a message naming the option, no traceback); -o/--out, --json -, --version, -v after a subcommand,
defaults in every help, help written for users."""

from __future__ import annotations

import argparse
import json
import subprocess
import sys
import time
from collections.abc import Iterator
from pathlib import Path

import pytest

from fcs_companion import __version__
from fcs_companion.mavlink.cli import build_parser as companion_parser
from fcs_companion.mission import cli as mission_cli
from sitl_harness.cli import build_parser as sitl_parser
from sitl_harness.cli import main as sitl_main

ROOT = Path(__file__).resolve().parents[3]
EXAMPLE = ROOT / "mission_files" / "example.yaml"
MODULES = {"fcs-sitl": "sitl_harness.cli", "fcs-mission": "fcs_companion.mission.cli",
           "fcs-companion": "fcs_companion.mavlink.cli"}


def _usage_error(argv: list[str], capsys: pytest.CaptureFixture[str]) -> str:
    """Run ``fcs-sitl argv`` and return stderr, asserting it is a usage error and nothing ran."""
    t0 = time.monotonic()
    with pytest.raises(SystemExit) as info:
        sitl_main(argv)
    assert info.value.code == 2
    assert time.monotonic() - t0 < 5.0  # refused at parse time, not after a simulation
    out, err = capsys.readouterr()
    assert out == "" and "Traceback" not in err
    return err


@pytest.mark.parametrize(("argv", "message"), [
    (["--reps", "0"], "argument --reps: 0 is not a whole number >= 1"),
    (["--reps", "two"], "argument --reps: 'two' is not a whole number"),
    (["--seed", "-1"], "argument --seed: -1 is not a valid seed"),
    (["--seed", "1.5"], "argument --seed: '1.5' is not a whole number"),
    (["--duration", "-5"], "argument --duration: -5 is not a positive number"),
    (["--duration", "0"], "argument --duration: 0 is not a positive number"),
    (["--duration", "nan"], "argument --duration: nan is not a positive number"),
    (["--duration", "inf"], "argument --duration: inf is not a positive number"),
    (["--n", "20000"], "argument --n: 20000 is not in 1..10000"),
    (["--n", "0"], "argument --n: 0 is not in 1..10000"),
])
def test_batch_refuses_bad_values_before_running(argv: list[str], message: str,
                                                 capsys: pytest.CaptureFixture[str]) -> None:
    err = _usage_error(["batch", str(EXAMPLE), *argv], capsys)
    assert message in err
    assert "usage: fcs-sitl batch" in err


def test_out_pointing_at_a_file_is_refused_before_the_run(tmp_path: Path,
                                                          capsys: pytest.CaptureFixture[str]) -> None:
    existing = tmp_path / "results.txt"
    existing.write_text("keep me")
    for cmd in (["batch", str(EXAMPLE)], ["swarm", str(EXAMPLE)], ["experiment", "exp1"]):
        for flag in ("--out", "-o"):
            err = _usage_error([*cmd, flag, str(existing)], capsys)
            assert f"{existing} is an existing file, not a directory" in err
    inside = tmp_path / "results.txt" / "run"
    err = _usage_error(["batch", str(EXAMPLE), "--out", str(inside)], capsys)
    assert "is a file, not a directory" in err
    assert existing.read_text() == "keep me"


def test_json_pointing_at_a_directory_is_refused(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    err = _usage_error(["batch", str(EXAMPLE), "--json", str(tmp_path)], capsys)
    assert f"argument --json: {tmp_path} is a directory, not a file" in err


@pytest.mark.parametrize(("argv", "message"), [
    (["swarm", str(EXAMPLE), "--loss", "2"], "argument --loss: 2 is not in 0..1"),
    (["swarm", str(EXAMPLE), "--speed", "0"], "argument --speed: 0 is not a positive number"),
    (["swarm", str(EXAMPLE), "--latency", "-1"], "argument --latency: -1 is not a number >= 0"),
    (["experiment", "exp1", "--reps", "0"], "argument --reps: 0 is not a whole number >= 1"),
    (["experiment", "exp1", "--workers", "0"], "argument --workers: 0 is not a whole number >= 1"),
    (["bench", "--sizes", "100,x"], "argument --sizes: 'x' is not a whole number"),
    (["bench-daemon", "--duration", "nan"], "argument --duration: nan is not a positive number"),
    (["vehicles", "--count", "0"], "argument --count: 0 is not in 1..250"),
    (["vehicles", "--base-port", "70000"], "argument --base-port: 70000 is not in 0..65535"),
    (["vehicles", "--serial0-port", "-1"], "argument --serial0-port: -1 is not in 0..65535"),
])
def test_other_subcommands_refuse_bad_values(argv: list[str], message: str,
                                             capsys: pytest.CaptureFixture[str]) -> None:
    assert message in _usage_error(argv, capsys)


def test_bad_values_from_a_shell_give_no_traceback(tmp_path: Path) -> None:
    cases = [
        ["sitl_harness.cli", "batch", str(EXAMPLE), "--reps", "0"],
        ["sitl_harness.cli", "batch", str(EXAMPLE), "--seed", "-1"],
        ["fcs_companion.mission.cli", "show", str(EXAMPLE), "--n", "20000"],
        ["fcs_companion.mavlink.cli", "--mission", str(EXAMPLE), "--sysid", "1",
         "--autopilot", "tcpin:5760", "--swarm", "udpout:127.0.0.1:14560"],
    ]
    for module, *argv in cases:
        r = subprocess.run([sys.executable, "-m", module, *argv], capture_output=True, text=True, timeout=60)
        assert r.returncode == 2, (argv, r.stderr)
        assert "error: argument" in r.stderr and "Traceback" not in r.stderr, r.stderr


def test_json_dash_writes_the_json_to_stdout_and_the_table_to_stderr(
        capsys: pytest.CaptureFixture[str]) -> None:
    assert sitl_main(["batch", str(EXAMPLE), "--n", "4", "--duration", "30", "--json", "-"]) == 0
    out, err = capsys.readouterr()
    data = json.loads(out)
    assert data["settings"]["n_vehicles"] == 4 and "AMD" in data["metrics"]
    assert "AMD" in err and "average minimum distance" in err


@pytest.mark.parametrize("prog", sorted(MODULES))
def test_every_cli_prints_its_version(prog: str) -> None:
    r = subprocess.run([sys.executable, "-m", MODULES[prog], "--version"], capture_output=True, text=True,
                       timeout=60)
    assert r.returncode == 0 and r.stdout.strip() == f"{prog} {__version__}"


def test_verbose_works_before_and_after_the_subcommand() -> None:
    p = sitl_parser()
    assert p.parse_args(["batch", "m.yaml"]).verbose is False
    assert p.parse_args(["-v", "batch", "m.yaml"]).verbose is True
    assert p.parse_args(["batch", "m.yaml", "-v"]).verbose is True
    assert p.parse_args(["vehicles", "--verbose"]).verbose is True


def test_fcs_mission_takes_out_and_the_older_output(tmp_path: Path,
                                                    capsys: pytest.CaptureFixture[str]) -> None:
    for flag in ("-o", "--out", "--output"):
        target = tmp_path / f"schema{flag}.json"
        assert mission_cli.main(["schema", flag, str(target)]) == 0
        assert json.loads(target.read_text())["title"] == "Mission"
    assert mission_cli.main(["schema", "-o", "-"]) == 0
    assert json.loads(capsys.readouterr().out)["title"] == "Mission"
    helps = mission_cli._parser()._subparsers._group_actions[0].choices  # type: ignore[union-attr]
    for name in ("plot", "export-plan", "schema"):
        text = helps[name].format_help()
        assert "-o" in text and "--out" in text and "--output" not in text
    assert mission_cli.main(["plot", str(EXAMPLE), "-o", str(tmp_path)]) == 2
    assert "is a directory, not a file" in capsys.readouterr().err


def _parsers() -> Iterator[tuple[str, argparse.ArgumentParser]]:
    for name, top in (("fcs-sitl", sitl_parser()), ("fcs-mission", mission_cli._parser()),
                      ("fcs-companion", companion_parser())):
        yield name, top
        for action in top._actions:
            if isinstance(action, argparse._SubParsersAction):
                for sub_name, sub in action.choices.items():
                    yield f"{name} {sub_name}", sub


def test_every_option_with_a_value_shows_its_default_in_the_help() -> None:
    checked = 0
    for name, parser in _parsers():
        formatter = parser._get_formatter()
        required = {a for g in parser._mutually_exclusive_groups if g.required for a in g._group_actions}
        for action in parser._actions:
            if not action.option_strings or action.nargs == 0 or action.help == argparse.SUPPRESS:
                continue
            if action.required or action in required:
                continue
            text = formatter._get_help_string(action) or ""  # type: ignore[attr-defined]
            assert "default" in text, f"{name} {action.option_strings[0]}: {text!r}"
            checked += 1
    assert checked > 40


def test_help_speaks_to_users() -> None:
    for name, parser in _parsers():
        text = parser.format_help()
        for jargon in ("thin:", "issue", "ALGORITHM.md", "/work/shared", "``", "(default: None)"):
            assert jargon not in text, f"{name} --help contains {jargon!r}"


def test_n_that_breaks_the_mission_is_one_line_per_problem(tmp_path: Path,
                                                           capsys: pytest.CaptureFixture[str]) -> None:
    import yaml

    data = yaml.safe_load(EXAMPLE.read_text())
    data["events"] = [{"name": "slow_7", "at_s": 10, "select": {"sysids": [7]}, "set": {"vmax_mps": 5}}]
    path = tmp_path / "with_event.yaml"
    path.write_text(yaml.safe_dump(data))
    assert mission_cli.main(["show", str(path), "--n", "5"]) == 1
    err = capsys.readouterr().err
    assert err.splitlines()[0].startswith("--n 5: ")
    assert "sysid 7 is in no formation" in err
    assert "validation error" not in err and "pydantic" not in err and "Value error" not in err
