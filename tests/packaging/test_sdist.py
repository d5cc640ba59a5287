"""The library's source distribution holds the package and its metadata files, no part of the
test suite (setuptools adds ``tests/test*.py`` unless told otherwise)."""

import tarfile
from pathlib import Path

from setuptools import build_meta

ROOT = Path(__file__).resolve().parents[2]


def test_sdist_holds_the_package_and_no_tests(tmp_path, monkeypatch):
    monkeypatch.chdir(ROOT)
    name = build_meta.build_sdist(str(tmp_path))
    with tarfile.open(tmp_path / name) as archive:
        members = [m.split("/", 1)[1] for m in archive.getnames() if "/" in m]
    assert "src/focused_loss/functional.py" in members
    assert {"README.md", "LICENSE", "pyproject.toml", "src/focused_loss/py.typed"} <= set(members)
    assert not [m for m in members if m.startswith("tests")], members
