"""The shipped mission files as package data: what the package lists, ``fcs-mission examples``, and
an installed wheel that finds them through ``importlib.resources`` away from the checkout."""

from __future__ import annotations

import os
import shutil
import subprocess
import sys
import tomllib
import zipfile
from pathlib import Path

import pytest

from fcs_companion import shipped
from fcs_companion.errors import MissionError
from fcs_companion.mission import cli, load_mission
from sitl_harness.experiments import definition

ROOT = Path(__file__).resolve().parents[2]
CHECKOUT_MISSIONS = ROOT / "mission_files"


def _pyproject() -> dict:
    with (ROOT / "pyproject.toml").open("rb") as f:
        return tomllib.load(f)


def test_every_python_package_is_listed_for_the_build() -> None:
    """The package list is explicit (for the mapping of mission_files/): a new subpackage must join it."""
    listed = set(_pyproject()["tool"]["setuptools"]["packages"])
    found = {".".join(p.parent.relative_to(ROOT).parts) for top in ("fcs_companion", "sitl_harness")
             for p in (ROOT / top).rglob("__init__.py") if "__pycache__" not in p.parts}
    assert found | {shipped.SHIPPED_PACKAGE} == listed


def test_every_file_in_mission_files_is_shipped() -> None:
    in_checkout = {p.relative_to(CHECKOUT_MISSIONS) for p in CHECKOUT_MISSIONS.rglob("*")
                   if p.is_file() and p.name != "__init__.py" and "__pycache__" not in p.parts}
    assert in_checkout, "no mission files in the checkout"
    assert set(shipped.shipped_files()) == in_checkout
    assert {"example.yaml", "mission.schema.json", "experiments/exp1.yaml"} <= {
        f.as_posix() for f in shipped.shipped_files()}


def test_experiments_are_found_in_the_shipped_files() -> None:
    assert shipped.experiments_dir() == definition.EXPERIMENTS_DIR
    assert definition.find_definition("exp4") == shipped.shipped_dir() / "experiments" / "exp4.yaml"
    with pytest.raises(MissionError, match=r"no such experiment; experiments: ablation, exp1, exp2"):
        definition.find_definition("exp9")


def test_examples_copies_every_shipped_file_and_the_copies_work(tmp_path: Path,
                                                                capsys: pytest.CaptureFixture[str]) -> None:
    out = tmp_path / "missions"
    assert cli.main(["examples", "--out", str(out)]) == 0
    assert f"{out}: copied {len(shipped.shipped_files())} files" in capsys.readouterr().out
    for f in shipped.shipped_files():
        assert (out / f).read_bytes() == (shipped.shipped_dir() / f).read_bytes()
    assert load_mission(out / "example.yaml").name == "example"
    # A copied definition still finds its missions beside it (mission_dir is relative to the file).
    copy = out / "experiments" / "exp4.yaml"
    defn = definition.load_experiment(copy)
    cells = definition.expand_cells(defn.quick_version(), copy.parent / defn.mission_dir)
    assert cells and all(c.params["mission"] == "exp4_hexagon" for c in cells)


def test_examples_refuses_to_overwrite_unless_forced(tmp_path: Path,
                                                     capsys: pytest.CaptureFixture[str]) -> None:
    out = tmp_path / "m"
    out.mkdir()
    (out / "example.yaml").write_text("mine\n")
    assert cli.main(["examples", "--out", str(out)]) == 1
    err = capsys.readouterr().err
    assert err.strip() == f"{out}: example.yaml already there; nothing copied (--force overwrites)"
    assert (out / "example.yaml").read_text() == "mine\n" and not (out / "exp1_sine.yaml").exists()
    assert cli.main(["examples", "--out", str(out), "--force"]) == 0
    assert load_mission(out / "example.yaml").name == "example"


def test_examples_into_a_path_that_is_a_file_is_one_line(tmp_path: Path,
                                                         capsys: pytest.CaptureFixture[str]) -> None:
    blocker = tmp_path / "file"
    blocker.write_text("")
    assert cli.main(["examples", "--out", str(blocker / "sub")]) == 1
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and err[0].startswith(f"{blocker / 'sub'}: cannot copy the shipped files: ")


def test_examples_lists_the_shipped_files(capsys: pytest.CaptureFixture[str]) -> None:
    assert cli.main(["examples"]) == 0
    out = capsys.readouterr().out.splitlines()
    assert f"({shipped.shipped_dir()}):" in out[0]
    assert [ln.strip() for ln in out[1:-1]] == [f.as_posix() for f in shipped.shipped_files()]


# -- an installed wheel -----------------------------------------------------------------------------

_PROBE = """
import sys
from pathlib import Path
site = Path(sys.argv[1]).resolve()
import fcs_companion
from fcs_companion import shipped
from fcs_companion.mission import load_mission
from sitl_harness.experiments import definition
assert Path(fcs_companion.__file__).resolve().is_relative_to(site), fcs_companion.__file__
root = shipped.shipped_dir().resolve()
assert root == site / "fcs_companion" / "mission_files", root
assert definition.find_definition("exp1").resolve() == root / "experiments" / "exp1.yaml"
assert load_mission(root / "example.yaml").name == "example"
print(len(shipped.shipped_files()))
"""


def _copy_checkout(dst: Path) -> None:
    """The sources a build reads, without the developer's venv, caches and old build output."""
    skip = shutil.ignore_patterns(".git", ".venv", "build", "dist", "runs", "out", "*.egg-info",
                                  "__pycache__", ".*_cache", ".hypothesis")
    shutil.copytree(ROOT, dst, ignore=skip)


@pytest.mark.slow
@pytest.mark.timeout(300)
def test_an_installed_wheel_finds_its_mission_files_away_from_the_checkout(tmp_path: Path) -> None:
    src, dist, site, elsewhere = (tmp_path / d for d in ("src", "dist", "site", "elsewhere"))
    _copy_checkout(src)
    pip = [sys.executable, "-m", "pip", "--disable-pip-version-check", "-q"]
    subprocess.run([*pip, "wheel", "--no-deps", "-w", str(dist), str(src)], check=True, capture_output=True,
                   timeout=240)
    (wheel,) = dist.glob("fcs_companion-*.whl")
    names = set(zipfile.ZipFile(wheel).namelist())
    assert {f"fcs_companion/mission_files/{f.as_posix()}" for f in shipped.shipped_files()} <= names
    subprocess.run([*pip, "install", "--no-deps", "--target", str(site), str(wheel)], check=True,
                   capture_output=True, timeout=120)
    shutil.rmtree(src)  # nothing of the build's source tree is left to find
    elsewhere.mkdir()
    env = {**os.environ, "PYTHONPATH": str(site)}
    r = subprocess.run([sys.executable, "-c", _PROBE, str(site)], cwd=elsewhere, env=env, capture_output=True,
                       text=True, timeout=60)
    assert r.returncode == 0, r.stderr
    assert int(r.stdout) == len(shipped.shipped_files())
    r = subprocess.run([sys.executable, "-m", "sitl_harness.cli", "experiment", "--help"], cwd=elsewhere,
                       env=env, capture_output=True, text=True, timeout=60)
    assert r.returncode == 0, r.stderr
    assert "experiment name (ablation, exp1, exp2, exp3, exp4, exp5)" in " ".join(r.stdout.split())
