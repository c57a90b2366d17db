"""PX4's bin folder stand-in: the command links PX4's start-up scripts call, and the binary linked, never
copied (a copy is written, and a child forked meanwhile by another thread keeps it busy for exec)."""

from __future__ import annotations

import subprocess
from pathlib import Path

from sitl_harness.autopilots.instances import px4_bin_dir


def _build(tmp: Path) -> Path:
    bindir = tmp / "build" / "bin"
    bindir.mkdir(parents=True)
    px4 = bindir / "px4"
    px4.write_text('#!/bin/sh\necho "$(basename "$0") $*"\n')
    px4.chmod(0o755)
    (bindir / "px4-alias.sh").write_text("#!/bin/sh\nalias param='px4-param --instance $px4_instance'\n"
                                         "alias commander='px4-commander --instance $px4_instance'\n")
    return px4


def test_the_binary_is_linked_and_the_commands_reach_it(tmp_path: Path) -> None:
    px4 = _build(tmp_path)
    into = px4_bin_dir(px4, tmp_path / "px4-bin")
    assert (into / "px4").is_symlink() and (into / "px4").resolve() == px4.resolve()
    for command in ("px4-param", "px4-commander"):
        out = subprocess.run([str(into / command), "--instance", "1"], capture_output=True, text=True,
                             check=True)
        assert out.stdout.strip() == f"{command} --instance 1"
    assert (into / "px4-alias.sh").read_text() == (px4.parent / "px4-alias.sh").read_text()
    assert px4_bin_dir(px4, into) == into  # made once: a second instance reuses it untouched



def test_px4_starts_from_a_relative_working_folder(tmp_path: Path, monkeypatch) -> None:
    """``fcs-sitl autopilots -o docs/x``: the instance's folder is relative to the caller, and PX4 runs
    in it, so its binary and etc/ must be named by absolute paths."""
    from sitl_harness.autopilots.instances import start_px4

    px4 = _build(tmp_path)
    etc = tmp_path / "build" / "etc"
    etc.mkdir()
    monkeypatch.chdir(tmp_path)
    inst = start_px4(px4, Path("build/etc"), Path("flights/px4-1"), 1, (0.0, 0.0))
    assert inst.proc.wait(10.0) == 0
    out = (tmp_path / "flights" / "px4-1" / "console.log").read_text().split()
    assert out[0] == "px4" and Path(out[-1]) == etc.resolve()
