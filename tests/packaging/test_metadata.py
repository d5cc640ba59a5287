"""Packaging metadata of both distributions, read from the installed ones (no wheel build).

The metadata of an editable install is written when it is installed: after editing a
pyproject.toml, reinstall (``pip install -e . -e examples/stereo``) before running these.
"""

from importlib import metadata, resources

import focused_stereo
import pytest
from packaging.requirements import Requirement

import focused_loss

DISTRIBUTIONS = {"focused-loss": "focused_loss", "focused-stereo": "focused_stereo"}


def _requirements(distribution: str) -> list[Requirement]:
    return [Requirement(line) for line in metadata.requires(distribution) or []]


@pytest.mark.parametrize("distribution", DISTRIBUTIONS)
def test_installed(distribution):
    assert metadata.distribution(distribution).metadata["Name"] == distribution


def test_package_versions_match_the_distributions():
    assert focused_loss.__version__ == metadata.version("focused-loss")
    assert focused_stereo.__version__ == metadata.version("focused-stereo")


def test_versions_move_together():
    assert metadata.version("focused-stereo") == metadata.version("focused-loss")


def test_stereo_pins_a_compatible_release_of_the_library():
    pins = [r for r in _requirements("focused-stereo") if r.name == "focused-loss"]
    assert len(pins) == 1, pins
    (specifier,) = pins[0].specifier
    assert specifier.operator == "~="
    assert specifier.version == metadata.version("focused-loss")
    assert pins[0].specifier.contains(metadata.version("focused-loss"))


@pytest.mark.parametrize("distribution", DISTRIBUTIONS)
def test_license_is_mit(distribution):
    fields = metadata.metadata(distribution)
    assert (fields.get("License-Expression") or fields.get("License")) == "MIT"
    assert "LICENSE" in (fields.get_all("License-File") or [])


@pytest.mark.parametrize("distribution", DISTRIBUTIONS)
def test_long_description_is_the_readme(distribution):
    fields = metadata.metadata(distribution)
    assert fields["Description-Content-Type"] == "text/markdown"
    body = fields.get_payload() or fields.get("Description") or ""
    assert body.lstrip().startswith(f"# {distribution}\n")


@pytest.mark.parametrize("package", DISTRIBUTIONS.values())
def test_py_typed_next_to_init(package):
    root = resources.files(package)
    assert root.joinpath("__init__.py").is_file()
    assert root.joinpath("py.typed").is_file()
