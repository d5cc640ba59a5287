"""Where the eager FocusedL1 forward spends its time: wall time per ATen call, summed over chunks.

Run: ``python benchmarks/profile_eager.py [--shape B C H W] [--threads T] [--repeats N]``.
A ``TorchDispatchMode`` times every ATen call of the forward of ``FocusedL1`` (logits, bool
mask, default settings); the best of ``--repeats`` forwards is shown next to the forward measured
without the mode, so the mode's own overhead is visible. The forward runs the same sequence of
calls on every chunk of 2^17 elements, so an op called m times per chunk gets m rows, ``op[j]``
for its j-th call in the chunk, each summed over all chunks.
"""

from __future__ import annotations

import argparse
import os
import time
from collections import defaultdict

import torch
from _machine import cpu_model
from torch.utils._python_dispatch import TorchDispatchMode

from focused_loss import FocusedL1
from focused_loss.functional import _CPU_CHUNK


class OpTimer(TorchDispatchMode):
    """Records the wall time of every call, per ATen overload, in call order."""

    def __init__(self) -> None:
        super().__init__()
        self.seconds: dict[str, list[float]] = defaultdict(list)

    def __torch_dispatch__(self, func, types, args=(), kwargs=None):
        start = time.perf_counter()
        out = func(*args, **(kwargs or {}))
        self.seconds[str(func)].append(time.perf_counter() - start)
        return out

    def rows(self, chunks: int) -> list[tuple[str, int, float]]:
        """(label, calls, seconds): one row per call position within a chunk for the ops that
        run the same number of times on every chunk, one row per op otherwise."""
        rows = []
        for name, seconds in self.seconds.items():
            per_chunk = len(seconds) // chunks
            if per_chunk > 1 and len(seconds) == per_chunk * chunks:
                for j in range(per_chunk):
                    rows.append((f"{name}[{j}]", chunks, sum(seconds[j::per_chunk])))
            else:
                rows.append((name, len(seconds), sum(seconds)))
        return sorted(rows, key=lambda row: -row[2])


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__)
    parser.add_argument("--shape", type=int, nargs=4, default=(8, 1, 384, 768))
    parser.add_argument("--threads", type=int, default=1, help="torch intra-op threads")
    parser.add_argument("--repeats", type=int, default=7)
    args = parser.parse_args()
    torch.set_num_threads(args.threads)

    gen = torch.Generator().manual_seed(0)
    shape = tuple(args.shape)
    pred = torch.randn(shape, generator=gen).mul_(10).requires_grad_(True)
    logits = torch.randn(shape, generator=gen).requires_grad_(True)
    target = torch.randn(shape, generator=gen).mul_(10)
    mask = torch.rand(shape, generator=gen) > 0.2
    loss_fn = FocusedL1()

    def forward() -> float:
        start = time.perf_counter()
        loss_fn(pred, target, logits=logits, mask=mask)
        return time.perf_counter() - start

    forward()
    plain = min(forward() for _ in range(args.repeats))
    best: OpTimer | None = None
    best_total = float("inf")
    for _ in range(args.repeats):
        timer = OpTimer()
        with timer:
            total = forward()
        if total < best_total:
            best, best_total = timer, total
    assert best is not None

    elements = pred.numel()
    chunks = -(-elements // _CPU_CHUNK)
    print(f"machine: {cpu_model()}, {os.cpu_count()} logical CPUs, torch {torch.__version__}, "
          f"{torch.get_num_threads()} threads, shape {shape} float32, best of {args.repeats}")
    print(f"load average (1 min): {os.getloadavg()[0]:.2f}")
    print(f"forward without the timer {plain * 1e3:.2f} ms, with it {best_total * 1e3:.2f} ms, "
          f"of which in ATen calls {sum(map(sum, best.seconds.values())) * 1e3:.2f} ms; "
          f"{chunks} chunks")
    print(f"{'op':40s} {'calls':>6s} {'ms':>7s} {'ns/element':>11s}")
    rows = best.rows(chunks)
    shown = [row for row in rows if row[2] >= 0.01 * best_total]
    rest = rows[len(shown):]
    if rest:  # views, allocations, scalars
        shown.append((f"{len(rest)} more rows below 1 %", sum(row[1] for row in rest),
                      sum(row[2] for row in rest)))
    for label, calls, seconds in shown:
        print(f"{label:40s} {calls:6d} {seconds * 1e3:7.2f} {seconds / elements * 1e9:11.3f}")


if __name__ == "__main__":
    main()
