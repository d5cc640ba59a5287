"""The compiled-loop profiler still finds and rebuilds inductor's forward loop.

It reads inductor's generated source, so a torch upgrade can break it; this catches that.
"""

import subprocess
import sys
from pathlib import Path

SCRIPT = Path(__file__).resolve().parents[2] / "benchmarks" / "profile_compiled.py"
ROWS = ("F.l1_loss (no mask)", "loop as generated", "loop without log", "loop without exp",
        "loop without division", "loop without log, exp and division",
        "loop alone: loads and stores only", "loop alone: + one exp, log and division")


def test_every_variant_of_the_loop_is_built_and_timed():
    command = [sys.executable, str(SCRIPT), "--shape", "1", "1", "16", "64", "--repeats", "1",
               "--threads", "1"]
    done = subprocess.run(command, capture_output=True, text=True, timeout=600)
    assert done.returncode == 0, done.stdout + done.stderr
    for row in ROWS:
        assert row in done.stdout, done.stdout
