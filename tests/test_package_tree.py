"""tools/package_tree.py: the arrows check sees the package as Python imports it, and fails on
an arrow the wrong way round."""

from __future__ import annotations

import importlib.util
import textwrap
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
spec = importlib.util.spec_from_file_location("package_tree", ROOT / "tools/package_tree.py")
assert spec is not None and spec.loader is not None
package_tree = importlib.util.module_from_spec(spec)
spec.loader.exec_module(package_tree)


def _project(root: Path, low_imports_high: bool) -> Path:
    """A two-layer project laid out like rgdagger: ``pkg.low`` and ``pkg.high`` live beside
    ``pkg/`` in folders of their own, mapped by package-dir."""
    (root / "pyproject.toml").write_text(
        textwrap.dedent(
            """
            [tool.setuptools.package-dir]
            "pkg" = "pkg"
            "pkg.low" = "low"
            "pkg.high" = "high"

            [tool.importlinter]
            root_package = "pkg"

            [[tool.importlinter.contracts]]
            name = "high above low"
            type = "layers"
            layers = ["pkg.high", "pkg.low"]
            """
        )
    )
    for folder in ("pkg", "low", "high"):
        (root / folder).mkdir()
        (root / folder / "__init__.py").write_text("")
    (root / "high" / "use.py").write_text("from pkg.low import base\n")
    body = "from pkg.high import use\n" if low_imports_high else "X = 1\n"
    (root / "low" / "base.py").write_text(body)
    return root


def test_link_tree_lays_out_the_mapped_packages(tmp_path):
    (tmp_path / "proj").mkdir()
    root = _project(tmp_path / "proj", low_imports_high=False)
    tree = tmp_path / "tree"
    package_tree.link_tree(tree, root, package_tree.package_dirs(root))
    assert (tree / "pkg" / "__init__.py").resolve() == root / "pkg" / "__init__.py"
    assert (tree / "pkg" / "low" / "base.py").resolve() == root / "low" / "base.py"
    assert (tree / "pkg" / "high" / "use.py").resolve() == root / "high" / "use.py"


def test_repo_paths_maps_tree_paths_back():
    dirs = {"rgdagger": "rgdagger", "rgdagger.collect": "collect",
            "rgdagger.collect.bridge": "collect/bridge"}  # fmt: skip
    text = "rgdagger/collect/bridge/server.py:1: error\nrgdagger/collect/sim.py:2: x\n"
    assert package_tree.repo_paths(text, dirs) == (
        "collect/bridge/server.py:1: error\ncollect/sim.py:2: x\n"
    )


@pytest.mark.parametrize("bad", [False, True])
def test_imports_contract_kept_and_broken(tmp_path, bad):
    done = package_tree.run("imports", _project(tmp_path, low_imports_high=bad))
    if bad:
        assert done.returncode != 0
        assert "pkg.low is not allowed to import pkg.high" in done.stdout
        assert "0 kept, 1 broken" in done.stdout
    else:
        assert done.returncode == 0, done.stdout + done.stderr
        assert "1 kept, 0 broken" in done.stdout


def test_the_repository_keeps_its_arrows():
    done = package_tree.run("imports")
    assert done.returncode == 0, done.stdout + done.stderr
    assert "0 broken" in done.stdout
