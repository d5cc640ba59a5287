"""The prepared GPU check runs end to end in its CPU dry-run mode, and reports failures.

It is run by hand on a machine with a GPU; this keeps it working between such runs.
"""

import importlib.util
import subprocess
import sys
from pathlib import Path

SCRIPT = Path(__file__).resolve().parents[2] / "benchmarks" / "device_check.py"
CHECKS = ("losses against float64", "autocast", "torch.compile", "training", "evaluation",
          "torchrun", "loss timings", "model timings")


def test_dry_run_on_cpu_passes_every_check():
    command = [sys.executable, str(SCRIPT), "--device", "cpu", "--repeats", "1",
               "--model-batch", "1", "--model-size", "64", "128"]
    done = subprocess.run(command, capture_output=True, text=True, timeout=600)
    assert done.returncode == 0, done.stdout + done.stderr
    for name in CHECKS:
        assert f"PASS {name}" in done.stdout, done.stdout
    assert "0 check(s) failed" in done.stdout
    assert "| FocusedL1 (logits, mask) |" in done.stdout


def test_a_raising_check_is_reported_and_counted(capsys):
    spec = importlib.util.spec_from_file_location("device_check", SCRIPT)
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    report = module.Report(module.torch.device("cpu"))
    report.check("fine", lambda: "measured")
    report.check("broken", lambda: 1 / 0)
    out = capsys.readouterr().out
    assert "PASS fine: measured" in out and "FAIL broken" in out and "ZeroDivisionError" in out
    assert report.failures == 1
