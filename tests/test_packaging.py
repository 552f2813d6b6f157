"""Dependencies a user can install beside others, and the exact ones the results were made
with: ranges in pyproject.toml, pins in constraints.txt, which the README and CI install."""

import re
import tomllib
from pathlib import Path

from packaging.requirements import Requirement

ROOT = Path(__file__).resolve().parents[1]


def _name(requirement: str) -> str:
    return re.sub(r"[-_.]+", "-", Requirement(requirement).name).lower()


def _requirements() -> list[str]:
    project = tomllib.loads((ROOT / "pyproject.toml").read_text())["project"]
    extras = project["optional-dependencies"]
    return project["dependencies"] + [r for group in extras.values() for r in group]


def _constraints() -> dict[str, str]:
    pins = {}
    for line in (ROOT / "constraints.txt").read_text().splitlines():
        if line.strip() and not line.startswith("#"):
            name, version = line.split("==")
            pins[_name(name)] = version.strip()
    return pins


def test_dependencies_are_ranges_and_the_constraints_pin_them_inside():
    pins = _constraints()
    assert "prhea" not in pins
    for text in _requirements():
        requirement = Requirement(text)
        operators = {spec.operator for spec in requirement.specifier}
        assert "==" not in operators and "===" not in operators, text
        assert {">=", "<"} <= operators, f"{text}: give a floor and a ceiling"
        pinned = pins[_name(text)]
        assert requirement.specifier.contains(pinned), f"{text} excludes the tested {pinned}"


def test_mujoco_is_held_to_the_minor_version_the_kernel_is_written_against():
    (mujoco,) = [Requirement(r) for r in _requirements() if _name(r) == "mujoco"]
    pinned = _constraints()["mujoco"]
    major, minor = pinned.split(".")[:2]
    assert mujoco.specifier.contains(pinned)
    assert not mujoco.specifier.contains(f"{major}.{int(minor) + 1}.0")


def _readme_commands() -> list[str]:
    return re.findall(r"^python3\.11 -m venv .*$", (ROOT / "README.md").read_text(), re.M)


def test_the_readme_and_ci_install_with_the_constraints():
    setup, tests = _readme_commands()
    for command in (setup, tests):
        assert re.search(r"pip install -c constraints\.txt -e '\.\[[a-z,]+\]'", command), command
    ci = (ROOT / ".ci" / "run").read_text().splitlines()
    assert ci[-1] == tests  # CI runs exactly the README's test command
