"""The package as users install it: `pip wheel .`, then the wheel alone in a fresh venv gives
working console scripts, its metadata and licence, and `py.typed`."""

from __future__ import annotations

import subprocess
import sys
import sysconfig
import tomllib
import zipfile
from pathlib import Path

import pytest

import d2sr

ROOT = Path(__file__).resolve().parent.parent


def run(*args: str | Path, cwd: Path | None = None, timeout: float = 300) -> subprocess.CompletedProcess:
    out = subprocess.run([str(a) for a in args], capture_output=True, text=True, timeout=timeout, cwd=cwd)
    assert out.returncode == 0, f"{args}: {out.stdout[-2000:]}{out.stderr[-2000:]}"
    return out


def _setuptools_major() -> int:
    try:
        import setuptools
    except ImportError:
        return 0
    return int(setuptools.__version__.split(".")[0])


@pytest.mark.slow
def test_the_wheel_installs_into_a_fresh_venv_and_runs(tmp_path: Path) -> None:
    # Built from this checkout as `pip wheel .` would; without build isolation (no index needed)
    # where this environment's setuptools can build it (SPDX licence strings: setuptools >= 77).
    isolation = [] if _setuptools_major() < 77 else ["--no-build-isolation"]
    run(sys.executable, "-m", "pip", "wheel", "--no-deps", *isolation, "-q", "-w", tmp_path, ROOT)
    (wheel,) = tmp_path.glob(f"d2sr-{d2sr.__version__}-py3-none-any.whl")
    with zipfile.ZipFile(wheel) as archive:
        names = set(archive.namelist())
        info = f"d2sr-{d2sr.__version__}.dist-info"
        metadata = archive.read(f"{info}/METADATA").decode()
    assert {"d2sr/py.typed", f"{info}/licenses/LICENSE", "d2sr/v1/episode_pb2.pyi"} <= names
    for package in ("d2sr/actor/", "d2sr/learner/", "d2sr/replay/", "d2sr/experiments/", "d2sr/core/"):
        assert any(n.startswith(package) for n in names), package
    assert "Author: The d2sr developers" in metadata and "License-Expression: MIT" in metadata
    assert "Classifier: Typing :: Typed" in metadata

    # A fresh venv with the wheel alone; its dependencies are this environment's (a path entry,
    # whose own .pth files, this checkout's editable install among them, are not processed).
    venv = tmp_path / "venv"
    run(sys.executable, "-m", "venv", venv)
    site = Path(
        run(venv / "bin" / "python", "-c", "import sysconfig; print(sysconfig.get_paths()['purelib'])").stdout.strip()
    )
    (site / "dependencies.pth").write_text(sysconfig.get_paths()["purelib"] + "\n")
    run(venv / "bin" / "python", "-m", "pip", "install", "-q", "--no-deps", wheel)

    where = run(venv / "bin" / "python", "-c", "import d2sr, d2sr.learner.main; print(d2sr.__file__)", cwd=tmp_path)
    assert Path(where.stdout.strip()).is_relative_to(venv)  # the wheel's copy, not this checkout
    assert run(venv / "bin" / "d2sr", "--version", cwd=tmp_path).stdout.strip() == f"d2sr {d2sr.__version__}"
    for script in ("d2sr-actor", "d2sr-learner", "d2sr-replay"):
        assert "usage" in run(venv / "bin" / script, "--help", cwd=tmp_path).stdout.lower()
    assert "Examples" in run(venv / "bin" / "d2sr", "experiment", "--help", cwd=tmp_path).stdout


def test_every_package_is_in_pyproject() -> None:
    """A package (a folder with an __init__.py) missing from pyproject's list is left out of the
    wheel, and an installed d2sr fails on its first import of it."""
    setuptools = tomllib.loads((ROOT / "pyproject.toml").read_text())["tool"]["setuptools"]
    found = set()
    for package, folder in setuptools["package-dir"].items():
        for init in (ROOT / folder).rglob("__init__.py"):
            parts = init.parent.relative_to(ROOT / folder).parts
            found.add(".".join([package, *parts]))
    assert found - set(setuptools["packages"]) == set()
