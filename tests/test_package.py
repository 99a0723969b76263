"""The package (``pyproject.toml``): it ships every module and every file the code reads, its
dependencies are requirements.txt's, and its ``trl`` entry point is ``launch.py``'s command group.

``pip install -e .`` itself needs a registry and ~10 s, so it is checked by hand (README,
"Set-up"); these tests hold the file that it reads to the repository.
"""

from __future__ import annotations

import fnmatch
import importlib
import tomllib
from pathlib import Path

import click

ROOT = Path(__file__).resolve().parents[1]
PYPROJECT = tomllib.loads((ROOT / "pyproject.toml").read_text())
SETUPTOOLS = PYPROJECT["tool"]["setuptools"]
TOP_LEVEL = sorted(p.parent.name for p in ROOT.glob("*/__init__.py") if p.parent.name != "tests")


def _package_dirs() -> list[Path]:
    return [p.parent for top in TOP_LEVEL for p in sorted((ROOT / top).rglob("__init__.py"))]


def test_every_package_and_subpackage_is_shipped():
    found = sorted(".".join(d.relative_to(ROOT).parts) for d in _package_dirs())
    assert sorted(SETUPTOOLS["packages"]) == found
    assert SETUPTOOLS["py-modules"] == ["launch"]


def test_every_data_file_beside_the_code_is_shipped():
    """A file that is not Python in a package (a spec, a golden vector) is read from beside the
    code (Path(__file__)); an installed package without it fails at run time, not here."""
    data = SETUPTOOLS["package-data"]
    missing = []
    for directory in _package_dirs():
        package = ".".join(directory.relative_to(ROOT).parts)
        for file in directory.rglob("*"):
            if (file.is_dir() or file.suffix in (".py", ".pyc") or "__pycache__" in file.parts
                    or any((d / "__init__.py").is_file() for d in file.parents
                           if directory in d.parents)):  # a subpackage's own file
                continue
            relative = file.relative_to(directory).as_posix()
            if not any(fnmatch.fnmatch(relative, glob) for glob in data.get(package, [])):
                missing.append(f"{package}: {relative}")
    assert not missing, f"add to [tool.setuptools.package-data]: {missing}"


def _requirements() -> list[str]:
    lines = (ROOT / "requirements.txt").read_text().splitlines()
    return sorted(line.split("#")[0].strip() for line in lines
                  if line.split("#")[0].strip())


def test_the_dependencies_are_requirements_txt_line_for_line():
    project = PYPROJECT["project"]
    declared = [*project["dependencies"], *(r for extra in project["optional-dependencies"].values()
                                            for r in extra)]
    assert sorted(declared) == _requirements()
    assert len(set(declared)) == len(declared)  # each in one place: runtime or one extra


def test_the_entry_point_is_the_command_line_group():
    module, _, name = PYPROJECT["project"]["scripts"]["trl"].partition(":")
    group = getattr(importlib.import_module(module), name)
    assert isinstance(group, click.Group) and {"train", "evaluate", "replay"} <= set(group.commands)
