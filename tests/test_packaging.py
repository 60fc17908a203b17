"""The two distributions: racbotd (what the robot installs) and racbot-sim (the test bench).

The robot's ``pip install .`` must bring neither the ``sim`` package nor matplotlib; the
simulator is sim/pyproject.toml's distribution, pinned to the racbotd of the same checkout.
Each package imports only what its distribution declares.
"""

from __future__ import annotations

import ast
import re
import sys
import tomllib
from pathlib import Path

import racbotd

ROOT = Path(__file__).resolve().parents[1]
ROOT_PROJECT = tomllib.loads((ROOT / "pyproject.toml").read_text())
SIM_PROJECT = tomllib.loads((ROOT / "sim" / "pyproject.toml").read_text())

# Import name -> the distribution that provides it (only those the project uses).
PROVIDED_BY = {
    "numpy": "numpy",
    "filterpy": "filterpy",
    "msgpack": "msgpack",
    "google": "protobuf",
    "pydantic": "pydantic",
    "scipy": "scipy",
    "tomli_w": "tomli-w",
    "tomlkit": "tomlkit",
    "uvloop": "uvloop",
    "matplotlib": "matplotlib",
    "mcap": "mcap",
    "mcap_protobuf": "mcap-protobuf-support",
    "foxglove_schemas_protobuf": "foxglove-schemas-protobuf",
    "foxglove": "foxglove-sdk",
}
FIRST_PARTY = {"racbotd", "protocol", "sim", "tests"}


def _names(requirements: list[str]) -> set[str]:
    """Distribution names of PEP 508 requirement strings (extras, versions, markers off)."""
    return {re.split(r"[\[<>=!~;\s]", r, maxsplit=1)[0].lower() for r in requirements}


def _imports(folder: Path) -> dict[str, set[str]]:
    """Top-level modules each file under ``folder`` imports (absolute imports only)."""
    found: dict[str, set[str]] = {}
    for path in sorted(folder.rglob("*.py")):
        if "build" in path.relative_to(ROOT).parts:
            continue
        tree = ast.parse(path.read_text(), str(path))
        for node in ast.walk(tree):
            if isinstance(node, ast.Import):
                mods = [alias.name for alias in node.names]
            elif isinstance(node, ast.ImportFrom) and node.level == 0 and node.module:
                mods = [node.module]
            else:
                continue
            for mod in mods:
                found.setdefault(mod.split(".")[0], set()).add(str(path.relative_to(ROOT)))
    return found


def _third_party(folder: Path) -> dict[str, set[str]]:
    stdlib = sys.stdlib_module_names
    return {
        mod: files
        for mod, files in _imports(folder).items()
        if mod not in stdlib and mod not in FIRST_PARTY and mod != "__future__"
    }


def test_the_robot_distribution_has_no_simulator_and_no_matplotlib():
    project = ROOT_PROJECT["project"]
    assert "matplotlib" not in _names(project["dependencies"])
    assert _names(project["optional-dependencies"]["viz"]) == {"matplotlib"}
    assert "racbot-sim" not in project["scripts"]
    assert set(project["scripts"]) == {"racbotd", "racbotctl"}
    include = ROOT_PROJECT["tool"]["setuptools"]["packages"]["find"]["include"]
    assert include == ["racbotd*", "protocol*"]
    assert "sim" not in ROOT_PROJECT["tool"]["setuptools"].get("package-data", {})


def test_the_product_never_imports_the_simulator():
    for folder in ("racbotd", "protocol"):
        users = _imports(ROOT / folder).get("sim", set())
        assert not users, f"{folder} imports sim (not installed on the robot): {sorted(users)}"


def test_every_third_party_import_is_a_declared_dependency():
    declared = _names(ROOT_PROJECT["project"]["dependencies"])
    extras = ROOT_PROJECT["project"]["optional-dependencies"]
    viz, foxglove = _names(extras["viz"]), _names(extras["foxglove"])
    for folder in ("racbotd", "protocol"):
        for mod, files in _third_party(ROOT / folder).items():
            name = PROVIDED_BY.get(mod)
            assert name is not None, f"{mod} (imported by {sorted(files)}) is not mapped here"
            if name in viz:
                outside = {f for f in files if not f.startswith("racbotd/viz/")}
                assert not outside, f"{mod} outside racbotd/viz (the viz extra): {outside}"
            elif name in foxglove:
                outside = {f for f in files if not f.startswith("racbotd/foxglove/")}
                assert not outside, f"{mod} outside racbotd/foxglove (its extra): {outside}"
            else:
                assert name in declared, f"{name} ({sorted(files)}) not in racbotd's dependencies"
    sim_declared = _names(SIM_PROJECT["project"]["dependencies"]) | declared | viz
    for mod, files in _third_party(ROOT / "sim").items():
        name = PROVIDED_BY.get(mod)
        assert name is not None, f"{mod} (imported by {sorted(files)}) is not mapped here"
        assert name in sim_declared, f"{name} ({sorted(files)}) not declared for racbot-sim"


def test_the_simulator_distribution_is_the_sim_package_of_this_checkout():
    project = SIM_PROJECT["project"]
    assert project["name"] == "racbot-sim"
    assert project["version"] == racbotd.__version__
    assert f"racbotd[viz]=={racbotd.__version__}" in project["dependencies"]
    assert project["scripts"] == {"racbot-sim": "sim.cli:main"}
    setuptools = SIM_PROJECT["tool"]["setuptools"]
    assert setuptools["package-dir"] == {"sim": "."}
    packages = {
        ".".join(("sim", *p.parent.relative_to(ROOT / "sim").parts))
        for p in (ROOT / "sim").rglob("__init__.py")
        if "build" not in p.relative_to(ROOT).parts
    }
    assert packages | {"sim.scenarios"} == set(setuptools["packages"])
    data = setuptools["package-data"]["sim.scenarios"]
    assert all(list((ROOT / "sim" / "scenarios").glob(glob)) for glob in data)


def _requirement_lines(path: Path) -> list[str]:
    lines = (line.split("#", 1)[0].strip() for line in path.read_text().splitlines())
    return [line for line in lines if line]


def test_the_robot_requirements_are_the_dependencies_but_filterpy():
    """filterpy requires matplotlib in its metadata: the robot installs it with --no-deps,
    everything else from systemd/robot-requirements.txt with its own dependencies."""
    dependencies = ROOT_PROJECT["project"]["dependencies"]
    robot = _requirement_lines(ROOT / "systemd" / "robot-requirements.txt")
    assert robot == [r for r in dependencies if _names([r]) != {"filterpy"}]
    (filterpy,) = (r for r in dependencies if _names([r]) == {"filterpy"})
    assert f"--no-deps '{filterpy}' ." in (ROOT / "systemd" / "robot-requirements.txt").read_text()
