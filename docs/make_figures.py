"""Draw the documentation's figures with the library's own code.

Run by ``conf.py`` at every build; also runnable by hand::

    python docs/make_figures.py docs/_generated
"""

import argparse
from pathlib import Path

import matplotlib

matplotlib.use("Agg")  # headless: builds run on machines without a display

import matplotlib.pyplot as plt  # noqa: E402
import torch  # noqa: E402

from focused_loss import FocusedL1, LinearVariance, PowerPrior, optimal_confidence  # noqa: E402

LOSS_FIGURE = "loss_vs_confidence.png"
OPTIMUM_FIGURE = "optimal_confidence.png"
ERRORS = (0.1, 10.0)  # the paper's small and large absolute error
GAMMAS = (0.0, 1.0)
ABLATION_GAMMAS = (0.0, 0.5, 1.0, 2.0, 5.0)  # the paper's Table 1
COLOURS = {0.1: "tab:blue", 10.0: "tab:red"}


def loss_curves(error, gamma, *, k=4.0, a=5.0, num=400):
    """Per-pixel FocusedL1 loss against confidence for one absolute error.

    Returns ``(confidence, loss, c_star, loss_at_c_star)`` as 1-D tensors / floats. The grid starts
    just above 0 because ``-gamma * log(c)`` is infinite at ``c = 0`` when ``gamma > 0``.
    """
    variance = LinearVariance(k=k, a=a)
    prior = PowerPrior(gamma=gamma)
    loss_fn = FocusedL1(variance=variance, prior=prior, reduction="none")
    confidence = torch.linspace(1e-3, 1.0, num, dtype=torch.float64)
    target = torch.full_like(confidence, error)
    loss = loss_fn(torch.zeros_like(confidence), target, confidence)
    error_tensor = torch.tensor([error], dtype=torch.float64)
    c_star = optimal_confidence(error_tensor, variance=variance, prior=prior)
    loss_star = loss_fn(torch.zeros_like(error_tensor), error_tensor, c_star)
    return confidence, loss, float(c_star), float(loss_star)


def loss_figure(path):
    """The paper's figure 3: loss against confidence, small and large error, gamma 0 and 1."""
    fig, axes = plt.subplots(1, len(GAMMAS), figsize=(9.0, 3.6), sharey=True)
    for ax, gamma in zip(axes, GAMMAS, strict=True):
        for error in ERRORS:
            c, loss, c_star, loss_star = loss_curves(error, gamma)
            colour = COLOURS[error]
            ax.plot(c.numpy(), loss.numpy(), color=colour, label=f"|y - f| = {error:g}")
            ax.plot([c_star], [loss_star], "o", color=colour)
            offset = (-62, 16) if c_star > 0.8 else (4, 8)  # keep the label inside the axes
            ax.annotate(f"c* = {c_star:.2f}", (c_star, loss_star), textcoords="offset points",
                        xytext=offset, color=colour)
        ax.set_title(f"gamma = {gamma:g}  (k = 4, a = 5)")
        ax.set_xlabel("confidence c")
        ax.set_xlim(0.0, 1.0)
        ax.grid(alpha=0.3)
    axes[0].set_ylabel("per-pixel loss")
    axes[0].legend(loc="upper right")
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)


def optimum_curves(gammas=ABLATION_GAMMAS, *, k=4.0, a=5.0, max_error=12.0, num=481):
    """Optimal confidence against absolute error, one curve per gamma: ``(errors, {gamma: c*})``."""
    variance = LinearVariance(k=k, a=a)
    errors = torch.linspace(0.0, max_error, num, dtype=torch.float64)
    curves = {g: optimal_confidence(errors, variance=variance, prior=PowerPrior(gamma=g))
              for g in gammas}
    return errors, curves


def optimum_figure(path):
    """What a converged confidence head outputs for a pixel with a given error."""
    errors, curves = optimum_curves()
    fig, ax = plt.subplots(figsize=(7.0, 3.6))
    for gamma, c_star in curves.items():
        ax.plot(errors.numpy(), c_star.numpy(), label=f"gamma = {gamma:g}")
    ax.set_xlabel("absolute error |y - f|")
    ax.set_ylabel("optimal confidence c*")
    ax.set_title("c*(e) for b(c) = 5 - 4c")
    ax.set_ylim(-0.02, 1.02)
    ax.grid(alpha=0.3)
    ax.legend(loc="center left", bbox_to_anchor=(1.02, 0.5))  # outside: no curve hidden
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)


def main(out_dir):
    """Write every figure into ``out_dir`` and return their paths."""
    out_dir = Path(out_dir)
    out_dir.mkdir(parents=True, exist_ok=True)
    loss_path, optimum_path = out_dir / LOSS_FIGURE, out_dir / OPTIMUM_FIGURE
    loss_figure(loss_path)
    optimum_figure(optimum_path)
    return [loss_path, optimum_path]


if __name__ == "__main__":
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("out_dir", type=Path)
    for written in main(parser.parse_args().out_dir):
        print(written)
