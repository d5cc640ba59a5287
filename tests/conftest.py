"""Suite-wide test settings."""

import os

import torch
from hypothesis import settings

# Derandomised hypothesis: a CI failure reproduces locally, and no run depends on the wall clock.
settings.register_profile("default", deadline=None, derandomize=True, max_examples=50)
settings.register_profile("thorough", deadline=None, max_examples=500)
settings.load_profile(os.environ.get("HYPOTHESIS_PROFILE", "default"))

# CI has 2 cores; intra-op threads beyond that only add contention.
torch.set_num_threads(min(2, torch.get_num_threads()))
