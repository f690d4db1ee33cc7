import shutil
import subprocess
from pathlib import Path

import pytest

import attclf
from attclf.policies.checkpoint import code_version, source_commit

PACKAGE = Path(attclf.__file__).parent


def _git(cwd, *args):
    return subprocess.run(["git", *args], cwd=cwd, check=True, capture_output=True, text=True).stdout.strip()


def _repo(root: Path, package_at: str, project: str) -> Path:
    """A git repository with a copy of attclf's __init__.py at ``package_at`` and one commit."""
    pkg = root / package_at
    pkg.mkdir(parents=True)
    shutil.copy(PACKAGE / "__init__.py", pkg / "__init__.py")
    (root / "pyproject.toml").write_text(f'[project]\nname = "{project}"\n')
    _git(root, "init", "-q")
    _git(root, "add", "-A")
    _git(root, "-c", "user.name=t", "-c", "user.email=t@t", "commit", "-qm", "c")
    return pkg


@pytest.fixture(autouse=True)
def _needs_git():
    if shutil.which("git") is None:
        pytest.skip("git is not installed")


def test_attclf_checkout_gives_its_commit(tmp_path):
    pkg = _repo(tmp_path, "src/attclf", "attclf")
    assert source_commit(pkg) == _git(tmp_path, "rev-parse", "HEAD")


def test_copy_inside_another_repository_gives_none(tmp_path):
    # a virtualenv's site-packages inside some other project's checkout
    assert source_commit(_repo(tmp_path, ".venv/lib/python3/site-packages/attclf", "someproject")) is None
    other = tmp_path / "b"
    assert source_commit(_repo(other, "src/attclf", "someproject")) is None  # right layout, other project


def test_outside_any_repository_gives_none(tmp_path):
    pkg = tmp_path / "attclf"
    pkg.mkdir()
    assert source_commit(pkg) is None


def test_code_version_records_the_package_version():
    version = code_version()
    assert version["attclf"] == attclf.__version__
    commit = version["git_commit"]
    assert commit is None or (len(commit) == 40 and commit == _git(PACKAGE, "rev-parse", "HEAD"))
