"""Shared fixtures of the evaluation tests."""

from collections.abc import Callable

import pytest
import torch
from focused_stereo.evaluation import evaluate as evaluate_module
from focused_stereo.models import Prediction
from focused_stereo.training.config import load_config


class StubNetwork(torch.nn.Module):
    """A stand-in network that predicts the fixed ``disparity`` (and ``confidence``)."""

    def __init__(self, disparity, confidence=None):
        super().__init__()
        self.disparity, self.confidence = disparity, confidence

    def forward(self, left, right):
        return Prediction(self.disparity, self.confidence)


@pytest.fixture
def stub_checkpoints(monkeypatch) -> Callable[[dict], None]:
    """``stub_checkpoints({"m.pt": (disparity, confidence)})``: from then on evaluate() loads,
    for each path, a network that predicts these fixed maps (confidence None: a baseline, whose
    configuration is the L1 loss's), so that its metrics can be checked without training."""

    def install(networks: dict) -> None:
        def load_model(path, map_location=None):
            disparity, confidence = networks[str(path)]
            loss = "l1" if confidence is None else "focused-l1"
            cfg = load_config("cpu-small", overrides=[f"loss.name={loss}"])
            return StubNetwork(disparity, confidence), cfg

        monkeypatch.setattr(evaluate_module, "load_model", load_model)

    return install
