"""Checkpoints: atomic writes, one-line errors for bad files, model loading, RNG round trip."""

import random

import numpy as np
import pytest
import torch
from focused_stereo.checkpoint import (
    atomic_save,
    capture_rng,
    load_model,
    read_checkpoint,
    restore_rng,
)
from focused_stereo.config import config_to_dict
from focused_stereo.errors import CheckpointError, UserError


def test_atomic_save_replaces_the_file_and_leaves_no_temporary(tmp_path):
    path = tmp_path / "sub" / "state.pt"
    atomic_save({"a": torch.ones(2)}, path)
    atomic_save({"a": torch.zeros(2)}, path)
    assert torch.equal(torch.load(path, weights_only=True)["a"], torch.zeros(2))
    assert [p.name for p in path.parent.iterdir()] == ["state.pt"]


def test_failed_save_keeps_the_previous_file(tmp_path):
    path = tmp_path / "state.pt"
    atomic_save({"a": torch.ones(2)}, path)
    with pytest.raises(Exception):  # noqa: B017 - pickling a lambda fails inside torch.save
        atomic_save({"a": lambda: None}, path)
    assert torch.equal(torch.load(path, weights_only=True)["a"], torch.ones(2))
    assert [p.name for p in tmp_path.iterdir()] == ["state.pt"]


def _one_line(error: Exception) -> str:
    message = str(error)
    assert "\n" not in message and isinstance(error, UserError)
    return message


def test_missing_checkpoint(tmp_path):
    with pytest.raises(CheckpointError) as info:
        load_model(tmp_path / "absent.pt")
    assert _one_line(info.value) == f"{tmp_path / 'absent.pt'}: checkpoint not found"


@pytest.mark.parametrize("damage", ["garbage", "truncated"])
def test_corrupt_checkpoint(straight_run, tmp_path, damage):
    _, result = straight_run
    path = tmp_path / "bad.pt"
    data = result.checkpoint.read_bytes()
    path.write_bytes(b"not a checkpoint at all" if damage == "garbage" else data[: len(data) // 2])
    with pytest.raises(CheckpointError) as info:
        load_model(path)
    message = _one_line(info.value)
    assert message.startswith(f"{path}: not a readable checkpoint")


def test_foreign_file_and_other_versions(tmp_path):
    path = tmp_path / "foreign.pt"
    torch.save({"state_dict": {}}, path)
    with pytest.raises(CheckpointError, match="not a focused-stereo checkpoint"):
        read_checkpoint(path)
    torch.save({"format": "focused-stereo-checkpoint", "version": 99}, path)
    with pytest.raises(CheckpointError, match="format version 99"):
        read_checkpoint(path)


def test_weights_for_another_model_configuration(straight_run, tmp_path):
    cfg, result = straight_run
    state = torch.load(result.checkpoint, weights_only=True)
    state["config"]["model"]["width"] = 0.125  # the stored weights no longer fit
    path = tmp_path / "edited.pt"
    torch.save(state, path)
    with pytest.raises(CheckpointError) as info:
        load_model(path)
    assert "made for another model configuration" in _one_line(info.value)
    assert str(path) in str(info.value)


def test_expected_configuration_is_checked(straight_run, tiny_config):
    cfg, result = straight_run
    model, _ = load_model(result.checkpoint, expected=cfg)
    assert model.confidence
    with pytest.raises(CheckpointError, match=r"loss\.name: 'focused-l1' -> 'l1'"):
        load_model(result.checkpoint, expected=tiny_config("loss.name=l1"))
    with pytest.raises(CheckpointError, match=r"model\.max_displacement: 4 -> 8"):
        load_model(result.checkpoint, expected=tiny_config("model.max_displacement=8"))


def test_checkpoint_holds_everything_a_resume_needs(straight_run):
    cfg, result = straight_run
    state = read_checkpoint(result.checkpoint)
    assert state["config"] == cfg and state["step"] == 4
    assert state["data"] == {"seed": 0, "epoch": 1, "batch": 1, "world_size": 1}
    assert set(state["rng"]) == {"python", "numpy", "torch", "cuda"}
    assert state["optimizer"]["state"] and state["scheduler"]["last_epoch"] == 4
    assert config_to_dict(state["config"]) == config_to_dict(cfg)


def test_rng_states_round_trip():
    state = capture_rng()
    expected = (random.random(), np.random.random(), torch.rand(3))  # noqa: NPY002
    random.random(), np.random.random(), torch.rand(5)  # noqa: NPY002 - move every stream on
    restore_rng(state)
    again = (random.random(), np.random.random(), torch.rand(3))  # noqa: NPY002
    assert expected[:2] == again[:2] and torch.equal(expected[2], again[2])
