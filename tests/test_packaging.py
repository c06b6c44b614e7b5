"""Packaging: every import is declared in pyproject.toml, and nothing of ours can be shadowed by a user's
package (issue 13, items 1 and 2)."""

from __future__ import annotations

import ast
import subprocess
import sys
import tomllib
from importlib.metadata import packages_distributions
from pathlib import Path

import pytest
from packaging.requirements import Requirement

ROOT = Path(__file__).resolve().parents[1]
SOURCE_FOLDERS = ("p3bench", "envs", "baselines", "tests")


def _declared_distributions() -> set[str]:
    project = tomllib.loads((ROOT / "pyproject.toml").read_text())["project"]
    requirements = list(project["dependencies"])
    for extra in project.get("optional-dependencies", {}).values():
        requirements += extra
    return {Requirement(text).name.lower().replace("_", "-") for text in requirements}


def _imported_top_level_modules() -> dict[str, str]:
    """``{module: first file importing it}`` for every absolute import in our sources."""
    found: dict[str, str] = {}
    for folder in SOURCE_FOLDERS:
        for path in sorted((ROOT / folder).rglob("*.py")):
            for node in ast.walk(ast.parse(path.read_text(), str(path))):
                names: list[str] = []
                if isinstance(node, ast.Import):
                    names = [alias.name for alias in node.names]
                elif isinstance(node, ast.ImportFrom) and node.level == 0 and node.module:
                    names = [node.module]
                for name in names:
                    found.setdefault(name.split(".")[0], str(path.relative_to(ROOT)))
    return found


def _undeclared(declared: set[str]) -> list[str]:
    providers = packages_distributions()
    ours = {"p3bench", "tests", "conftest", "timing"}  # timing: tests/benchmarks' helper module
    missing = []
    for module, where in _imported_top_level_modules().items():
        if module in sys.stdlib_module_names or module in ours:
            continue
        distributions = {name.lower().replace("_", "-") for name in providers.get(module, [])}
        # an optional extra that this environment did not install (ray without [ray]) is still declared
        installed_elsewhere = not distributions and module.replace("_", "-") in declared
        if not distributions & declared and not installed_elsewhere:
            missing.append(
                f"{module} (imported in {where}; installed by {sorted(distributions) or 'nothing'})"
            )
    return missing


def test_every_third_party_import_is_declared_in_pyproject():
    missing = _undeclared(_declared_distributions())
    assert not missing, "imports not declared in pyproject.toml: " + "; ".join(missing)


def test_the_check_reports_a_dependency_left_out_of_pyproject():
    # the state issue 13 found: matplotlib imported by the report, installed by hand, not declared
    missing = _undeclared(_declared_distributions() - {"matplotlib"})
    assert [entry for entry in missing if entry.startswith("matplotlib ")]


@pytest.mark.parametrize("shadow", ["envs", "baselines"])
def test_a_users_own_package_does_not_shadow_ours(tmp_path: Path, shadow: str):
    (tmp_path / shadow).mkdir()
    (tmp_path / shadow / "__init__.py").write_text("USERS_OWN = True\n")
    script = (
        f"import {shadow}; assert {shadow}.USERS_OWN\n"
        "import gymnasium, p3bench\n"
        "assert 'p3bench/Model-v0' in gymnasium.registry, 'not registered'\n"
        "from p3bench.baselines import BASELINES\n"
        "from p3bench.envs.wrappers import WeightedSumReward\n"
        "print('ok')\n"
    )
    result = subprocess.run(
        [sys.executable, "-c", script], cwd=tmp_path, capture_output=True, text=True, timeout=120
    )
    assert result.returncode == 0, result.stderr[-2000:]
    assert result.stdout.strip() == "ok"
