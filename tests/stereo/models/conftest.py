"""Settings for the model tests."""

import pytest
import torch


@pytest.fixture(autouse=True)
def single_intra_op_thread():
    # These tests run many small kernels; on a shared 2-core machine, two OpenMP threads spend
    # their time spin-waiting on each other (measured 10x slower under load than one thread).
    previous = torch.get_num_threads()
    torch.set_num_threads(1)
    yield
    torch.set_num_threads(previous)
