"""Draw the documentation's figures with the library's own code.

Run by ``conf.py`` at every build; also runnable by hand::

    python docs/make_figures.py docs/_generated
"""

import argparse
import json
import statistics
from pathlib import Path

import matplotlib

matplotlib.use("Agg")  # headless: builds run on machines without a display

import matplotlib.pyplot as plt  # noqa: E402
import torch  # noqa: E402

from focused_loss import FocusedL1, LinearVariance, PowerPrior, optimal_confidence  # noqa: E402

LOSS_FIGURE = "loss_vs_confidence.png"
OPTIMUM_FIGURE = "optimal_confidence.png"
RESULTS = Path(__file__).resolve().parents[1] / "examples" / "stereo" / "results"
#: The study files the Reproduction page shows: (JSON, figure, tables).
STUDIES = (
    ("cpu-study.json", "study_default.png", "study_default.rst"),
    ("cpu-study-amd-epyc.json", "study_amd_epyc.png", "study_amd_epyc.rst"),
)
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
    loss_fn = FocusedL1(variance=variance, prior=prior, reduction="none", logit_penalty=0.0)
    confidence = torch.linspace(1e-3, 1.0, num, dtype=torch.float64)
    target = torch.full_like(confidence, error)
    loss = loss_fn(torch.zeros_like(confidence), target, confidence)
    error_tensor = torch.tensor([error], dtype=torch.float64)
    c_star = optimal_confidence(error_tensor, variance=variance, prior=prior, logit_penalty=0.0)
    loss_star = loss_fn(torch.zeros_like(error_tensor), error_tensor, c_star)
    return confidence, loss, float(c_star), float(loss_star)


def loss_figure(path):
    """The paper's Figure 2: loss against confidence, small and large error, gamma 0 and 1."""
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


def optimum_curves(gammas=ABLATION_GAMMAS, *, k=4.0, a=5.0, max_error=12.0, num=481,
                   logit_penalty=0.0):
    """Optimal confidence against absolute error, one curve per gamma: ``(errors, {gamma: c*})``;
    ``logit_penalty=0`` is the paper's loss."""
    variance = LinearVariance(k=k, a=a)
    errors = torch.linspace(0.0, max_error, num, dtype=torch.float64)
    curves = {g: optimal_confidence(errors, variance=variance, prior=PowerPrior(gamma=g),
                                    logit_penalty=logit_penalty)
              for g in gammas}
    return errors, curves


def optimum_figure(path):
    """What a converged confidence head outputs for a pixel with a given error: the paper's loss
    (solid) and the library's default logit penalty (dashed)."""
    errors, curves = optimum_curves()
    _, ridge = optimum_curves(logit_penalty=FocusedL1().logit_penalty)
    fig, ax = plt.subplots(figsize=(7.0, 3.6))
    for gamma, c_star in curves.items():
        (line,) = ax.plot(errors.numpy(), c_star.numpy(), label=f"gamma = {gamma:g}")
        ax.plot(errors.numpy(), ridge[gamma].numpy(), "--", color=line.get_color(), lw=1)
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
    written = [loss_path, optimum_path]
    for source, figure, tables in STUDIES:
        if (RESULTS / source).exists():
            study = json.loads((RESULTS / source).read_text())
            study_figure(study, out_dir / figure)
            (out_dir / tables).write_text(study_tables(study, figure), encoding="utf-8")
            written += [out_dir / figure, out_dir / tables]
    return written


# -- the reproduction study ------------------------------------------------------------------

def _mean_std(summary, label, metric):
    entry = summary["models"].get(label, {}).get(metric)
    return (entry["mean"], entry["std"]) if entry else (float("nan"), float("nan"))


def study_figure(study, path):
    """EPE (relative to each protocol's reference) and confidence ratio against gamma, mean and
    standard deviation over seeds, with the paper's Table 1 marked."""
    summary, gammas, paper = study["summary"], study["gammas"], study["paper_table1"]
    labels = [f"focused γ={g:g}" for g in gammas]
    fig, (ax_epe, ax_ratio) = plt.subplots(1, 2, figsize=(10.0, 4.6))
    for protocol, reference, offset in (("paper", "pretrained", -0.04), ("fair", "baseline", 0.04)):
        rel = [[run["epe"] / ref["epe"] for run in study["runs"] if _is(run, g)
                for ref in study["runs"] if ref["model"] == reference
                and ref["seed"] == run["seed"]] for g in gammas]
        means = [statistics.fmean(r) for r in rel]
        stds = [statistics.stdev(r) for r in rel]
        ax_epe.errorbar([g + offset for g in gammas], means, yerr=stds, fmt="o-", capsize=3,
                        label=f"ours / {reference} ({protocol} protocol)")
    ax_epe.plot(gammas, [_paper_value(paper["epe"], g) / paper["reference_epe"] for g in gammas],
                "k*", ms=10, label="paper / DispFullNet (FlyingThings3D)")
    ax_epe.axhline(1.0, color="grey", lw=0.8)
    ax_epe.set_xlabel("gamma")
    ax_epe.set_ylabel("EPE relative to the reference")
    ax_epe.legend(fontsize=7, loc="upper center", bbox_to_anchor=(0.5, -0.16), ncol=2)
    ax_epe.grid(alpha=0.3)
    means, stds = zip(*(_mean_std(summary, label, "ratio") for label in labels), strict=True)
    ax_ratio.errorbar(gammas, means, yerr=stds, fmt="o-", capsize=3, label="ours: ratio")
    lrc, lrc_std = zip(*(_mean_std(summary, label, "lrc_ratio") for label in labels), strict=True)
    ax_ratio.errorbar(gammas, lrc, yerr=lrc_std, fmt="s--", capsize=3,
                      label="ours: LRC of the same model")
    ax_ratio.plot(gammas, [_paper_value(paper["ratio"], g) for g in gammas], "k*", ms=10,
                  label="paper (FlyingThings3D; closed-form AUC_opt)")
    ax_ratio.set_xlabel("gamma")
    ax_ratio.set_ylabel("ratio AUC_opt / AUC_avr")
    ax_ratio.legend(fontsize=7, loc="upper center", bbox_to_anchor=(0.5, -0.16), ncol=2)
    ax_ratio.grid(alpha=0.3)
    budget = study["budget"]
    fig.suptitle(f"{len(study['seeds'])} seeds, budget '{budget['name']}' "
                 f"({budget['pretrain_iterations']} + {budget['iterations']} steps); "
                 "bars: one standard deviation over seeds", fontsize=9)
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)


def _is(run, gamma):
    return run["model"] == "focused" and run["gamma"] == gamma and run["logit_penalty"] != 0.0


def _paper_value(table, gamma):
    return table.get(str(float(gamma)), float("nan"))  # JSON keys: "0.0", "0.5", ...


def _cell(entry, digits=3):
    if not entry:
        return "-"
    return f"{entry['mean']:.{digits}f} ± {entry['std']:.{digits}f}"


def _ci(entry, digits=3):
    low, high = entry["ci95"]
    return f"{entry['mean']:+.{digits}f} [{low:+.{digits}f}, {high:+.{digits}f}]"


def _table(header, rows):
    lines = [".. list-table::", "   :header-rows: 1", ""]
    for row in [header, *rows]:
        lines.append("   * - " + row[0])
        lines += [f"     - {cell}" for cell in row[1:]]
    return "\n".join(lines) + "\n"


def study_tables(study, figure):
    """The Reproduction page's tables of one study, as reStructuredText."""
    summary = study["summary"]
    models = summary["models"]
    labels = list(models)
    budget = study["budget"]
    out = [f"Budget ``{budget['name']}``: pretraining {budget['pretrain_iterations']} steps, "
           f"fine-tuning {budget['iterations']} steps per model, {budget['test_images']} held-out "
           f"scenes, seeds {study['seeds']}. The runs' training steps took "
           f"{budget['training_seconds'] / 60:.0f} min of one-thread time in all (from their "
           f"logs), {budget['jobs']} side by side. Mean ± standard deviation over seeds.", ""]
    out.append(_table(
        ["model", "EPE", "1px", "3px", "AUC_avr", "uninformative", "ratio", "LRC ratio",
         "saturated", "top-5 % error", "ensemble EPE"],
        [[label, *(_cell(models[label].get(m)) for m in
                   ("epe", "bad1", "bad3", "auc_avr", "auc_random", "ratio", "lrc_ratio",
                    "saturated", "top5_error_rate", "ensemble_epe"))] for label in labels]))
    out.append("")
    out.append("EPE by kind of pixel (FlyingShapes marks occluded and textureless pixels), and the "
               "mean confidence on hard pixels (occluded or textureless) over that on ordinary "
               "ones:")
    out.append("")
    out.append(_table(
        ["model", "EPE occluded", "EPE textureless", "EPE ordinary", "confidence hard / ordinary"],
        [[label, *(_cell(models[label].get(m)) for m in
                   ("epe_occluded", "epe_textureless", "epe_ordinary",
                    "hard_over_ordinary_confidence"))] for label in labels]))
    out.append("")
    verdicts = summary["verdicts"]
    rows = []
    for label in summary["differences"]["paper"]:
        rows.append([label] + [
            f"{_ci(summary['differences'][p][label]['epe'])}: "
            f"**{verdicts['focused_improves_epe'][p][label]}**" for p in ("paper", "fair")])
    out.append("Paired EPE differences, focused minus reference (negative: the focused loss is "
               "better), mean and 95 % t interval over seeds, and the verdict on "
               "\"the focused loss lowers the EPE\":")
    out.append("")
    out.append(_table(["model", "paper protocol (vs pretrained)", "fair protocol (vs baseline)"],
                      rows))
    out.append("")
    best = verdicts.get("gamma0_best_confidence")
    if best:
        out.append("Paired ratio differences, γ = 0 minus each other γ (positive: γ = 0 ranks "
                   f"better); \"γ = 0 gives the best confidence\": **{best['verdict']}**.")
        out.append("")
        out.append(_table(["against", "ratio difference", "verdict"],
                          [[label, _ci(gap), best["per_gamma"][label]]
                           for label, gap in best["ratio_difference"].items()]))
        out.append("")
    ensemble = verdicts["ensemble_beats_both_members"]
    out.append(f"The ensemble beats both its members in {ensemble['wins']} of {ensemble['of']} "
               f"cases (model × seed): **{ensemble['verdict']}** (the paper: in every case).")
    out.append("")
    effect = summary.get("logit_penalty_effect", {})
    if effect:
        out.append("What the logit penalty changes, paired by seed (library default minus the "
                   "paper's exact loss):")
        out.append("")
        out.append(_table(["model", "EPE", "AUC_avr", "ratio", "saturated", "top-5 % error"],
                          [[label.removesuffix(", λ=0"),
                            *(_ci(gaps[m]) for m in ("epe", "auc_avr", "ratio", "saturated",
                                                     "top5_error_rate"))]
                           for label, gaps in effect.items()]))
        out.append("")
    ranks = verdicts["confidence_ranks_errors"]
    out.append("Does every seed's confidence rank errors? (AUC_avr below the uninformative one; "
               "ratio at least the LRC ratio; top-5 % error below the full-density error)")
    out.append("")
    yes = {True: "yes", False: "**no**"}
    out.append(_table(["model", "AUC below uninformative", "ratio ≥ LRC", "top-5 % below all"],
                      [[label, *(yes[v] for v in checks.values())]
                       for label, checks in ranks.items()]))
    out.append("")
    out.append(f".. figure:: /_generated/{figure}")
    out.append("   :width: 100%")
    out.append("")
    return "\n".join(out) + "\n"


if __name__ == "__main__":
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("out_dir", type=Path)
    for written in main(parser.parse_args().out_dir):
        print(written)
