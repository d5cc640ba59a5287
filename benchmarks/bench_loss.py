"""Forward+backward time and memory saved for backward of FocusedL1 against baselines.

Run: ``python benchmarks/bench_loss.py [--repeats N] [--shape B C H W]``. All losses run side by
side in one process on the same inputs; ratios are relative to ``F.l1_loss`` (no mask).
"""

from __future__ import annotations

import argparse
import platform
import subprocess
import time

import torch
import torch.nn.functional as F
from torch import nn

from focused_loss import FocusedL1, LinearVariance, PowerPrior


def naive_focused_l1(pred, target, logits, mask, k=4.0, a=5.0, gamma=1.0):
    """The loss written as a plain composition of torch ops, differentiated by autograd."""
    c = torch.sigmoid(logits)
    b = a - k * c
    per_pixel = (pred - target).abs() / b + torch.log(b) - gamma * F.logsigmoid(logits)
    weight = mask.to(pred.dtype)
    return (per_pixel * weight).sum() / weight.sum()


def saved_bytes(fn) -> int:
    """Bytes of distinct tensors autograd saves for backward while running ``fn``."""
    seen: dict[int, int] = {}

    def pack(t):
        storage = t.untyped_storage()
        seen[storage.data_ptr()] = storage.nbytes()
        return t

    with torch.autograd.graph.saved_tensors_hooks(pack, lambda t: t):
        out = fn()
    del out
    return sum(seen.values())


def time_fwd_bwd(fn, leaves) -> float:
    """Seconds of one forward + backward."""
    for leaf in leaves:
        leaf.grad = None
    start = time.perf_counter()
    fn().backward()
    return time.perf_counter() - start


def cpu_model() -> str:
    try:
        out = subprocess.run(["lscpu"], capture_output=True, text=True, check=True).stdout
    except (OSError, subprocess.CalledProcessError):
        return platform.processor() or "unknown"
    for line in out.splitlines():
        if line.startswith("Model name"):
            return line.split(":", 1)[1].strip()
    return "unknown"


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__)
    parser.add_argument("--repeats", type=int, default=15)
    parser.add_argument("--shape", type=int, nargs=4, default=(8, 1, 384, 768))
    parser.add_argument("--threads", type=int, default=None, help="torch intra-op threads")
    args = parser.parse_args()
    if args.threads is not None:
        torch.set_num_threads(args.threads)

    gen = torch.Generator().manual_seed(0)
    shape = tuple(args.shape)
    pred = torch.randn(shape, generator=gen).mul_(10).requires_grad_(True)
    logits = torch.randn(shape, generator=gen).requires_grad_(True)
    var = torch.rand(shape, generator=gen).add_(0.5).requires_grad_(True)
    target = torch.randn(shape, generator=gen).mul_(10)
    mask = torch.rand(shape, generator=gen) > 0.2
    focused = FocusedL1(variance=LinearVariance(k=4.0, a=5.0), prior=PowerPrior(gamma=1.0))
    gaussian = nn.GaussianNLLLoss()

    cases = {
        "F.l1_loss (no mask)": (lambda: F.l1_loss(pred, target), [pred]),
        "FocusedL1 (logits, mask)": (
            lambda: focused(pred, target, logits=logits, mask=mask), [pred, logits]),
        "FocusedL1 (logits, no mask)": (
            lambda: focused(pred, target, logits=logits), [pred, logits]),
        "naive torch ops (logits, mask)": (
            lambda: naive_focused_l1(pred, target, logits, mask), [pred, logits]),
        "nn.GaussianNLLLoss (no mask)": (lambda: gaussian(pred, target, var), [pred, var]),
    }
    map_bytes = pred.numel() * pred.element_size()
    print(f"machine: {cpu_model()}, torch {torch.__version__}, "
          f"{torch.get_num_threads()} threads, shape {shape} float32")
    # Interleave the cases round by round so that load from other processes hits all alike;
    # report the minimum (least disturbed) and the median.
    times: dict[str, list[float]] = {name: [] for name in cases}
    for round_ in range(args.repeats + 1):
        for name, (fn, leaves) in cases.items():
            seconds = time_fwd_bwd(fn, leaves)
            if round_ > 0:  # round 0 warms up
                times[name].append(seconds)
    best = {name: min(ts) for name, ts in times.items()}
    median = {name: sorted(ts)[len(ts) // 2] for name, ts in times.items()}
    base = next(iter(cases))
    print(f"{'loss':32s} {'min ms':>8s} {'x l1':>6s} {'median ms':>10s} {'x l1':>6s} "
          f"{'saved MB':>9s} {'maps':>5s}")
    for name, (fn, _) in cases.items():
        saved = saved_bytes(fn)
        print(f"{name:32s} {best[name] * 1e3:8.2f} {best[name] / best[base]:6.2f} "
              f"{median[name] * 1e3:10.2f} {median[name] / median[base]:6.2f} "
              f"{saved / 2**20:9.1f} {saved / map_bytes:5.2f}")


if __name__ == "__main__":
    main()
