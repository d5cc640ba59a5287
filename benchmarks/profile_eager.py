"""Where the eager FocusedL1 forward spends its time: wall time per ATen call, summed over chunks,
and the chunk kernel's cost on inputs already in cache.

Run: ``python benchmarks/profile_eager.py [--shape B C H W] [--threads T] [--repeats N]``.
A ``TorchDispatchMode`` times every ATen call of the forward of ``FocusedL1`` (logits, bool
mask, default settings); the best of ``--repeats`` forwards is shown next to the forward measured
without the mode, so the mode's own overhead is visible. The forward runs the same sequence of
calls on every chunk of 2^17 elements, so an op called m times per chunk gets m rows, ``op[j]``
for its j-th call in the chunk, each summed over all chunks.

The second table runs the closed-form chunk kernel alone, over and over on the same small inputs,
so that they stay in cache: at 64 elements its time is the calls' fixed cost (Python and ATen
dispatch), at 2^15 elements (a chunk whose inputs, outputs and scratch fit the L2) the rest is the
kernels' arithmetic. Scaled to the shape, they split the forward into arithmetic, dispatch and the
rest (streaming the inputs and outputs through memory, and a 2^17 chunk's overflow of the L2), and
set the arithmetic plus the measured backward against ``F.l1_loss``: what the chain would cost if
dispatch and memory were free.
"""

from __future__ import annotations

import argparse
import os
import time
from collections import defaultdict

import torch
import torch.nn.functional as F
from _machine import cpu_model
from bench_loss import loss_inputs, time_fwd_bwd
from torch.utils._python_dispatch import TorchDispatchMode

from focused_loss import FocusedL1, functional
from focused_loss.functional import _CPU_CHUNK, _SCRATCH_BUFFERS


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


class CallCounter(TorchDispatchMode):
    """Counts ATen calls."""

    def __init__(self) -> None:
        super().__init__()
        self.calls = 0

    def __torch_dispatch__(self, func, types, args=(), kwargs=None):
        self.calls += 1
        return func(*args, **(kwargs or {}))


def best_seconds(fn, repeats: int) -> float:
    """The least wall time of ``repeats`` calls of ``fn`` after one warm-up call."""
    fn()
    best = float("inf")
    for _ in range(repeats):
        start = time.perf_counter()
        fn()
        best = min(best, time.perf_counter() - start)
    return best


def recorded_spec(loss_fn, pred, target, logits, mask):
    """The kernel spec that a real forward passes to ``_linear_power_chunk``, recorded by
    wrapping the module-level kernel for one call."""
    recorded = []
    kernel = functional._linear_power_chunk

    def recording(spec, *args):
        recorded.append(spec)
        return kernel(spec, *args)

    functional._linear_power_chunk = recording
    try:
        loss_fn(pred, target, logits=logits, mask=mask)
    finally:
        functional._linear_power_chunk = kernel
    return recorded[0]


def cached_kernel(spec, pred, target, logits, mask, size: int):
    """One chunk's work on the first ``size`` elements, copied so that they stay in cache when
    called again: the kernel and the reduction the forward applies to its result."""
    inputs = [tensor.detach().reshape(-1)[:size].clone() for tensor in (pred, target, logits, mask)]
    outputs = [torch.empty(size) for _ in range(2)]
    scratch = [torch.empty(size) for _ in range(_SCRATCH_BUFFERS)]

    def call() -> None:
        loss, weight = functional._linear_power_chunk(spec, *inputs, *outputs, scratch)
        torch.dot(loss, weight)
        weight.sum()

    return call


def kernel_seconds(call, size: int, repeats: int) -> float:
    """Seconds per call of ``call``, from batches of calls that touch about 2^22 elements."""
    batch = max(1, (1 << 22) // size)
    return best_seconds(lambda: [call() for _ in range(batch)], repeats) / batch


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__)
    parser.add_argument("--shape", type=int, nargs=4, default=(8, 1, 384, 768))
    parser.add_argument("--threads", type=int, default=1, help="torch intra-op threads")
    parser.add_argument("--repeats", type=int, default=7)
    args = parser.parse_args()
    torch.set_num_threads(args.threads)

    shape = tuple(args.shape)
    pred, logits, target, mask = loss_inputs(shape)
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

    spec = recorded_spec(loss_fn, pred, target, logits, mask)
    small, resident = 64, 1 << 15
    per_call = {
        size: kernel_seconds(cached_kernel(spec, pred, target, logits, mask, size), size,
                             args.repeats)
        for size in (small, resident, _CPU_CHUNK)
    }
    counter = CallCounter()
    with counter:
        cached_kernel(spec, pred, target, logits, mask, small)()
    arithmetic = (per_call[resident] - per_call[small]) / (resident - small)
    dispatch = per_call[small]

    def forward_backward(fn, leaves) -> tuple[float, float]:
        """Forward + backward and backward seconds of the fastest of ``repeats`` rounds, after
        one warm-up round."""
        time_fwd_bwd(fn, leaves)
        wall, _, forward = min(time_fwd_bwd(fn, leaves) for _ in range(args.repeats))
        return wall, wall - forward

    focused_step, backward = forward_backward(
        lambda: loss_fn(pred, target, logits=logits, mask=mask), [pred, logits])
    l1_step, _ = forward_backward(lambda: F.l1_loss(pred, target), [pred])
    print()
    print(f"chunk kernel on cached inputs ({counter.calls} ATen calls per chunk):")
    for size, seconds in per_call.items():
        print(f"  {size:7d} elements: {seconds * 1e6:8.1f} us per chunk, "
              f"{seconds / size * 1e9:6.3f} ns/element")
    print(f"  arithmetic {arithmetic * 1e9:.3f} ns/element, dispatch {dispatch * 1e6:.1f} us "
          f"per chunk ({dispatch / counter.calls * 1e6:.2f} us per call)")
    print(f"the forward ({plain * 1e3:.2f} ms) at this shape: arithmetic "
          f"{arithmetic * elements * 1e3:.2f} ms, dispatch {dispatch * chunks * 1e3:.2f} ms, "
          f"the rest {(plain - arithmetic * elements - dispatch * chunks) * 1e3:.2f} ms")
    print(f"forward + backward {focused_step * 1e3:.2f} ms (backward {backward * 1e3:.2f} ms), "
          f"F.l1_loss {l1_step * 1e3:.2f} ms: {focused_step / l1_step:.2f}x; arithmetic + "
          f"backward alone {(arithmetic * elements + backward) / l1_step:.2f}x")


if __name__ == "__main__":
    main()
