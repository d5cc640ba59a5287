"""What the result files record about the code and the machine that produced them."""

from __future__ import annotations

import json
import os
import subprocess

import torch
from focused_stereo.data.datasets import StereoSample
from focused_stereo.evaluation.evaluate import evaluate
from focused_stereo.provenance import git_revision, provenance


def _git(path, *args):
    return subprocess.run(["git", "-C", str(path), "-c", "user.name=t", "-c", "user.email=t@t",
                           *args], capture_output=True, text=True, check=True).stdout.strip()


def test_no_revision_outside_a_git_checkout(tmp_path):
    assert git_revision(tmp_path) is None


def test_revision_is_the_checked_out_commit_and_marks_changed_tracked_files(tmp_path):
    _git(tmp_path, "init", "-q")
    (tmp_path / "code.py").write_text("x = 1\n")
    _git(tmp_path, "add", "code.py")
    _git(tmp_path, "commit", "-q", "-m", "one")
    commit = _git(tmp_path, "rev-parse", "HEAD")
    (tmp_path / "untracked.txt").write_text("not part of the code\n")
    assert git_revision(tmp_path) == commit
    (tmp_path / "code.py").write_text("x = 2\n")
    assert git_revision(tmp_path) == f"{commit}-dirty"


def test_the_revision_leaves_the_checkouts_index_alone(tmp_path):
    # "git status" refreshes the index under .git/index.lock: a user's git command at that
    # moment failed ("index.lock: File exists"), and one killed there (a full disk) left it.
    _git(tmp_path, "init", "-q")
    code = tmp_path / "code.py"
    code.write_text("x = 1\n")
    _git(tmp_path, "add", "code.py")
    _git(tmp_path, "commit", "-q", "-m", "one")
    index = tmp_path / ".git" / "index"
    before = index.stat()
    os.utime(code, ns=(before.st_mtime_ns + 10**9,) * 2)  # same content: only a stat refresh
    assert git_revision(tmp_path) == _git(tmp_path, "rev-parse", "HEAD")
    after = index.stat()
    assert (after.st_ino, after.st_mtime_ns) == (before.st_ino, before.st_mtime_ns)


def test_provenance_names_the_versions_and_the_machine():
    record = provenance()
    assert set(record) == {"revision", "versions", "machine"}
    assert record["versions"]["torch"] == torch.__version__
    assert record["machine"]["cpu_capability"] == torch.backends.cpu.get_cpu_capability()
    assert record["machine"]["cpu"]
    assert record["machine"]["gpu"] is None or isinstance(record["machine"]["gpu"], str)


def test_evaluation_metrics_record_the_provenance(tmp_path, stub_checkpoints):
    target = torch.full((1, 1, 4, 6), 10.0)
    stub_checkpoints({"m.pt": (target + 1.0, torch.full_like(target, 0.5))})
    image = torch.zeros(3, 4, 6)
    dataset = [StereoSample(image, image, target[0], torch.ones(1, 4, 6, dtype=torch.bool),
                            {"name": "s"})]
    metrics = evaluate({"m": "m.pt"}, dataset, out_dir=tmp_path / "out", num_panels=0,
                       device="cpu", progress=False)
    assert set(metrics["provenance"]) == {"revision", "versions", "machine"}
    written = json.loads((tmp_path / "out" / "metrics.json").read_text())
    assert written["provenance"] == json.loads(json.dumps(metrics["provenance"]))
