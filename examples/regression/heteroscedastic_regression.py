"""Heteroscedastic 1-D regression: an MLP learns a value and a confidence with the focused losses.

The data are generated here: ``y = f(x) + sigma(x) * noise`` with a noise level that varies by a
factor of ten along ``x``. A network trained with plain L1 cannot tell where its errors will be
large; the same network with one extra output, trained with ``FocusedL1`` or ``FocusedL2``, learns
a confidence that ranks its test errors. The script prints, for each loss, the mean absolute
error and the sparsification numbers of the learned confidence against the oracle ranking (by
true error) and a random ranking, and saves a figure::

    python examples/regression/heteroscedastic_regression.py            # about 30 s on a CPU
    python examples/regression/heteroscedastic_regression.py --quick    # a few seconds

Everything is deterministic in ``--seed``.
"""

from __future__ import annotations

import argparse
import time
from dataclasses import dataclass
from pathlib import Path

import torch
from torch import Tensor, nn

from focused_loss import (
    ExponentialVariance,
    FocusedL1,
    FocusedL2,
    LinearVariance,
    MaskedL1,
    UniformPrior,
    VarianceMap,
)
from focused_loss.metrics import (
    auc,
    auc_ratio,
    ause,
    default_fractions,
    oracle_auc,
    roc_curve,
    sparsification_curve,
)

X_RANGE = (-3.0, 3.0)
# Noise from 0.3 to 3.0: the paper's map b = 5 - 4c spans [1, 5], so most errors fall inside the
# range where the optimal confidence (5 - e) / 4 still tells them apart.
SIGMA_MIN, SIGMA_MAX = 0.3, 3.0
CURVE_COLOURS = {"focused-l1": "tab:red", "focused-l2": "tab:blue", "focused-l1-exp": "tab:green",
                 "focused-l1-paper": "tab:orange"}
THRESHOLD = 1.0  # a test point is "wrong" above this absolute error, for the ROC / AUC ratio


def true_function(x: Tensor) -> Tensor:
    return 2.0 * torch.sin(1.5 * x) + 0.5 * x


def noise_scale(x: Tensor) -> Tensor:
    """Noise standard deviation, smooth in x, from SIGMA_MIN to SIGMA_MAX."""
    bump = (0.5 + 0.5 * torch.sin(1.3 * x + 0.5)) ** 2
    return SIGMA_MIN + (SIGMA_MAX - SIGMA_MIN) * bump


def make_data(n: int, *, generator: torch.Generator) -> tuple[Tensor, Tensor, Tensor]:
    """``n`` samples ``(x, y, sigma)``, each of shape ``[n, 1]``."""
    low, high = X_RANGE
    x = low + (high - low) * torch.rand(n, 1, generator=generator)
    sigma = noise_scale(x)
    y = true_function(x) + sigma * torch.randn(n, 1, generator=generator)
    return x, y, sigma


class ValueAndConfidence(nn.Module):
    """MLP with two outputs: the value and, when asked for, a confidence logit."""

    def __init__(self, *, hidden: int = 64, confidence: bool = True) -> None:
        super().__init__()
        self.confidence = confidence
        self.body = nn.Sequential(
            nn.Linear(1, hidden), nn.SiLU(), nn.Linear(hidden, hidden), nn.SiLU(),
            nn.Linear(hidden, 2 if confidence else 1),
        )

    def forward(self, x: Tensor) -> tuple[Tensor, Tensor | None]:
        out = self.body(x)
        if not self.confidence:
            return out, None
        value, logits = out.split(1, dim=1)
        return value, logits


@dataclass(frozen=True)
class Budget:
    train_size: int
    test_size: int
    steps: int
    batch_size: int
    lr: float = 3e-3


FULL = Budget(train_size=20_000, test_size=50_000, steps=4_000, batch_size=512)
QUICK = Budget(train_size=5_000, test_size=20_000, steps=1_200, batch_size=256)


def train_model(
    loss_fn: nn.Module,
    x: Tensor,
    y: Tensor,
    *,
    confidence: bool,
    budget: Budget,
    seed: int,
) -> ValueAndConfidence:
    """Adam with two learning-rate drops; minibatches drawn by an injected generator."""
    with torch.random.fork_rng(devices=[]):  # weight init from the seed, global RNG untouched
        torch.manual_seed(seed)
        model = ValueAndConfidence(confidence=confidence).to(x.device)
    optimizer = torch.optim.Adam(model.parameters(), lr=budget.lr)
    milestones = [int(budget.steps * 0.6), int(budget.steps * 0.85)]
    schedule = torch.optim.lr_scheduler.MultiStepLR(optimizer, milestones, gamma=0.2)
    generator = torch.Generator().manual_seed(seed + 1)
    for _ in range(budget.steps):
        index = torch.randint(len(x), (budget.batch_size,), generator=generator).to(x.device)
        value, logits = model(x[index])
        loss = loss_fn(value, y[index], logits=logits)
        optimizer.zero_grad(set_to_none=True)
        loss.backward()
        optimizer.step()
        schedule.step()
    return model


@dataclass
class Result:
    """Test-set numbers of one trained model; the confidence fields are None for plain L1."""

    name: str
    mae: float
    value: Tensor  # test predictions, for the figure
    curve: Tensor | None = None  # sparsification curve of the learned confidence
    oracle: Tensor | None = None  # ... of the true error (the best possible ranking)
    random: Tensor | None = None  # ... of a random ranking
    ause: float | None = None  # area between curve and oracle; 0 is perfect
    ause_random: float | None = None
    auc_ratio: float | None = None  # AUC_opt / AUC at THRESHOLD, both on the same densities
    scale: Tensor | None = None  # learned b(c) on the test points


def evaluate(
    name: str,
    model: ValueAndConfidence,
    variance: VarianceMap | None,
    x: Tensor,
    y: Tensor,
    *,
    generator: torch.Generator,
) -> Result:
    with torch.no_grad():
        value, logits = model(x)
    error = (value - y).abs().flatten().cpu()
    result = Result(name=name, mae=float(error.mean()), value=value.flatten().cpu())
    if logits is None:
        return result
    confidence = torch.sigmoid(logits).flatten().cpu()
    random = torch.rand(len(error), generator=generator)
    result.curve = sparsification_curve(confidence, error)
    result.oracle = sparsification_curve(-error, error)
    result.random = sparsification_curve(random, error)
    result.ause = float(ause(confidence, error))
    result.ause_random = float(ause(random, error))
    error_rate = float((error > THRESHOLD).double().mean())
    roc_auc = auc(roc_curve(confidence, error, threshold=THRESHOLD))
    result.auc_ratio = float(auc_ratio(oracle_auc(error_rate), float(roc_auc)))
    result.scale = variance(confidence)
    return result


def run(*, quick: bool = False, seed: int = 0, device: str | torch.device = "cpu") -> dict:
    """Train the L1 baseline, FocusedL1 / FocusedL2 with the paper's map, FocusedL1 with an
    exponential map, and the paper's loss exactly (no logit penalty); return a :class:`Result`
    per name, plus ``"data"``: test ``(x, y, sigma)``."""
    budget = QUICK if quick else FULL
    generator = torch.Generator().manual_seed(seed)
    x_train, y_train, _ = make_data(budget.train_size, generator=generator)
    x_test, y_test, sigma_test = make_data(budget.test_size, generator=generator)
    x_train, y_train = x_train.to(device), y_train.to(device)
    x_test, y_test = x_test.to(device), y_test.to(device)

    # gamma = 0 (uniform prior): the paper's best confidence ranking. The paper's map spans
    # b in [1, 5], so with the paper's loss (logit_penalty=0, last) every error below 1 has the
    # optimum c = 1 and those points end up tied at a saturated confidence; the default logit
    # penalty keeps ranking them, and so does an exponential map that spans this data's errors.
    linear = LinearVariance(k=4.0, a=5.0)
    exponential = ExponentialVariance(b_min=0.1, b_max=5.0)
    setups = {
        "l1": (MaskedL1(), None),
        "focused-l1": (FocusedL1(variance=linear, prior=UniformPrior()), linear),
        "focused-l2": (FocusedL2(variance=linear, prior=UniformPrior()), linear),
        "focused-l1-exp": (FocusedL1(variance=exponential, prior=UniformPrior()), exponential),
        "focused-l1-paper": (FocusedL1(variance=linear, prior=UniformPrior(), logit_penalty=0.0),
                             linear),
    }
    results = {}
    for offset, (name, (loss_fn, var)) in enumerate(setups.items()):
        model = train_model(loss_fn, x_train, y_train, confidence=var is not None, budget=budget,
                            seed=seed + 10 * offset)
        eval_generator = torch.Generator().manual_seed(seed + 1000)
        results[name] = evaluate(name, model, var, x_test, y_test, generator=eval_generator)
    results["data"] = (x_test.flatten().cpu(), y_test.flatten().cpu(), sigma_test.flatten())
    return results


def print_table(results: dict) -> None:
    header = f"{'loss':<18} {'MAE':>7} {'AUSE':>7} {'AUSE random':>12} {'AUSE/random':>12}"
    print(header + f" {'AUC ratio':>10}")
    for name, r in results.items():
        if name == "data":
            continue
        if r.curve is None:
            print(f"{name:<18} {r.mae:7.4f} {'-':>7} {'-':>12} {'-':>12} {'-':>10}")
        else:
            print(f"{name:<18} {r.mae:7.4f} {r.ause:7.4f} {r.ause_random:12.4f} "
                  f"{r.ause / r.ause_random:12.3f} {r.auc_ratio:10.3f}")
    print("AUSE: area between a ranking's sparsification curve and the oracle's (lower is "
          f"better). AUC ratio: AUC_opt / AUC of the ROC at error > {THRESHOLD:g} (higher is "
          "better, at most 1).")


def save_figure(results: dict, path: Path) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    x, y, sigma = results["data"]
    order = torch.argsort(x)
    fig, (ax_fit, ax_sparse) = plt.subplots(1, 2, figsize=(11.0, 4.0))
    shown = order[:: max(1, len(order) // 2000)]
    ax_fit.scatter(x[shown], y[shown], s=2, color="0.7", label="test data")
    ax_fit.plot(x[order], true_function(x[order]), color="black", lw=1, label="f(x)")
    focused = results["focused-l1"]
    ax_fit.plot(x[order], focused.value[order], color="tab:red", lw=1.5, label="focused-l1 fit")
    ax_fit.plot(x[order], sigma[order], color="black", ls="--", lw=1, label="true noise std")
    for name, colour in (("focused-l1", "tab:red"), ("focused-l1-exp", "tab:green")):
        ax_fit.plot(x[order], results[name].scale[order], color=colour, ls="--", lw=1.5,
                    label=f"{name}: learned b(c)")
    ax_fit.set_xlabel("x")
    ax_fit.legend(fontsize=8, loc="upper left")
    ax_fit.set_title("data, fit and learned scale")

    fractions = default_fractions()
    ax_sparse.plot(fractions, focused.oracle, color="black", label="oracle (true error)")
    ax_sparse.plot(fractions, focused.random, color="0.5", ls=":", label="random")
    for name, colour in CURVE_COLOURS.items():
        ax_sparse.plot(fractions, results[name].curve, color=colour, label=f"{name} confidence")
    ax_sparse.set_xlabel("fraction of least confident points removed")
    ax_sparse.set_ylabel("mean absolute error of the rest")
    ax_sparse.set_title("sparsification")
    ax_sparse.legend(fontsize=8)
    fig.tight_layout()
    path.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(path, dpi=110)
    plt.close(fig)


def main(argv: list[str] | None = None) -> dict:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--quick", action="store_true", help="smaller data and fewer steps")
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--device", default="cpu", help="e.g. cpu or cuda")
    parser.add_argument("--threads", type=int, default=1,
                        help="CPU threads; a model this small runs fastest on one")
    parser.add_argument("--out", type=Path, default=Path("runs/regression"),
                        help="folder for sparsification.png")
    args = parser.parse_args(argv)
    torch.set_num_threads(args.threads)
    start = time.perf_counter()
    results = run(quick=args.quick, seed=args.seed, device=args.device)
    print_table(results)
    figure = args.out / "sparsification.png"
    save_figure(results, figure)
    print(f"figure: {figure}   ({time.perf_counter() - start:.1f} s)")
    return results


if __name__ == "__main__":
    main()
