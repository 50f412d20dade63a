"""Check the dependency arrows: import-linter's contracts in pyproject.toml, over the package as
Python imports it.

import-linter walks a package's folder on disk, but the stages live beside ``rgdagger/`` (the
``package-dir`` map in pyproject.toml puts ``collect/`` at ``rgdagger.collect``, ...). So this
builds a throwaway tree of links in the layout the import system sees, and runs
``lint-imports`` on it. Exit status: lint-imports' own (0: every contract kept).
"""

from __future__ import annotations

import os
import shutil
import subprocess
import sys
import tempfile
import tomllib
from pathlib import Path

ROOT = Path(__file__).resolve().parent.parent


def link_tree(dest: Path, package_dirs: dict[str, str]) -> None:
    """Links under ``dest`` so that every mapped package sits at its dotted path."""
    for name, folder in sorted(package_dirs.items(), key=lambda kv: kv[0].count(".")):
        target = dest.joinpath(*name.split("."))
        if "." not in name:
            target.mkdir(parents=True)
            for item in (ROOT / folder).iterdir():
                if item.name != "__pycache__":
                    (target / item.name).symlink_to(item)
        elif not target.exists():
            target.symlink_to(ROOT / folder)


def main() -> int:
    pyproject = ROOT / "pyproject.toml"
    package_dirs = tomllib.loads(pyproject.read_text())["tool"]["setuptools"]["package-dir"]
    lint = Path(sys.executable).with_name("lint-imports")
    with tempfile.TemporaryDirectory(prefix="rgdagger-imports-") as tmp:
        link_tree(Path(tmp), package_dirs)
        env = {**os.environ, "PYTHONPATH": tmp, "PYTHONDONTWRITEBYTECODE": "1"}
        cmd = [str(lint if lint.exists() else shutil.which("lint-imports")), "--no-cache"]
        return subprocess.call([*cmd, str(pyproject)], cwd=tmp, env=env)


if __name__ == "__main__":
    sys.exit(main())
