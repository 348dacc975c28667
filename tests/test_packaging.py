"""A wheel built from the repo carries the files the library loads (arm.xml), and the arm builds from an
unpacked wheel alone: no checkout, no editable install, no PYTHONPATH into the source tree."""
from __future__ import annotations

import os
import shutil
import subprocess
import sys
import zipfile
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]


@pytest.fixture(scope="module")
def wheel(tmp_path_factory) -> Path:
    """``pip wheel --no-deps --no-build-isolation`` on a copy of the sources (the build leaves the repo clean)."""
    src = tmp_path_factory.mktemp("src")
    for name in ("pyproject.toml", "README.md"):
        shutil.copy(ROOT / name, src / name)
    shutil.copytree(ROOT / "pushavoid_trl", src / "pushavoid_trl", ignore=shutil.ignore_patterns("__pycache__"))
    out = tmp_path_factory.mktemp("wheel")
    proc = subprocess.run([sys.executable, "-m", "pip", "wheel", "--no-deps", "--no-build-isolation", "-q",
                           "-w", str(out), str(src)], capture_output=True, text=True, timeout=300)
    assert proc.returncode == 0, proc.stderr[-3000:]
    (whl,) = out.glob("pushavoid_trl-*.whl")
    return whl


def test_the_wheel_contains_arm_xml_as_package_data(wheel: Path):
    with zipfile.ZipFile(wheel) as z:
        names = set(z.namelist())
        assert "pushavoid_trl/assets/arm.xml" in names
        assert z.read("pushavoid_trl/assets/arm.xml") == (ROOT / "pushavoid_trl" / "assets" / "arm.xml").read_bytes()
    assert "pushavoid_trl/algorithms/__init__.py" in names and "pushavoid_trl/py.typed" in names
    assert not any(n.startswith(("recipes/", "tests/", "assets/")) for n in names)  # library only


def test_the_arm_builds_from_an_unpacked_wheel(wheel: Path, tmp_path: Path):
    site = tmp_path / "site"
    with zipfile.ZipFile(wheel) as z:
        z.extractall(site)
    code = ("import pushavoid_trl.kinematics as k; arm = k.ArmKinematics(); "
            "print(k.ARM_XML); print(arm.ee_pose(arm.lower.unsqueeze(0)).shape)")
    env = {**os.environ, "PYTHONPATH": str(site), "MUJOCO_GL": "egl"}
    proc = subprocess.run([sys.executable, "-c", code], cwd=tmp_path, env=env, capture_output=True, text=True,
                          timeout=120)
    assert proc.returncode == 0, proc.stderr[-3000:]
    xml_path, shape = proc.stdout.split()[:1] + [proc.stdout.strip().splitlines()[-1]]
    assert Path(xml_path).resolve() == (site / "pushavoid_trl" / "assets" / "arm.xml").resolve()
    assert "4, 4" in shape
