"""A normal install: the wheel holds every module and asset, and the installed commands work from any folder."""

import json
import os
import subprocess
import sys
import zipfile
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parent.parent


@pytest.fixture(scope="module")
def wheel(tmp_path_factory):
    out = tmp_path_factory.mktemp("wheel")
    # Built from a copy: a build writes build/ and *.egg-info beside the sources.
    src = out / "src"
    subprocess.run(["git", "clone", "-q", "--no-hardlinks", str(ROOT), str(src)], check=True)
    for path in ("tnctl", "assets", "pyproject.toml"):  # the working tree as it is, committed or not
        subprocess.run(["rm", "-rf", str(src / path)], check=True)
        subprocess.run(["cp", "-r", str(ROOT / path), str(src / path)], check=True)
    cmd = [sys.executable, "-m", "pip", "wheel", "--no-deps", "--no-build-isolation", "-q", "-w", str(out), str(src)]
    subprocess.run(cmd, check=True, capture_output=True)
    return next(out.glob("tnctl-*.whl"))


@pytest.mark.slow
def test_the_wheel_holds_every_module_and_asset(wheel):
    names = set(zipfile.ZipFile(wheel).namelist())
    modules = {str(p.relative_to(ROOT)) for p in (ROOT / "tnctl").rglob("*.py")}
    assets = {"tnctl/sim/assets/" + str(p.relative_to(ROOT / "assets")) for p in (ROOT / "assets").rglob("*") if p.is_file()}
    assert modules - names == set() and assets - names == set(), (modules - names, assets - names)
    assert "tnctl/sim/assets/models/tn_nominal/weights.safetensors" in names
    assert "tnctl/sim/assets/params/double_pendulum/changed.xml" in names
    # One top-level package, the project's own name: nothing a user's environment could already hold under another.
    assert {n.split("/")[0] for n in names if not n.startswith("tnctl-")} == {"tnctl"}, sorted(names)[:5]


@pytest.mark.slow
def test_installed_commands_work_from_any_folder(wheel, tmp_path):
    site = tmp_path / "site"
    subprocess.run([sys.executable, "-m", "pip", "install", "-q", "--no-deps", "--target", str(site), str(wheel)], check=True)
    elsewhere = tmp_path / "elsewhere"
    elsewhere.mkdir()
    env = {**os.environ, "PYTHONPATH": str(site)}  # the installed copy, not this source tree

    def tnctl(*argv):
        return subprocess.run([sys.executable, "-m", "tnctl", *argv], cwd=elsewhere, env=env, capture_output=True, text=True)

    where = subprocess.run([sys.executable, "-c", "import tnctl.sim; print(tnctl.sim.__file__, tnctl.__file__)"], cwd=elsewhere, env=env,
                           capture_output=True, text=True).stdout  # fmt: skip
    assert where.count(str(site)) == 2, where
    r = tnctl("params", "show", "--params", "changed", "--json")
    assert r.returncode == 0, r.stderr
    assert json.loads(r.stdout)["link2"]["mass"] == pytest.approx(0.3)
    r = tnctl("control", "--duration", "1.5", "--json", "c.json")  # the shipped Tustin-Net, from the installed package data
    assert r.returncode == 0, r.stderr
    assert json.loads((elsewhere / "c.json").read_text())["model"]["path"].startswith(str(site))
