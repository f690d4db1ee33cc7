from pathlib import Path

import tomllib

import attclf

ROOT = Path(__file__).resolve().parents[1]


def test_py_typed_is_shipped_as_package_data():
    """PEP 561: without ``py.typed`` in the wheel, type checkers skip the annotated package."""
    assert (Path(attclf.__file__).parent / "py.typed").is_file()
    pyproject = tomllib.loads((ROOT / "pyproject.toml").read_text())
    assert "py.typed" in pyproject["tool"]["setuptools"]["package-data"]["attclf"]


def test_every_runtime_dependency_has_a_floor():
    deps = tomllib.loads((ROOT / "pyproject.toml").read_text())["project"]["dependencies"]
    assert deps and all(">=" in d for d in deps), deps
