"""What produced a result file: the code's revision, the package versions and the machine.

A training run's digits depend on all three: the kernels round differently on CPUs with other
vector instructions, and a change of rounding in the code changes them as much. The result files
(``metrics.json``, the study's JSON) record them, so that committed results name what made them.
"""

from __future__ import annotations

import os
import platform
import subprocess
from pathlib import Path

import torch

import focused_loss
import focused_stereo

__all__ = ["git_revision", "provenance"]


def git_revision(path: Path) -> str | None:
    """The commit checked out at ``path``, with ``-dirty`` if tracked files differ from it; None
    outside a git checkout (an installed package) or without git."""
    def git(*args: str) -> str:
        # No optional locks: "status" would refresh the index under .git/index.lock, failing a
        # git command that the user runs meanwhile (a git before 2.15 ignores the variable).
        return subprocess.run(["git", "-C", str(path), *args], capture_output=True, text=True,
                              check=True, timeout=10,
                              env={**os.environ, "GIT_OPTIONAL_LOCKS": "0"}).stdout.strip()
    try:
        commit = git("rev-parse", "HEAD")
        dirty = git("status", "--porcelain", "--untracked-files=no")
    except (OSError, subprocess.SubprocessError):
        return None
    return f"{commit}-dirty" if dirty else commit


def _cpu_name() -> str:
    try:
        for line in Path("/proc/cpuinfo").read_text().splitlines():
            if line.startswith("model name"):
                return line.split(":", 1)[1].strip()
    except OSError:
        pass
    return platform.processor() or platform.machine()


def provenance() -> dict:
    """The revision of the code that runs (where it is a git checkout), the package versions,
    and the machine: the CPU, the vector instructions torch's kernels use, and the GPU if any."""
    return {
        "revision": git_revision(Path(focused_stereo.__file__).parent),
        "versions": {"focused_stereo": focused_stereo.__version__,
                     "focused_loss": focused_loss.__version__,
                     "torch": torch.__version__, "python": platform.python_version()},
        "machine": {"cpu": _cpu_name(),
                    "cpu_capability": torch.backends.cpu.get_cpu_capability(),
                    "gpu": torch.cuda.get_device_name() if torch.cuda.is_available() else None},
    }
