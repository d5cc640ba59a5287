"""The speed paths of the fused losses agree with the eager kernel: the compiled loss with each
kind of mask (a bool mask reaches inductor as a uint8 copy), the op that makes that copy, and the
backward that scales the saved gradient maps in place unless the graph is kept."""

from __future__ import annotations

import pytest
import torch

import focused_loss.functional as FF
from focused_loss import FocusedL1, FocusedL2


def test_mask_bytes_op_is_a_valid_custom_op():
    mask = torch.rand(3, 5, generator=torch.Generator().manual_seed(0)) > 0.5
    torch.library.opcheck(FF._mask_bytes, (mask,))
    assert torch.equal(FF._mask_bytes(mask), mask.to(torch.uint8))


@pytest.mark.parametrize("loss", [FocusedL1, FocusedL2])
@pytest.mark.parametrize("mask_kind", ["bool", "float", "none"])
def test_inductor_equals_eager_for_every_mask_kind(loss, mask_kind):
    torch._dynamo.reset()
    gen = torch.Generator().manual_seed(1)
    shape = (2, 1, 12, 17)
    pred = torch.randn(shape, generator=gen).requires_grad_(True)
    logits = (6 * torch.randn(shape, generator=gen)).requires_grad_(True)
    target = 4 * torch.randn(shape, generator=gen)
    target.view(-1)[::5] = float("nan")
    target.view(-1)[1::7] = float("inf")  # invalid as well
    target.view(-1)[2::7] = -float("inf")
    mask = {
        "bool": torch.rand(shape, generator=gen) > 0.3,
        "float": torch.rand(shape, generator=gen),
        "none": None,
    }[mask_kind]
    fn = loss()

    def run(f):
        value = f(pred, target, logits=logits, mask=mask)
        return (value, *torch.autograd.grad(value.sum(), (pred, logits)))

    for got, want in zip(run(torch.compile(fn, fullgraph=True)), run(fn), strict=True):
        torch.testing.assert_close(got, want)


def _leaves(shape=(2, 1, 9, 11), seed=3):
    gen = torch.Generator().manual_seed(seed)
    pred = torch.randn(shape, generator=gen).requires_grad_(True)
    logits = (3 * torch.randn(shape, generator=gen)).requires_grad_(True)
    target = 4 * torch.randn(shape, generator=gen)
    mask = torch.rand(shape, generator=gen) > 0.3
    return pred, target, logits, mask


@pytest.mark.parametrize("loss", [FocusedL1, FocusedL2])
@pytest.mark.parametrize("reduction", ["mean", "sum", "none"])
def test_backward_hands_over_the_saved_maps_when_the_graph_is_freed(loss, reduction):
    pred, target, logits, mask = _leaves()
    saved = []

    def pack(tensor):
        saved.append(tensor.untyped_storage().data_ptr())
        return tensor

    with torch.autograd.graph.saved_tensors_hooks(pack, lambda tensor: tensor):
        value = loss(reduction=reduction)(pred, target, logits=logits, mask=mask)
    want = torch.autograd.grad(value.sum(), (pred, logits), retain_graph=True)
    value.sum().backward()
    # No new full-size tensors: the gradients are the saved maps, scaled in place.
    assert pred.grad.untyped_storage().data_ptr() in saved
    assert logits.grad.untyped_storage().data_ptr() in saved
    torch.testing.assert_close(pred.grad, want[0], rtol=0, atol=0)
    torch.testing.assert_close(logits.grad, want[1], rtol=0, atol=0)


def test_a_kept_graph_keeps_its_saved_maps():
    pred, target, logits, mask = _leaves()
    value = FocusedL1()(pred, target, logits=logits, mask=mask)
    first = torch.autograd.grad(value, (pred, logits), retain_graph=True)
    for grad in first:  # what a caller may do with a gradient it was handed
        grad.mul_(-7.0)
    second = torch.autograd.grad(value * 3.0, (pred, logits), retain_graph=True)
    third = torch.autograd.grad(value, (pred, logits))
    for a, b, c in zip(first, second, third, strict=True):
        torch.testing.assert_close(a, -7.0 * c)
        torch.testing.assert_close(b, 3.0 * c)


@pytest.mark.parametrize("reduction", ["mean", "none"])
def test_batched_backward_leaves_the_saved_maps_alone(reduction):
    # is_grads_batched runs the backward under vmap: grad_out has a batch the maps lack.
    pred, target, logits, mask = _leaves()
    value = FocusedL1(reduction=reduction)(pred, target, logits=logits, mask=mask)
    grad_outs = torch.stack([torch.ones_like(value), 2.5 * torch.ones_like(value)])
    singles = [torch.autograd.grad(value, (pred, logits), grad_out, retain_graph=True)
               for grad_out in grad_outs]
    batched = torch.autograd.grad(value, (pred, logits), grad_outs, is_grads_batched=True)
    for i, single in enumerate(singles):
        for got, want in zip(batched, single, strict=True):
            torch.testing.assert_close(got[i], want)


def test_per_element_values_and_gradients_do_not_depend_on_the_thread_count():
    # As the module notes say: only a reduced value's last bits may (torch's sums split by thread).
    gen = torch.Generator().manual_seed(0)
    pred, target, logits = (torch.randn(1 << 18, generator=gen) for _ in range(3))
    threads = torch.get_num_threads()
    results = []
    try:
        for count in (1, 2):
            torch.set_num_threads(count)
            p, lg = pred.clone().requires_grad_(), logits.clone().requires_grad_()
            FF.focused_l1_loss(p, target, logits=lg).backward()
            per_element = FF.focused_l1_loss(pred, target, logits=logits, reduction="none")
            results.append((per_element, p.grad, lg.grad))
    finally:
        torch.set_num_threads(threads)
    for one, two in zip(*results, strict=True):
        assert torch.equal(one, two)
