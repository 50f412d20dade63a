"""Run a checker over the package as Python imports it: ``imports`` (import-linter's contracts
in pyproject.toml) or ``types`` (mypy, configured in pyproject.toml).

Both tools walk a package's folder on disk, but the stages live beside ``rgdagger/`` (the
``package-dir`` map in pyproject.toml puts ``collect/`` at ``rgdagger.collect``, ...). So this
builds a throwaway tree of links in the layout the import system sees, runs the tool there,
and prints its report with the repository's own paths. Exit status: the tool's own.

    python tools/package_tree.py imports
    python tools/package_tree.py types
"""

from __future__ import annotations

import os
import subprocess
import sys
import tempfile
import tomllib
from pathlib import Path

ROOT = Path(__file__).resolve().parent.parent


def package_dirs(root: Path) -> dict[str, str]:
    """Dotted package -> folder: ``[tool.setuptools.package-dir]`` of root's pyproject.toml."""
    pyproject = tomllib.loads((root / "pyproject.toml").read_text())
    return pyproject["tool"]["setuptools"]["package-dir"]


def link_tree(dest: Path, root: Path, dirs: dict[str, str]) -> None:
    """Links under ``dest`` so that every mapped package sits at its dotted path."""
    for name, folder in sorted(dirs.items(), key=lambda kv: kv[0].count(".")):
        target = dest.joinpath(*name.split("."))
        if "." not in name:
            target.mkdir(parents=True)
            for item in (root / folder).iterdir():
                if item.name != "__pycache__":
                    (target / item.name).symlink_to(item)
        elif not target.exists():
            target.symlink_to(root / folder)


def repo_paths(text: str, dirs: dict[str, str]) -> str:
    """``rgdagger/collect/x.py`` (the tree's path) -> ``collect/x.py`` (the repository's)."""
    for name, folder in sorted(dirs.items(), key=lambda kv: -kv[0].count(".")):
        text = text.replace(name.replace(".", "/") + "/", folder.rstrip("/") + "/")
    return text


def command(tool: str, root: Path) -> list[str]:
    """The checker's command line; the root package is the one named by import-linter's
    ``root_package`` (mypy checks that package)."""
    pyproject = root / "pyproject.toml"
    bin_dir = Path(sys.executable).parent
    if tool == "imports":
        return [str(bin_dir / "lint-imports"), "--no-cache", str(pyproject)]
    if tool == "types":
        package = tomllib.loads(pyproject.read_text())["tool"]["importlinter"]["root_package"]
        return [
            sys.executable, "-m", "mypy", "--config-file", str(pyproject),
            "--cache-dir", str(root / ".mypy_cache"), "-p", package,
        ]  # fmt: skip
    raise SystemExit(f"usage: {sys.argv[0]} imports|types (got {tool!r})")


def run(tool: str, root: Path = ROOT) -> subprocess.CompletedProcess[str]:
    """Run ``tool`` over a link tree of ``root``'s package; its output in repository paths."""
    cmd = command(tool, root)
    dirs = package_dirs(root)
    with tempfile.TemporaryDirectory(prefix="rgdagger-tree-") as tmp:
        link_tree(Path(tmp), root, dirs)
        env = {**os.environ, "PYTHONPATH": tmp, "MYPYPATH": tmp, "PYTHONDONTWRITEBYTECODE": "1"}
        done = subprocess.run(cmd, cwd=tmp, env=env, capture_output=True, text=True)
    return subprocess.CompletedProcess(
        done.args, done.returncode, repo_paths(done.stdout, dirs), repo_paths(done.stderr, dirs)
    )


def main(argv: list[str]) -> int:
    done = run(argv[0] if argv else "")
    sys.stdout.write(done.stdout)
    sys.stderr.write(done.stderr)
    return done.returncode


if __name__ == "__main__":
    sys.exit(main(sys.argv[1:]))
