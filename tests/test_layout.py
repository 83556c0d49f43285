"""The house rules of the source tree (DESIGN.md section 1): which package may import what, and where.

Every rule reads the imports of every module with ``ast`` (the module's own import statements, at any
depth: a lazy import inside a function counts), so a rule cannot be broken by moving an import into a
function. Each rule is also checked against a made-up module that breaks it, so the checks can fail.
"""

from __future__ import annotations

import ast
from pathlib import Path

import pytest

from tests.conftest import ROOT

SOURCE_PACKAGES = ("control", "estimator", "sim")
HEAVY = ("mujoco", "rerun", "matplotlib")


def imported_modules(source: str) -> set[str]:
    """Absolute names of every module an ``import`` or ``from ... import`` in ``source`` names."""
    names: set[str] = set()
    for node in ast.walk(ast.parse(source)):
        if isinstance(node, ast.Import):
            names.update(alias.name for alias in node.names)
        elif isinstance(node, ast.ImportFrom) and node.module is not None and node.level == 0:
            names.add(node.module)
            names.update(f"{node.module}.{alias.name}" for alias in node.names)
    return names


def modules() -> dict[str, set[str]]:
    """Each source module's path relative to the repository root -> the modules it imports."""
    out = {}
    for package in SOURCE_PACKAGES:
        for path in sorted((ROOT / package).rglob("*.py")):
            out[path.relative_to(ROOT).as_posix()] = imported_modules(path.read_text(encoding="utf-8"))
    return out


def top(name: str) -> str:
    return name.split(".")[0]


def violations(tree: dict[str, set[str]]) -> list[str]:
    """Every broken rule, as ``"<module>: <rule>"``."""
    found = []
    for module, imports in tree.items():
        tops = {top(n) for n in imports}
        if module.startswith(("control/", "estimator/")):
            for bad in sorted(tops & {"sim", *HEAVY}):
                found.append(f"{module}: the pure packages import nothing from {bad}")
        if not module.startswith("sim/viz/"):
            for bad in sorted(tops & {"rerun", "matplotlib"}):
                found.append(f"{module}: only sim/viz/ imports {bad}")
        if "mujoco" in tops and not module.startswith(("sim/plants/mujoco/", "sim/sensors/lidar.py")):
            found.append(f"{module}: only sim/plants/mujoco/ and sim/sensors/lidar.py import mujoco")
        if module.startswith("sim/") and module != "sim/cli.py" and any(n.startswith("sim.cli") for n in imports):
            found.append(f"{module}: nothing under sim/ imports from sim/cli.py")
    return found


def test_the_source_tree_keeps_the_import_rules():
    tree = modules()
    assert len(tree) > 40 and "sim/episode.py" in tree and "estimator/base.py" in tree
    assert violations(tree) == []


@pytest.mark.parametrize(
    ("module", "source", "rule"),
    [
        ("control/laws.py", "from sim.scenario import Scenario", "import nothing from sim"),
        ("estimator/models.py", "def f():\n    import mujoco", "import nothing from mujoco"),
        ("sim/episode.py", "import matplotlib.pyplot as plt", "only sim/viz/ imports matplotlib"),
        ("sim/runs/episode.py", "from rerun import blueprint", "only sim/viz/ imports rerun"),
        ("sim/compose/components.py", "import mujoco", "only sim/plants/mujoco/ and sim/sensors/lidar.py"),
        ("sim/studies/tstar.py", "from sim.cli import main", "nothing under sim/ imports from sim/cli.py"),
        ("sim/viz/figures.py", "from sim import cli", "nothing under sim/ imports from sim/cli.py"),
    ],
)
def test_each_rule_catches_a_module_that_breaks_it(module, source, rule):
    found = violations({module: imported_modules(source)})
    assert found and any(rule in f for f in found), found


def test_the_allowed_imports_are_not_flagged():
    ok = {
        "sim/viz/recording.py": imported_modules("import rerun as rr\nimport matplotlib"),
        "sim/plants/mujoco/scene.py": imported_modules("import mujoco"),
        "sim/sensors/lidar.py": imported_modules("import mujoco"),
        "sim/cli.py": imported_modules("from sim.cli import main"),
        "estimator/base.py": imported_modules("import numpy as np\nfrom scipy.stats import chi2"),
    }
    assert violations(ok) == []


def test_sim_root_holds_at_most_three_modules():
    root_modules = sorted(p.name for p in (ROOT / "sim").glob("*.py"))
    assert root_modules == ["__init__.py", "cli.py", "episode.py"]


def test_every_subfolder_of_sim_is_a_package():
    folders = [p for p in (ROOT / "sim").rglob("*") if p.is_dir() and p.name != "__pycache__"]
    assert folders and all((p / "__init__.py").is_file() for p in folders), folders


def test_every_user_error_class_derives_from_one_base():
    """The CLI maps CdclError to exit 2 in one place, so every user error of sim must be one."""
    import sim.cli  # noqa: F401  (imports what the commands import)
    from sim import CdclError

    user_errors = []
    for path in (ROOT / "sim").rglob("*.py"):
        for node in ast.walk(ast.parse(path.read_text(encoding="utf-8"))):
            if isinstance(node, ast.ClassDef) and node.name.endswith("Error"):
                module = path.relative_to(ROOT).with_suffix("").as_posix().replace("/", ".").removesuffix(".__init__")
                user_errors.append((module, node.name))
    assert len(user_errors) >= 5
    import importlib

    for module, name in user_errors:
        cls = getattr(importlib.import_module(module), name)
        assert issubclass(cls, CdclError), f"{module}.{name}"


def test_no_error_is_recognised_by_its_class_name():
    import re

    for path in (ROOT / "sim").rglob("*.py"):
        text = path.read_text(encoding="utf-8")
        assert not re.search(r"type\([^)]*\)\.__name__\s*(==|!=|in|not in)", text), path


def test_every_imported_third_party_package_is_declared():
    import re
    import sys
    import tomllib

    project = tomllib.loads((ROOT / "pyproject.toml").read_text())["project"]
    requirements = [
        *project["dependencies"],
        *(d for extra in project["optional-dependencies"].values() for d in extra),
    ]
    declared = {re.split(r"[<>=!\[; ]", d, maxsplit=1)[0].strip().lower() for d in requirements}
    # import name -> distribution name, where they differ
    distribution = {
        "rerun": "rerun-sdk", "distributed": "distributed", "yaml": "pyyaml", "PIL": "pillow", "tomli_w": "tomli-w"
    }  # fmt: skip
    first_party = {*SOURCE_PACKAGES, "tests", "bench", "__future__"}  # bench scripts may share a helper
    used = set()
    for package in (*SOURCE_PACKAGES, "tests", "bench"):
        for path in (ROOT / package).rglob("*.py"):
            used |= {top(n) for n in imported_modules(path.read_text(encoding="utf-8"))}
    third_party = {m for m in used - first_party if m not in sys.stdlib_module_names}
    missing = sorted(m for m in third_party if distribution.get(m, m).lower() not in declared)
    assert missing == [], f"imported but not declared in pyproject.toml: {missing}"


def test_source_modules_are_where_the_readme_says():
    """The README's "What is here" table names every folder of the layout."""
    readme = (ROOT / "README.md").read_text(encoding="utf-8")
    for folder in ("sim/scenario/", "sim/plants/", "sim/sensors/", "sim/studies/", "sim/datasets/", "sim/runs/",
                   "sim/viz/", "control/", "estimator/", "models/", "scenarios/", "tests/", "bench/"):  # fmt: skip
        assert f"`{folder}" in readme, folder
    assert Path(ROOT / "bench" / "README.md").is_file()
