"""Bad input to the focused-stereo command: one line ``focused-stereo <command>: error: ...`` on
stderr, exit code 2, no traceback; Ctrl-C: one ``interrupted`` line, exit code 130."""

import contextlib
import errno
import io
import os
import re
import shutil
import signal
import subprocess
import sys
import time

import pytest
import torch
from focused_stereo import study
from focused_stereo.cli import main
from focused_stereo.errors import DeviceError
from focused_stereo.files import TEMPORARY_PATTERN
from focused_stereo.training.checkpoint import atomic_save, read_checkpoint
from focused_stereo.training.config import config_to_dict
from focused_stereo.training.distributed import resolve_device

# The tiny FlyingShapes run of test_cli.py, one step long: a checkpoint in about a second.
TINY = [
    "data.size=[32, 64]", "data.length=16", "data.val_length=3", "data.val_limit=2",
    "data.max_disparity=8", "model.width=0.0625", "model.max_displacement=4",
    "train.iterations=1", "train.batch_size=2", "train.val_every=0", "train.ckpt_every=0",
    "train.log_every=1", "train.workers=0", "train.device=cpu",
]


def _train_args(run_dir, *extra):
    args = ["train", "--config", "cpu-small", "--run-dir", str(run_dir), "--no-progress",
            "--threads", "1"]
    for override in [*TINY, *extra]:
        args += ["--set", override]
    return args


@pytest.fixture(scope="module")
def run(tmp_path_factory):
    run_dir = tmp_path_factory.mktemp("cli-errors") / "run"
    assert main(_train_args(run_dir)) == 0
    return run_dir


def _error_line(capsys, command, args):
    """Runs ``args``; the one stderr line, after checking the exit code and that it is alone."""
    code = main(args)
    out, err = capsys.readouterr()
    lines = [line for line in err.splitlines() if line.strip()]
    assert "Traceback" not in out + err
    assert code == 2, err
    assert len(lines) == 1, err
    assert lines[0].startswith(f"focused-stereo {command}: error: "), err
    return lines[0]


# -- config values ---------------------------------------------------------------------------
@pytest.mark.parametrize(
    ("override", "fragment"),
    [
        ("train.seed=1234567890123456789012345", "'train.seed' must be in [0, 2**63 - 1]"),
        ("train.seed=-1", "'train.seed' must be in [0, 2**63 - 1]"),
        ("optim.milestones=[-5]", "'optim.milestones' must be increasing steps >= 0"),
        ("train.device=gpu", "'train.device' must be"),
    ],
)
def test_bad_config_values_are_refused_before_anything_is_written(tmp_path, capsys, override,
                                                                  fragment):
    assert fragment in _error_line(capsys, "train", _train_args(tmp_path / "r", override))
    assert not (tmp_path / "r").exists()


# -- arguments: refused while parsing, for every command alike --------------------------------
@pytest.mark.parametrize(
    ("args", "fragment"),
    [
        (["evaluate", "--checkpoint", "c.pt", "--dataset", "flying-shapes",
          "--roc-threshold", "-1"], "argument --roc-threshold: must be a finite number > 0"),
        (["evaluate", "--checkpoint", "c.pt", "--dataset", "flying-shapes",
          "--roc-threshold", "nan"], "argument --roc-threshold: must be a finite number > 0"),
        (["evaluate", "--checkpoint", "c.pt", "--dataset", "flying-shapes", "--limit", "-1"],
         "argument --limit: must be an integer >= 1, got '-1'"),
        (["evaluate", "--checkpoint", "c.pt", "--dataset", "flying-shapes", "--limit", "0"],
         "argument --limit: must be an integer >= 1"),
        (["evaluate", "--checkpoint", "c.pt", "--dataset", "flying-shapes", "--panels", "-1"],
         "argument --panels: must be an integer >= 0"),
        (["evaluate", "--checkpoint", "c.pt", "--dataset", "flying-shapes",
          "--ensemble-fraction", "2"], "argument --ensemble-fraction: must be a number in [0, 1]"),
        (["evaluate", "--checkpoint", "c.pt"], "the following arguments are required: --dataset"),
        (["evaluate", "--checkpoint", "c.pt", "--dataset", "flying-shapes", "--bogus"],
         "unrecognized arguments: --bogus"),
        (["train", "--config", "cpu-small", "--threads", "0"],
         "argument --threads: must be an integer >= 1"),
        (["demo", "--iterations", "0"], "argument --iterations: must be an integer >= 1"),
        (["reproduce", "--preset", "cpu", "--gamma", "-1"],
         "argument --gamma: must be a finite number >= 0"),
        (["study", "--jobs", "zero"], "argument --jobs: must be an integer >= 1, got 'zero'"),
    ],
)
def test_bad_arguments(capsys, args, fragment):
    assert fragment in _error_line(capsys, args[0], args)


def test_output_folder_that_is_a_file(tmp_path, capsys):
    file = tmp_path / "file"
    file.write_text("")
    pair = ["predict", "--checkpoint", "c.pt", "l.png", "r.png", "--out"]
    line = _error_line(capsys, "predict", [*pair, str(file)])
    assert f"argument --out: {file}: the output must be a folder, but it is a file" in line
    line = _error_line(capsys, "predict", [*pair, str(file / "sub")])
    assert f"the output must be a folder, but {file} is a file" in line
    for command, option in (("evaluate", "--out"), ("train", "--run-dir"), ("study", "--out")):
        args = {"evaluate": ["--checkpoint", "c.pt", "--dataset", "flying-shapes"],
                "train": ["--config", "cpu-small"], "study": []}[command]
        line = _error_line(capsys, command, [command, *args, option, str(file)])
        assert f"argument {option}: {file}: the output must be a folder" in line


def test_study_json_that_is_a_folder_is_refused_before_the_study(tmp_path, capsys):
    # Checked while parsing: the study would otherwise fail on it after hours of training.
    line = _error_line(capsys, "study", ["study", "--json", str(tmp_path), "--out",
                                         str(tmp_path / "study")])
    assert f"argument --json: {tmp_path}: the output must be a file, but it is a folder" in line
    assert not (tmp_path / "study").exists()


def test_study_threads_that_its_worker_processes_would_ignore_are_refused(tmp_path, capsys,
                                                                          monkeypatch):
    def started(*args, **kwargs):
        raise AssertionError("the study started")

    monkeypatch.setattr(study, "run_study", started)
    line = _error_line(capsys, "study", ["study", "--jobs", "2", "--threads", "4", "--out",
                                         str(tmp_path / "study")])
    assert "--threads 4 applies to --jobs 1 only" in line
    assert not (tmp_path / "study").exists()


def test_ensemble_options_that_would_be_ignored_are_refused(run, tmp_path, capsys):
    checkpoint = str(run / "checkpoints" / "last.pt")
    evaluate = ["evaluate", "--checkpoint", checkpoint, "--dataset", "flying-shapes",
                "--limit", "1", "--out", str(tmp_path / "eval")]
    line = _error_line(capsys, "evaluate", [*evaluate, "--name", " "])
    assert "--name ' ': a row name must not be blank" in line
    line = _error_line(capsys, "evaluate", [*evaluate, "--checkpoint", checkpoint, "--name", "a",
                                            "--name", "a"])
    assert "--name 'a' is given twice; each row needs its own name" in line
    line = _error_line(capsys, "evaluate", [*evaluate, "--ensemble-fraction", "0.3"])
    assert "--ensemble-fraction applies to the ensemble: give --ensemble-with too" in line
    # The model is its own baseline: no other model to ensemble with, so no ensemble row.
    line = _error_line(capsys, "evaluate", [*evaluate, "--ensemble-with", checkpoint])
    assert f"ensemble baseline {checkpoint}: no model with confidence heads besides it" in line
    assert not (tmp_path / "eval").exists()


# -- devices ---------------------------------------------------------------------------------
def test_unknown_device_and_cuda_without_a_gpu(run, tmp_path, capsys, monkeypatch):
    monkeypatch.setattr(torch.cuda, "is_available", lambda: False)
    checkpoint = str(run / "checkpoints" / "last.pt")  # a good one: the device is the problem
    predict = ["predict", "--checkpoint", checkpoint, "l.png", "r.png", "--out", str(tmp_path)]
    line = _error_line(capsys, "predict", [*predict, "--device", "gpu"])
    assert "--device: unknown device 'gpu'; use auto, cpu, cuda or cuda:N" in line
    line = _error_line(capsys, "predict", [*predict, "--device", "cuda"])
    assert "--device is 'cuda' but no CUDA device is available" in line
    assert "checkpoint" not in line
    evaluate = ["evaluate", "--checkpoint", checkpoint, "--dataset", "flying-shapes",
                "--out", str(tmp_path / "e"), "--device", "cuda:1"]
    assert "--device is 'cuda:1' but no CUDA" in _error_line(capsys, "evaluate", evaluate)
    line = _error_line(capsys, "train", _train_args(tmp_path / "r", "train.device=cuda"))
    assert "train.device is 'cuda' but no CUDA device is available" in line
    with pytest.raises(DeviceError, match="device: unknown device 'cuda:x'"):
        resolve_device("cuda:x")


# -- resuming from a checkpoint whose step is not an integer ----------------------------------
@pytest.mark.parametrize("step", [1.5, "1", True])
def test_resume_from_a_checkpoint_with_a_bad_step(run, tmp_path, capsys, step):
    run_dir = tmp_path / "run"
    shutil.copytree(run, run_dir)
    last = run_dir / "checkpoints" / "last.pt"
    state = read_checkpoint(last)
    state["config"] = config_to_dict(state["config"])
    state["step"] = step
    atomic_save(state, last)  # a valid envelope and checksum around the bad step
    line = _error_line(capsys, "train", [*_train_args(run_dir, "train.iterations=2"), "--resume"])
    assert f"{last}: checkpoint step must be an integer >= 0, got {step!r}" in line


# -- training stops ---------------------------------------------------------------------------
def test_non_finite_loss_before_the_first_checkpoint_says_there_is_none(tmp_path, capsys):
    # With a learning rate of 1e30 the first step throws the weights out of float32's range.
    args = _train_args(tmp_path / "r", "optim.lr=1e30", "train.iterations=4")
    line = _error_line(capsys, "train", args)
    assert "non-finite loss" in line and "no checkpoint had been written yet" in line
    assert not (tmp_path / "r" / "checkpoints" / "last.pt").exists()


@pytest.mark.parametrize("explicit", [False, True])
def test_interrupt_during_a_checkpoint_save_exits_130(tmp_path, capsys, monkeypatch, explicit):
    def interrupted_save(obj, file):
        try:
            raise KeyboardInterrupt
        except KeyboardInterrupt as interrupt:  # what torch's zip writer turns Ctrl-C into
            error = RuntimeError("[enforce fail at inline_container.cc:603] . unexpected pos")
            raise error from (interrupt if explicit else None)

    monkeypatch.setattr(torch, "save", interrupted_save)
    code = main(_train_args(tmp_path / "r"))
    out, err = capsys.readouterr()
    assert code == 130
    assert err.strip() == "focused-stereo train: interrupted"
    assert "Traceback" not in out + err


TERMINATED_WHILE_DRAWING = """
import os, signal, sys
import focused_stereo.evaluation.evaluate as evaluate
from focused_stereo.cli import main

def save_then_terminated(path, **kwargs):
    os.kill(os.getpid(), signal.SIGTERM)  # as torchrun, Slurm or docker stop end a process

evaluate.save_panel = save_then_terminated
sys.exit(main(sys.argv[1:]))
"""


def test_sigterm_cleans_up_as_ctrl_c_does(run, tmp_path):
    # SIGTERM's default ended the process on the spot, leaving the evaluation's staging folder
    # in --out for good.
    out = tmp_path / "eval"
    out.mkdir()
    (out / "report.md").write_text("earlier report")
    script = tmp_path / "terminated.py"
    script.write_text(TERMINATED_WHILE_DRAWING)
    process = subprocess.run(
        [sys.executable, str(script), "evaluate", "--checkpoint",
         str(run / "checkpoints" / "last.pt"), "--dataset", "flying-shapes", "--limit", "1",
         "--out", str(out), "--no-progress"],
        capture_output=True, text=True, timeout=120)
    assert process.returncode == 143, process.stderr[-2000:]  # 128 + SIGTERM, as a shell says
    assert process.stderr == "focused-stereo evaluate: interrupted\n"
    assert [p.name for p in out.iterdir()] == ["report.md"]
    assert (out / "report.md").read_text() == "earlier report"
    handler = signal.getsignal(signal.SIGTERM)  # in-process, main() puts the handler back
    assert main(["train", "--config", "cpu-small", "--print-config"]) == 0
    assert signal.getsignal(signal.SIGTERM) == handler


def test_a_reader_of_stdout_that_goes_early_ends_the_command_quietly(tmp_path):
    # ``focused-stereo ... | head -1``: was "error: [Errno 32] Broken pipe", exit code 2
    read, write = os.pipe()
    os.close(read)  # the reader has gone before the result is printed
    try:
        process = subprocess.run(
            [sys.executable, "-m", "focused_stereo", "train", "--config", "cpu-small",
             "--print-config"], stdout=write, stderr=subprocess.PIPE, text=True, timeout=120)
    finally:
        os.close(write)
    assert process.returncode == 141
    assert process.stderr == ""  # nor Python's "Exception ignored ... BrokenPipeError" at exit


def test_a_table_with_gamma_prints_under_an_ascii_locale(run, tmp_path, monkeypatch):
    # stdout's encoding is the locale's (LANG=C with PYTHONUTF8=0, a Latin-1 locale, a file
    # on Windows): the evaluated files were written, then the table's γ raised
    # UnicodeEncodeError with its traceback.
    stdout = io.TextIOWrapper(io.BytesIO(), encoding="ascii", errors="strict")
    monkeypatch.setattr(sys, "stdout", stdout)
    assert main(["evaluate", "--checkpoint", str(run / "checkpoints" / "last.pt"), "--dataset",
                 "flying-shapes", "--limit", "1", "--panels", "0", "--out", str(tmp_path / "e"),
                 "--no-progress"]) == 0
    stdout.flush()
    assert b"| Method | \\u03b3 | AUC_opt |" in stdout.buffer.getvalue()
    assert stdout.errors == "strict"  # as it was, for whatever runs next in this process


def test_other_runtime_errors_keep_their_traceback(tmp_path, monkeypatch):
    def failing_save(obj, file):
        raise RuntimeError("a bug")

    monkeypatch.setattr(torch, "save", failing_save)
    with pytest.raises(RuntimeError, match="a bug"):
        main(_train_args(tmp_path / "r"))


@pytest.mark.parametrize("error", [
    RuntimeError("[enforce fail at alloc_cpu.cpp:119] data. DefaultCPUAllocator: can't allocate "
                 "memory: you tried to allocate 480000000000 bytes."),
    torch.OutOfMemoryError("CUDA out of memory. Tried to allocate 20.00 GiB"),
])
def test_running_out_of_memory_is_one_line(run, tmp_path, capsys, monkeypatch, error):
    # e.g. predict --resolution 100000x100000: the input's size, not a bug
    import focused_stereo.evaluation.predict as predict

    def too_large(*args, **kwargs):
        raise error

    monkeypatch.setattr(predict, "predict_many", too_large)
    line = _error_line(capsys, "predict", [
        "predict", "--checkpoint", str(run / "checkpoints" / "last.pt"), "a.png", "b.png",
        "--out", str(tmp_path / "o")])
    assert "out of memory (" in line and "a smaller --resolution or batch needs less" in line


def test_an_empty_resolution_is_refused_not_ignored(run, tmp_path, capsys):
    line = _error_line(capsys, "predict", [
        "predict", "--checkpoint", str(run / "checkpoints" / "last.pt"), "a.png", "b.png",
        "--resolution", "", "--out", str(tmp_path / "o")])
    assert "resolution '': expected HEIGHTxWIDTH" in line


# -- the environment fails: one line naming the file, exit code 2, earlier files intact --------
@contextlib.contextmanager
def _files_at_most(size):
    """Writes past ``size`` bytes fail with EFBIG ("File too large") meanwhile, as the
    operating system fails them on a full disk: a real failure of the write, from any library."""
    resource = pytest.importorskip("resource")
    soft, hard = resource.getrlimit(resource.RLIMIT_FSIZE)
    handler = signal.signal(signal.SIGXFSZ, signal.SIG_IGN)  # else the process is killed
    resource.setrlimit(resource.RLIMIT_FSIZE, (size, hard))
    try:
        yield
    finally:
        resource.setrlimit(resource.RLIMIT_FSIZE, (soft, hard))
        signal.signal(signal.SIGXFSZ, handler)


def _no_temporaries(folder):
    return not [p for p in folder.rglob("*") if re.fullmatch(TEMPORARY_PATTERN, p.name)]


def test_a_failing_checkpoint_write_names_the_checkpoint_and_keeps_the_old_one(run, tmp_path,
                                                                             capsys):
    # torch.save turns the failed write into "RuntimeError: [enforce fail at
    # inline_container.cc]", which was reported as a bug, with its traceback.
    run_dir = tmp_path / "run"
    shutil.copytree(run, run_dir)
    last = run_dir / "checkpoints" / "last.pt"
    before = last.read_bytes()
    with _files_at_most(len(before) // 2):
        line = _error_line(capsys, "train", [*_train_args(run_dir, "train.iterations=2"),
                                             "--resume"])
    assert line == f"focused-stereo train: error: {last}: File too large"
    assert last.read_bytes() == before
    assert _no_temporaries(run_dir)


def test_a_full_disk_says_what_to_do(tmp_path, capsys, monkeypatch):
    save = torch.save

    def full_disk_save(obj, file):
        if isinstance(file, io.BytesIO):  # the payload, serialised in memory
            return save(obj, file)
        try:
            raise OSError(errno.ENOSPC, "No space left on device")
        except OSError:  # what torch's zip writer raises while handling it
            raise RuntimeError("[enforce fail at inline_container.cc:672] . unexpected pos") \
                from None

    monkeypatch.setattr(torch, "save", full_disk_save)
    line = _error_line(capsys, "train", _train_args(tmp_path / "r"))
    last = tmp_path / "r" / "checkpoints" / "last.pt"
    assert line == (f"focused-stereo train: error: {last}: No space left on device; free some "
                    "space or choose another folder")
    assert _no_temporaries(tmp_path)


def test_an_evaluation_that_cannot_stage_names_its_output_folder(run, tmp_path, capsys,
                                                               monkeypatch):
    import tempfile

    def refused(prefix, dir):
        raise PermissionError(errno.EACCES, "Permission denied", f"{dir}/{prefix}k2j4h1x0")

    monkeypatch.setattr(tempfile, "mkdtemp", refused)
    out = tmp_path / "eval"
    line = _error_line(capsys, "evaluate", [
        "evaluate", "--checkpoint", str(run / "checkpoints" / "last.pt"), "--dataset",
        "flying-shapes", "--limit", "1", "--out", str(out), "--no-progress"])
    assert line == (f"focused-stereo evaluate: error: {out}: Permission denied; check its "
                    "permissions or choose another path")


def test_a_failing_config_or_prediction_write_keeps_the_complete_file(run, tmp_path, capsys):
    run_dir = tmp_path / "run"
    shutil.copytree(run, run_dir)
    config = run_dir / "config.yaml"
    before = config.read_bytes()
    with _files_at_most(len(before) // 2):  # the resume rewrites config.yaml first
        line = _error_line(capsys, "train", [*_train_args(run_dir, "train.iterations=2"),
                                             "--resume"])
    assert line == f"focused-stereo train: error: {config}: File too large"
    assert config.read_bytes() == before
    # predict into the folder of an earlier prediction: its files stay whole
    from PIL import Image

    for name in ("l.png", "r.png"):
        Image.new("RGB", (64, 32), "gray").save(tmp_path / name)
    predict = ["predict", "--checkpoint", str(run / "checkpoints" / "last.pt"),
               str(tmp_path / "l.png"), str(tmp_path / "r.png"), "--out", str(tmp_path / "o"),
               "--no-progress"]
    assert main(predict) == 0
    capsys.readouterr()
    written = {p: p.read_bytes() for p in (tmp_path / "o").iterdir()}
    with _files_at_most(100):
        line = _error_line(capsys, "predict", predict)
    assert line == f"focused-stereo predict: error: {tmp_path / 'o' / 'l_disparity.pfm'}: " \
                   "File too large"
    assert {p: p.read_bytes() for p in (tmp_path / "o").iterdir()} == written


@pytest.mark.parametrize("panels", [0, 1])
def test_a_failing_evaluation_write_names_the_output_not_the_staged_file(run, tmp_path, capsys,
                                                                       panels):
    # It named the file in the staging folder, ".evaluate-<random>/roc.png", which the clean-up
    # had removed by the time the error was printed.
    out = tmp_path / "eval"
    out.mkdir()
    (out / "report.md").write_text("earlier report")
    with _files_at_most(100):
        line = _error_line(capsys, "evaluate", [
            "evaluate", "--checkpoint", str(run / "checkpoints" / "last.pt"), "--dataset",
            "flying-shapes", "--limit", "1", "--panels", str(panels), "--out", str(out),
            "--no-progress"])
    written = out / "roc.png" if panels == 0 else out / "panels" / "0000_test_000000.png"
    assert line == f"focused-stereo evaluate: error: {written}: File too large"
    assert [p.name for p in out.iterdir()] == ["report.md"]
    assert (out / "report.md").read_text() == "earlier report"


def _left_by_a_killed_writer(*paths):
    """Files as a killed writer leaves them: older than the minute a live writer is given."""
    past = time.time() - 120
    for path in paths:
        path.write_text("partial")
        os.utime(path, (past, past))


def test_a_run_removes_what_a_killed_run_left_of_its_own_writes_only(tmp_path, capsys):
    # Only checkpoints/ was cleaned: a run killed while rewriting config.yaml or log.jsonl left
    # its temporary in the run folder for good. A user's file of that form stays.
    run_dir = tmp_path / "run"
    run_dir.mkdir()
    stale = [run_dir / ".config.yaml.k2_x9abc.tmp", run_dir / ".log.jsonl.q1w2e3r4.tmp"]
    kept = [run_dir / ".notes.20240101.tmp", run_dir / ".config.yaml.young123.tmp"]
    _left_by_a_killed_writer(*stale, kept[0])
    kept[1].write_text("partial")  # a live writer's, modified just now
    assert main(_train_args(run_dir)) == 0
    capsys.readouterr()
    assert [path for path in [*stale, *kept] if path.exists()] == kept


def test_an_evaluation_removes_the_staging_folders_of_killed_ones_only(run, tmp_path, capsys):
    # An evaluation killed (SIGKILL) before its clean-up left .evaluate-<random>/ in --out for
    # good. A live one holds a lock on its folder; one just made may not hold it yet.
    fcntl = pytest.importorskip("fcntl")
    out = tmp_path / "eval"
    folders = {name: out / name for name in (".evaluate-dead_k2j", ".evaluate-live_k2j",
                                             ".evaluate-youngk2j", ".evaluate-notes")}
    for folder in folders.values():
        folder.mkdir(parents=True)
        (folder / "roc.png").write_bytes(b"partial")
    past = time.time() - 120
    for name in (".evaluate-dead_k2j", ".evaluate-live_k2j", ".evaluate-notes"):
        os.utime(folders[name], (past, past))
    live = os.open(folders[".evaluate-live_k2j"], os.O_RDONLY)
    try:
        fcntl.flock(live, fcntl.LOCK_EX | fcntl.LOCK_NB)
        assert main(["evaluate", "--checkpoint", str(run / "checkpoints" / "last.pt"),
                     "--dataset", "flying-shapes", "--limit", "1", "--out", str(out),
                     "--no-progress"]) == 0
    finally:
        os.close(live)
    capsys.readouterr()
    assert sorted(p.name for p in out.glob(".evaluate-*")) == [
        ".evaluate-live_k2j", ".evaluate-notes", ".evaluate-youngk2j"]
    assert (out / "metrics.json").exists()


def test_predict_removes_what_a_killed_predict_left_of_its_own_files_only(run, tmp_path,
                                                                         capsys):
    from PIL import Image

    for name in ("l.png", "r.png"):
        Image.new("RGB", (64, 32), "gray").save(tmp_path / name)
    out = tmp_path / "o"
    out.mkdir()
    stale = [out / ".l_disparity.pfm.k2_x9abc.tmp", out / ".l_confidence.png.q1w2e3r4.tmp"]
    kept = [out / ".notes.20240101.tmp", out / ".l.png.k2_x9abc.tmp"]
    _left_by_a_killed_writer(*stale, *kept)
    assert main(["predict", "--checkpoint", str(run / "checkpoints" / "last.pt"),
                 str(tmp_path / "l.png"), str(tmp_path / "r.png"), "--out", str(out),
                 "--no-progress"]) == 0
    capsys.readouterr()
    assert [path for path in [*stale, *kept] if path.exists()] == kept
