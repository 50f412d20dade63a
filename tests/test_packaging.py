"""The built wheel holds one import package, rgdagger, with the stage subpackages."""

from __future__ import annotations

import os
import subprocess
import sys
import zipfile
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]


@pytest.fixture(scope="module")
def wheel(tmp_path_factory) -> Path:
    out = tmp_path_factory.mktemp("wheel")
    proc = subprocess.run(
        [
            sys.executable,
            "-m",
            "build",
            "--wheel",
            "--no-isolation",
            "--outdir",
            str(out),
            str(ROOT),
        ],
        capture_output=True,
        text=True,
    )
    assert proc.returncode == 0, proc.stdout[-2000:] + proc.stderr[-2000:]
    (whl,) = out.glob("rgdagger-*.whl")
    return whl


def test_wheel_has_only_the_rgdagger_namespace(wheel):
    names = zipfile.ZipFile(wheel).namelist()
    tops = {n.split("/")[0] for n in names if not n.startswith("rgdagger-")}
    assert tops == {"rgdagger"}
    for stage in ("collect", "datasets", "train", "evaluate"):
        assert f"rgdagger/{stage}/__init__.py" in names


def test_wheel_imports_without_the_source_tree(wheel, tmp_path):
    site = tmp_path / "site"
    zipfile.ZipFile(wheel).extractall(site)
    code = (
        "import rgdagger, rgdagger.collect, rgdagger.datasets, rgdagger.train, "
        "rgdagger.evaluate, rgdagger.config\n"
        "print(rgdagger.__file__)\n"
        "import importlib.util as u\n"
        "print([n for n in ('collect', 'datasets', 'train', 'evaluate') if u.find_spec(n)])\n"
    )
    env = {**os.environ, "PYTHONPATH": str(site)}
    proc = subprocess.run(
        [sys.executable, "-c", code], cwd=tmp_path, env=env, capture_output=True, text=True
    )
    assert proc.returncode == 0, proc.stderr
    first, second = proc.stdout.splitlines()
    assert first.startswith(str(site))
    assert second == "[]"
