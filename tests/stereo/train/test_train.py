"""The training loop: run folder, exact resume (in-process and after a kill), failure modes."""

import json
import math
import os
import random
import signal
import subprocess
import sys

import numpy as np
import pytest
import torch
from focused_stereo.data.flying_shapes import FlyingShapes
from focused_stereo.errors import CheckpointError, DeviceError, TrainingError, UserError
from focused_stereo.models import Prediction
from focused_stereo.training.build import build_dataset, build_loss
from focused_stereo.training.checkpoint import load_model, read_checkpoint
from focused_stereo.training.config import load_config, save_config
from focused_stereo.training.distributed import init_distributed
from focused_stereo.training.train import _Trainer, rank_weights, train, weights_at
from torch.utils.data import DistributedSampler, default_collate

from focused_loss.metrics import RegressionEvaluator


def assert_same_state(path_a, path_b):
    """Model weights, optimiser moments and scheduler of two checkpoints are bit-identical."""
    a, b = read_checkpoint(path_a), read_checkpoint(path_b)
    assert a["step"] == b["step"]
    assert a["model"].keys() == b["model"].keys()
    for key in a["model"]:
        assert torch.equal(a["model"][key], b["model"][key]), key
    moments = zip(a["optimizer"]["state"].values(), b["optimizer"]["state"].values(), strict=True)
    for state_a, state_b in moments:
        assert torch.equal(state_a["exp_avg"], state_b["exp_avg"])
        assert torch.equal(state_a["exp_avg_sq"], state_b["exp_avg_sq"])
    assert a["scheduler"] == b["scheduler"]


def test_run_folder_holds_config_log_and_checkpoints(straight_run):
    cfg, result = straight_run
    run_dir = result.run_dir
    assert result.step == 4 and result.checkpoint == run_dir / "checkpoints" / "last.pt"
    assert load_config(run_dir / "config.yaml") == cfg
    records = [json.loads(line) for line in (run_dir / "log.jsonl").read_text().splitlines()]
    train_records = [r for r in records if r["kind"] == "train"]
    assert [r["step"] for r in train_records] == [1, 2, 3, 4]
    assert all(r["loss"] > 0 and r["epe"] >= 0 for r in train_records)
    # Milestone at step 2 halves the learning rate (cpu-small's optim.lr_decay is 0.5).
    # each step's own rate: the milestone at step 2 decays it from the third step on
    assert [r["lr"] for r in train_records] == [1e-3, 1e-3, 5e-4, 5e-4]
    (val,) = [r for r in records if r["kind"] == "val"]
    assert val["step"] == 4 and val == {"kind": "val", "step": 4, **result.metrics}
    assert set(result.metrics) == {"epe", "bad1", "bad3", "bad5", "auc_avr", "auc_opt", "ratio"}
    snapshots = sorted(p.name for p in (run_dir / "checkpoints").iterdir())
    assert snapshots == ["last.pt", "step_0000002.pt", "step_0000004.pt"]
    assert read_checkpoint(run_dir / "checkpoints" / "step_0000002.pt")["step"] == 2


def test_final_checkpoint_loads_as_an_eval_model(straight_run):
    cfg, result = straight_run
    model, loaded_cfg = load_model(result.checkpoint)
    assert loaded_cfg == cfg and not model.training
    prediction = model(torch.rand(1, 3, 64, 64), torch.rand(1, 3, 64, 64))
    assert isinstance(prediction, Prediction) and prediction.confidence is not None


def test_resume_in_process_gives_the_same_weights(straight_run, tiny_config, tmp_path):
    cfg, result = straight_run
    half = tiny_config("data.length=6", "train.keep_checkpoints=5", "train.iterations=2")
    train(half, tmp_path, progress=False)
    resumed = train(cfg, tmp_path, resume=True, progress=False)
    assert resumed.step == 4
    assert_same_state(resumed.checkpoint, result.checkpoint)
    steps = [json.loads(line)["step"] for line in (tmp_path / "log.jsonl").read_text().splitlines()]
    assert steps == [1, 2, 2, 2, 3, 4, 4]  # train 1-2, val 2, resume 2, train 3-4, val 4


def test_resume_drops_a_log_record_cut_short(straight_run, tmp_path):
    # A process killed, or a disk filled, while it appended a record leaves half a line; the
    # resume read it as JSON and failed with a traceback.
    cfg, result = straight_run
    (tmp_path / "checkpoints").mkdir()
    (tmp_path / "checkpoints" / "last.pt").write_bytes(
        (result.checkpoint.parent / "step_0000002.pt").read_bytes())
    log = (result.run_dir / "log.jsonl").read_text().splitlines()
    kept = "".join(line + "\n" for line in log if json.loads(line)["step"] <= 2)
    (tmp_path / "log.jsonl").write_text(kept + '{"kind": "train", "step": 3, "lo')
    assert train(cfg, tmp_path, resume=True, progress=False).step == 4
    steps = [json.loads(line)["step"] for line in (tmp_path / "log.jsonl").read_text().splitlines()]
    assert steps == [1, 2, 2, 3, 4, 4]  # train 1-2, resume 2, train 3-4, val 4
    # A damaged line before the last is not a torn append: named, not guessed at.
    (tmp_path / "log.jsonl").write_text(kept.replace('"kind"', "kind", 1))
    with pytest.raises(UserError, match=r"log.jsonl, line 1: not a JSON record .*remove the"):
        train(cfg, tmp_path, resume=True, progress=False)


def _seed_global_generators(seed):
    random.seed(seed)
    np.random.seed(seed)  # noqa: NPY002  (the legacy global generator a checkpoint saves)
    torch.manual_seed(seed)


def _global_generator_states():
    return random.getstate(), np.random.get_state(), torch.get_rng_state()  # noqa: NPY002


def test_resume_leaves_the_global_rng_as_an_uninterrupted_run(tiny_config, tmp_path):
    """Checkpoints save the global generators; nothing in training draws from them (the data
    loaders have generators of their own), so a resumed run ends where a straight one does. The
    Python and NumPy generators come from the checkpoint, not from whatever the resuming process
    left in them (training reseeds torch alone)."""
    cfg = tiny_config("data.length=6")
    _seed_global_generators(0)
    train(cfg, tmp_path / "straight", progress=False)
    python, numpy, torch_state = _global_generator_states()
    _seed_global_generators(0)
    train(tiny_config("data.length=6", "train.iterations=2"), tmp_path / "resumed", progress=False)
    _seed_global_generators(999)
    train(cfg, tmp_path / "resumed", resume=True, progress=False)
    resumed_python, resumed_numpy, resumed_torch = _global_generator_states()
    assert resumed_python == python
    assert resumed_numpy[0] == numpy[0] and np.array_equal(resumed_numpy[1], numpy[1])
    assert resumed_numpy[2:] == numpy[2:]
    assert torch.equal(resumed_torch, torch_state)


KILL_AFTER_CHECKPOINT = """
import os, signal, sys
import focused_stereo.training.train as training
from focused_stereo.training.config import load_config

real_save = training.atomic_save

def save_then_die(state, path):
    real_save(state, path)
    if state["step"] == int(sys.argv[3]):
        os.kill(os.getpid(), signal.SIGKILL)  # no clean-up: as if the machine went away

training.atomic_save = save_then_die
training.train(load_config(sys.argv[1]), sys.argv[2], progress=False)
"""


def test_resume_after_a_killed_process_gives_the_same_weights(straight_run, tmp_path):
    cfg, result = straight_run
    config_path = tmp_path / "cfg.yaml"
    save_config(cfg, config_path)
    script = tmp_path / "killed.py"
    script.write_text(KILL_AFTER_CHECKPOINT)
    run_dir = tmp_path / "run"
    # Bit-identical CPU results need the same number of intra-op threads in both processes.
    env = {**os.environ, "OMP_NUM_THREADS": str(torch.get_num_threads())}
    process = subprocess.run(
        [sys.executable, str(script), str(config_path), str(run_dir), "2"],
        env=env,
        capture_output=True,
        text=True,
        timeout=120,
    )
    assert process.returncode == -signal.SIGKILL, process.stderr[-2000:]
    assert read_checkpoint(run_dir / "checkpoints" / "last.pt")["step"] == 2
    resumed = train(cfg, run_dir, resume=True, progress=False)
    assert_same_state(resumed.checkpoint, result.checkpoint)


def test_resuming_a_finished_run_changes_nothing(straight_run, tmp_path):
    cfg, result = straight_run
    copy = tmp_path / "copy"
    (copy / "checkpoints").mkdir(parents=True)
    (copy / "checkpoints" / "last.pt").write_bytes(result.checkpoint.read_bytes())
    again = train(cfg, copy, resume=True, progress=False)
    assert again.step == 4 and again.metrics == result.metrics
    assert_same_state(again.checkpoint, result.checkpoint)


def _val_steps(run_dir):
    records = map(json.loads, (run_dir / "log.jsonl").read_text().splitlines())
    return [r["step"] for r in records if r["kind"] == "val"]


def test_a_run_killed_in_its_final_validation_validates_again_on_resume(tiny_config, tmp_path,
                                                                        monkeypatch):
    # The last step is a checkpoint step (6) but not a validation step (4): the checkpoint of
    # step 6 holds the metrics of step 4 when the final validation is killed.
    cfg = tiny_config("data.length=6", "train.iterations=6", "train.ckpt_every=3",
                      "train.val_every=4")
    straight = train(cfg, tmp_path / "straight", progress=False)
    assert _val_steps(tmp_path / "straight") == [4, 6]
    validate = _Trainer.validate

    def killed_at_the_end(self):
        if self.step == 6:
            raise KeyboardInterrupt("killed in the final validation")
        return validate(self)

    monkeypatch.setattr(_Trainer, "validate", killed_at_the_end)
    with pytest.raises(KeyboardInterrupt):
        train(cfg, tmp_path / "killed", progress=False)
    monkeypatch.undo()
    killed = read_checkpoint(tmp_path / "killed" / "checkpoints" / "last.pt")
    resumed = train(cfg, tmp_path / "killed", resume=True, progress=False)
    assert _val_steps(tmp_path / "killed") == [4, 6]
    assert resumed.metrics == straight.metrics
    final = read_checkpoint(resumed.checkpoint)
    assert final["metrics"] == straight.metrics
    assert (killed["metrics_step"], final["metrics_step"]) == (4, 6)


def _train_records(run_dir):
    records = map(json.loads, (run_dir / "log.jsonl").read_text().splitlines())
    return {r["step"]: (r["loss"], r["epe"]) for r in records if r["kind"] == "train"}


def test_the_first_record_after_a_resume_is_the_uninterrupted_runs(tiny_config, tmp_path):
    # Records average log_every steps; a resume at step 3 must carry step 3 into record 4.
    common = ("data.length=6", "train.log_every=2", "train.ckpt_every=0")
    train(tiny_config(*common), tmp_path / "straight", progress=False)
    train(tiny_config(*common, "train.iterations=3"), tmp_path / "resumed", progress=False)
    train(tiny_config(*common), tmp_path / "resumed", resume=True, progress=False)
    straight, resumed = _train_records(tmp_path / "straight"), _train_records(tmp_path / "resumed")
    assert sorted(straight) == sorted(resumed) == [2, 4]
    assert resumed == straight


def test_a_resume_may_change_the_validation_samples_and_validates_again(straight_run, tiny_config,
                                                                         tmp_path):
    cfg, result = straight_run
    copy = tmp_path / "copy"
    (copy / "checkpoints").mkdir(parents=True)
    (copy / "checkpoints" / "last.pt").write_bytes(result.checkpoint.read_bytes())
    more = tiny_config("data.length=6", "train.keep_checkpoints=5", "data.val_length=3")
    again = train(more, copy, resume=True, progress=False)
    assert again.step == 4
    assert_same_state(again.checkpoint, result.checkpoint)  # nothing trained again
    records = [json.loads(line) for line in (copy / "log.jsonl").read_text().splitlines()]
    assert [(r["kind"], r["step"]) for r in records] == [("resume", 4), ("val", 4)]
    assert again.metrics != result.metrics  # validated on three scenes instead of two
    assert read_checkpoint(again.checkpoint)["metrics"] == again.metrics


def test_the_validation_split_changes_what_is_monitored_not_the_weights(straight_run,
                                                                       tiny_config, tmp_path):
    cfg, result = straight_run  # FlyingShapes' "val" scenes, validated at the end
    on_test = tiny_config("data.length=6", "train.keep_checkpoints=5", "data.val_split=test",
                          "train.val_every=1")
    again = train(on_test, tmp_path, progress=False)
    assert _val_steps(tmp_path) == [1, 2, 3, 4]
    assert_same_state(again.checkpoint, result.checkpoint)
    assert again.metrics != result.metrics


def test_validation_metrics_are_pooled_over_the_pixels_of_all_images(tiny_config, sparse_kitti,
                                                                     tmp_path):
    sparse_kitti(tmp_path / "kitti", count=4)
    cfg = tiny_config("data.dataset=kitti2015", f"data.root={tmp_path / 'kitti'}",
                      "data.train_split=training", "data.holdout=2", "train.iterations=1",
                      "train.ckpt_every=0")
    result = train(cfg, tmp_path / "run", progress=False)
    model, _ = load_model(result.checkpoint)
    model.eval()
    expected = RegressionEvaluator()
    counts = []
    with torch.no_grad():
        for sample in build_dataset(cfg, "val"):  # the held-out pairs, 50 % and 70 % valid
            prediction = model(sample.left[None], sample.right[None])
            expected.update(prediction.disparity, sample.disparity[None], sample.valid[None])
            counts.append(int(sample.valid.sum()))
    expected = expected.compute()
    assert len(counts) == 2 and counts[0] < counts[1]
    assert abs(expected["epe"] - expected["epe_per_image"]) > 1e-3  # the reductions differ here
    for key in ("epe", "bad1", "bad3", "bad5"):
        assert result.metrics[key] == pytest.approx(expected[key], rel=1e-5), key


def test_non_finite_loss_stops_with_the_step_and_keeps_the_last_checkpoint(tiny_config, tmp_path):
    # From the milestone at step 2 on, the learning rate is 1e27: the weights blow up.
    cfg = tiny_config("optim.lr_decay=1e30", "train.iterations=8", "train.keep_checkpoints=0")
    with pytest.raises(TrainingError, match=r"non-finite (loss|weights).* step \d+") as info:
        train(cfg, tmp_path, progress=False)
    assert "\n" not in str(info.value)
    assert f"the last good checkpoint {tmp_path / 'checkpoints' / 'last.pt'} is kept" in str(
        info.value
    )
    state = read_checkpoint(tmp_path / "checkpoints" / "last.pt")
    assert state["step"] == 2
    assert all(torch.isfinite(v).all() for v in state["model"].values())
    assert [p.name for p in (tmp_path / "checkpoints").iterdir()] == ["last.pt"]  # no temp files


@pytest.mark.parametrize("clip", ["null", "1.0"])
@pytest.mark.parametrize("bad", [math.inf, math.nan])
def test_non_finite_gradient_of_a_finite_loss_stops_before_the_step(clip, bad, tiny_config,
                                                                    tmp_path):
    trainer = _Trainer(tiny_config(f"optim.clip_grad_norm={clip}"), tmp_path,
                       init_distributed("cpu"), progress=False)
    first = next(trainer.model.parameters())
    first.register_hook(lambda grad: grad * bad)
    before = {k: v.clone() for k, v in trainer.model.state_dict().items()}
    batch = default_collate([trainer.train_set[0], trainer.train_set[1]])
    with pytest.raises(TrainingError, match=r"non-finite gradient \(norm (inf|nan)\) at step 1, "
                                            r"with a finite loss"):
        trainer._train_step(batch)
    after = trainer.model.state_dict()
    assert all(torch.equal(before[k], after[k]) for k in before)  # Adam never took the step


def test_existing_run_is_not_overwritten(straight_run, tmp_path):
    cfg, result = straight_run
    before = result.checkpoint.read_bytes()
    with pytest.raises(UserError, match="already holds a run"):
        train(cfg, result.run_dir, progress=False)
    assert result.checkpoint.read_bytes() == before


def test_resume_refuses_another_configuration(straight_run, tiny_config):
    cfg, result = straight_run
    other = tiny_config("data.length=6", "loss.gamma=0.0")
    with pytest.raises(CheckpointError, match=r"loss\.gamma: 1\.0 -> 0\.0"):
        train(other, result.run_dir, resume=True, progress=False)


@pytest.mark.parametrize(
    ("override", "named"),
    [
        ("train.seed=1", r"train\.seed: 0 -> 1"),
        ("train.batch_size=3", r"train\.batch_size: 2 -> 3"),
        ("optim.lr=0.01", r"optim\.lr: 0\.001 -> 0\.01"),
    ],
)
def test_resume_refuses_another_seed_batch_or_optimiser(straight_run, tiny_config, override,
                                                        named):
    # Each changes what the remaining steps compute (data order, batches, updates).
    cfg, result = straight_run
    other = tiny_config("data.length=6", "train.keep_checkpoints=5", override)
    with pytest.raises(CheckpointError, match=named):
        train(other, result.run_dir, resume=True, progress=False)


def test_resume_without_checkpoint(tiny_config, tmp_path):
    with pytest.raises(CheckpointError, match="checkpoint not found"):
        train(tiny_config(), tmp_path, resume=True, progress=False)
    assert not (tmp_path / "log.jsonl").exists()


def test_bad_dataset_root_writes_nothing(tiny_config, tmp_path):
    cfg = tiny_config("data.dataset=flyingthings3d", f"data.root={tmp_path / 'nowhere'}")
    with pytest.raises(FileNotFoundError, match="does not exist"):
        train(cfg, tmp_path / "run", progress=False)
    assert not (tmp_path / "run").exists()


def test_fine_tuning_starts_from_a_baseline_checkpoint(tiny_config, tmp_path):
    baseline = train(
        tiny_config("loss.name=l1", "train.iterations=1"), tmp_path / "l1", progress=False
    )
    focused = tiny_config("train.iterations=0", f"train.init_from={baseline.checkpoint}")
    result = train(focused, tmp_path / "focused", progress=False)
    source, target = read_checkpoint(baseline.checkpoint), read_checkpoint(result.checkpoint)
    assert any(k.startswith("confidence_heads.") for k in target["model"])
    for key, value in source["model"].items():
        assert torch.equal(value, target["model"][key]), key
    wider = tiny_config("model.width=0.125", f"train.init_from={baseline.checkpoint}")
    with pytest.raises(CheckpointError, match=r"model\.width: 0\.0625 -> 0\.125"):
        train(wider, tmp_path / "wider", progress=False)
    # A model without heads may start heads of any shape; one with heads must match them.
    paper_heads = tiny_config("train.iterations=0", "model.confidence_hidden=0",
                              f"train.init_from={baseline.checkpoint}")
    paper = train(paper_heads, tmp_path / "paper-heads", progress=False)
    other_heads = tiny_config("train.iterations=0", f"train.init_from={paper.checkpoint}")
    with pytest.raises(CheckpointError, match=r"model\.confidence_hidden: 0 -> 32"):
        train(other_heads, tmp_path / "other-heads", progress=False)


def test_weight_schedule_lookup():
    schedule = [(0, [1.0, 0.5]), (10, [1.0, 0.25]), (20, [1.0, 0.0])]
    assert weights_at(schedule, 0) == [1.0, 0.5]
    assert weights_at(schedule, 9) == [1.0, 0.5]
    assert weights_at(schedule, 10) == [1.0, 0.25]
    assert weights_at(schedule, 10_000) == [1.0, 0.0]


def test_per_process_losses_average_to_the_global_mean(tiny_config):
    """Two simulated processes with different numbers of valid pixels: the mean of their
    gradients under rank_weights equals the gradient of the global-batch mean loss."""
    cfg = tiny_config("loss.name=focused-l1", "loss.gamma=0.5")
    generator = torch.Generator().manual_seed(0)
    sizes = [(64 >> s, 64 >> s) for s in range(7)]
    scheduled = [1.0, 0.5, 0.25, 0.125, 0.1, 0.1, 0.1]
    preds = [torch.randn(4, 1, *s, generator=generator, requires_grad=True) for s in sizes]
    logits = [torch.randn(4, 1, *s, generator=generator, requires_grad=True) for s in sizes]
    target = torch.rand(4, 1, 64, 64, generator=generator) * 4
    valid = torch.rand(4, 1, 64, 64, generator=generator) < 0.5
    valid[2:] &= torch.rand(2, 1, 64, 64, generator=generator) < 0.01  # process 1: much sparser

    mean_loss = build_loss(cfg, reduction="mean")
    mean_loss.weights = scheduled
    reference = torch.autograd.grad(
        mean_loss(preds, target, logits=logits, mask=valid), [*preds, *logits]
    )

    # As the trainer does: each process's summed per-scale terms, and the valid pixels of every
    # scale over both processes (what the trainer all-reduces).
    summed = build_loss(cfg, reduction="sum")
    halves = [slice(0, 2), slice(2, 4)]
    terms = [
        summed.terms([p[h] for p in preds], target[h], logits=[c[h] for c in logits], mask=valid[h])
        for h in halves
    ]
    counts = [sum(float(part[s].mask.sum()) for part in terms) for s in range(len(sizes))]
    weights = rank_weights(scheduled, counts, world_size=2)
    gradients = [
        torch.autograd.grad(summed.combine(part, weights), [*preds, *logits]) for part in terms
    ]
    for rank0, rank1, expected in zip(*gradients, reference, strict=True):
        torch.testing.assert_close((rank0 + rank1) / 2, expected, rtol=1e-5, atol=1e-8)


def test_channels_last_and_progress_bar_and_amp_request_on_cpu(
    straight_run, tiny_config, tmp_path, capsys
):
    _, reference = straight_run
    cfg = tiny_config("data.length=6", "train.channels_last=true", "train.amp=true")
    with pytest.warns(UserWarning, match="train.amp applies to CUDA only"):
        result = train(cfg, tmp_path, progress=True)
    assert "train" in capsys.readouterr().err  # the bar
    # Same computation in another memory layout: equal up to summation order.
    a, b = read_checkpoint(result.checkpoint), read_checkpoint(reference.checkpoint)
    for key, value in b["model"].items():
        torch.testing.assert_close(a["model"][key], value, rtol=1e-3, atol=1e-5, msg=key)


def test_validation_under_amp_measures_the_float32_model(tiny_config, tmp_path):
    # AMP applies to CUDA only; forced here with the CPU's bfloat16 autocast, which rounds the
    # confidences as a GPU's would (a few hundred distinct values an image, whose ties move AUC).
    trainer = _Trainer(tiny_config("data.val_length=4"), tmp_path, init_distributed("cpu"),
                       progress=False)
    reference = trainer.validate()
    trainer.amp, trainer.amp_dtype = True, torch.bfloat16
    assert trainer.validate() == reference


def test_cuda_device_without_a_gpu_is_a_device_error(tiny_config, tmp_path, monkeypatch):
    monkeypatch.setattr(torch.cuda, "is_available", lambda: False)
    with pytest.raises(DeviceError, match="train.device is 'cuda' but no CUDA device is available"):
        train(tiny_config("train.device=cuda"), tmp_path, progress=False)
    assert not any(tmp_path.iterdir())


def test_dataloader_workers_do_not_change_the_run(tiny_config, tmp_path):
    # With random crops and colours: without augmentation, a worker that drew it from its own
    # global generator instead of the sample's would go unnoticed.
    augmented = ("data.length=6", "train.iterations=2", "data.crop=[48, 48]",
                 "data.photometric=true")
    results = [train(tiny_config(*augmented, f"train.workers={workers}"),
                     tmp_path / str(workers), progress=False) for workers in (0, 2)]
    assert_same_state(results[0].checkpoint, results[1].checkpoint)


@pytest.mark.parametrize("resumed_at", [None, 2])
def test_each_step_trains_its_batch_of_the_permutation_of_its_epoch(tiny_config, tmp_path,
                                                                    monkeypatch, resumed_at):
    """Step t trains batch t mod E of epoch t // E (the module docstring's data stream), each
    sample augmented for that epoch, in a run resumed mid-epoch as in a straight one."""
    cfg = tiny_config("data.length=6", "train.iterations=5", "train.ckpt_every=0",
                      "data.crop=[48, 48]")  # 3 batches of 2 an epoch: steps 4 and 5 in epoch 1
    if resumed_at is not None:
        train(tiny_config("data.length=6", f"train.iterations={resumed_at}",
                          "train.ckpt_every=0", "data.crop=[48, 48]"), tmp_path, progress=False)
    loaded = []
    read = FlyingShapes.__getitem__

    def recording_read(self, index):
        if self.split == "train":
            loaded.append((index, self.epoch))
        return read(self, index)

    monkeypatch.setattr(FlyingShapes, "__getitem__", recording_read)
    train(cfg, tmp_path, resume=resumed_at is not None, progress=False)

    orders = []
    for epoch in (0, 1):
        sampler = DistributedSampler(range(6), num_replicas=1, rank=0, seed=cfg.train.seed)
        sampler.set_epoch(epoch)
        orders.append(list(sampler))
    assert orders[0] != orders[1]  # else a missed set_epoch would pass
    stream = [(index, 0) for index in orders[0]] + [(index, 1) for index in orders[1][:4]]
    assert loaded == stream[2 * (resumed_at or 0):]


class _RecordingWriter:
    """Stands in for ``torch.utils.tensorboard.SummaryWriter`` (TensorBoard is optional and not
    a test dependency): records what training writes."""

    instances: list["_RecordingWriter"] = []

    def __init__(self, log_dir, purge_step=None):
        self.log_dir, self.purge_step, self.scalars, self.closed = log_dir, purge_step, [], False
        self.instances.append(self)

    def add_scalar(self, tag, value, step):
        self.scalars.append((tag, value, step))

    def close(self):
        self.closed = True


def test_tensorboard_gets_every_logged_scalar_when_installed(tiny_config, tmp_path, monkeypatch):
    fake = type(sys)("torch.utils.tensorboard")
    fake.SummaryWriter = _RecordingWriter
    monkeypatch.setitem(sys.modules, "torch.utils.tensorboard", fake)
    monkeypatch.setattr(_RecordingWriter, "instances", [])
    result = train(tiny_config("train.iterations=2"), tmp_path, progress=False)

    (writer,) = _RecordingWriter.instances
    assert writer.log_dir == str(result.run_dir / "tensorboard") and writer.closed
    # Written out by hand: the numbers of each log record (two training steps, then the final
    # validation of a confidence model), under "<kind>/<key>" at the record's step.
    train_keys = ["epe", "epoch", "loss", "lr", "steps_per_s"]
    val_keys = ["auc_avr", "auc_opt", "bad1", "bad3", "bad5", "epe", "ratio"]
    expected = sorted(
        [(f"train/{key}", step) for step in (1, 2) for key in train_keys]
        + [(f"val/{key}", 2) for key in val_keys]
    )
    assert sorted((tag, step) for tag, _, step in writer.scalars) == expected
    records = {
        (record["kind"], record["step"]): record
        for record in map(json.loads, (result.run_dir / "log.jsonl").read_text().splitlines())
    }
    for tag, value, step in writer.scalars:
        kind, key = tag.split("/")
        assert value == records[kind, step][key], tag
    assert writer.purge_step is None


def test_a_resumed_run_drops_the_tensorboard_events_it_redoes(straight_run, tmp_path,
                                                              monkeypatch):
    fake = type(sys)("torch.utils.tensorboard")
    fake.SummaryWriter = _RecordingWriter
    monkeypatch.setitem(sys.modules, "torch.utils.tensorboard", fake)
    monkeypatch.setattr(_RecordingWriter, "instances", [])
    cfg, result = straight_run
    copy = tmp_path / "copy"
    (copy / "checkpoints").mkdir(parents=True)
    # resumed at step 2, it redoes steps 3 and 4, whose events the folder may already hold
    (copy / "checkpoints" / "last.pt").write_bytes(
        (result.checkpoint.parent / "step_0000002.pt").read_bytes())
    train(cfg, copy, resume=True, progress=False)
    (writer,) = _RecordingWriter.instances
    assert writer.purge_step == 3
    assert min(step for _, _, step in writer.scalars) == 3
