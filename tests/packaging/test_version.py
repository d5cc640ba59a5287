"""``focused-stereo --version``: the versions of both distributions and of torch."""

import subprocess
import sys
from importlib import metadata

import pytest
import torch
from focused_stereo.cli import main


def _expected() -> str:
    return (f"focused-stereo {metadata.version('focused-stereo')} "
            f"(focused-loss {metadata.version('focused-loss')}, torch {torch.__version__})")


def test_version_flag_prints_the_versions_and_exits_0(capsys):
    with pytest.raises(SystemExit) as exit_info:
        main(["--version"])
    assert exit_info.value.code == 0
    captured = capsys.readouterr()
    assert captured.out.strip() == _expected()
    assert captured.err == ""


def test_version_flag_from_the_command_line():
    result = subprocess.run([sys.executable, "-m", "focused_stereo", "--version"],
                            capture_output=True, text=True, timeout=120, check=False)
    assert result.returncode == 0, result.stderr
    assert result.stdout.strip() == _expected()
