"""``fcs-sitl vehicles``: the parser, bad settings, and a short run on loopback."""

from __future__ import annotations

import socket

import pytest

from fcs_companion.geodesy import LocalFrame
from sitl_harness.emulator.cli import run_vehicles


def test_cli_registers_vehicles_subcommand() -> None:
    from sitl_harness.cli import build_parser

    args = build_parser().parse_args(["vehicles", "--count", "3", "--personality", "ardupilot",
                                      "--home", "47.0,8.0,400", "--disturbance", "0.05"])
    assert args.count == 3 and args.home == LocalFrame(47.0, 8.0, 400.0) and callable(args.func)
    assert args.response == "plant"
    assert build_parser().parse_args(["vehicles", "--response", "autopilot"]).response == "autopilot"
    with pytest.raises(SystemExit):
        build_parser().parse_args(["vehicles", "--home", "nonsense"])
    with pytest.raises(SystemExit):
        build_parser().parse_args(["vehicles", "--response", "kinder"])


def test_ports_that_do_not_fit_are_a_clear_error(capsys: pytest.CaptureFixture[str]) -> None:
    from sitl_harness.cli import build_parser

    args = build_parser().parse_args(["vehicles", "--count", "3", "--base-port", "65534", "--gcs-port", "0"])
    assert run_vehicles(args) == 2
    err = capsys.readouterr().err
    assert err.startswith("fcs-sitl vehicles: ") and "base_port" in err and "Traceback" not in err


def test_a_short_run_prints_the_endpoints_and_sends_telemetry(capsys: pytest.CaptureFixture[str]) -> None:
    from sitl_harness.cli import build_parser

    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as api:
        api.bind(("127.0.0.1", 25960))
        api.settimeout(2.0)
        args = build_parser().parse_args(["vehicles", "--count", "2", "--personality", "ardupilot",
                                          "--base-port", "25960", "--gcs-port", "0", "--duration", "0.3"])
        assert run_vehicles(args) == 0
        assert api.recv(65535)  # vehicle 1's telemetry
    lines = capsys.readouterr().out.splitlines()
    assert lines[0].startswith("vehicle sysid=1 personality=ardupilot api=127.0.0.1:25960 gcs=- local=")
    assert lines[1].startswith("vehicle sysid=2 personality=ardupilot api=127.0.0.1:25961 gcs=- local=")
    assert lines[-1] == "vehicles stopped"
