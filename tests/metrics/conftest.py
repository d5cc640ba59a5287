"""Naive references for the metrics tests: one Python loop over densities, numpy only."""

import numpy as np
import pytest


def _valid_arrays(confidence, error, mask):
    conf = confidence.detach().double().cpu().numpy().ravel()
    err = error.detach().double().cpu().numpy().ravel()
    keep = np.isfinite(err)
    if mask is not None:
        keep &= mask.cpu().numpy().ravel().astype(bool)
    return conf[keep], err[keep]


def naive_top_means(conf, values, densities, ties):
    """Mean of ``values`` over the round(p N) most confident entries, one density at a time."""
    n_total = conf.size
    order = np.argsort(-conf, kind="stable")
    out = []
    for p in densities:
        n = min(max(1, int(np.floor(p * n_total + 0.5))), n_total)
        if ties == "sort":
            out.append(values[order[:n]].mean())
            continue
        cut = conf[order[n - 1]]
        above, tied = conf > cut, conf == cut
        if ties == "include":
            out.append(values[above | tied].mean())
        else:  # average: the tied group enters pro rata
            taken = n - above.sum()
            out.append((values[above].sum() + taken * values[tied].mean()) / n)
    return np.array(out)


def naive_roc(confidence, error, densities, ties, threshold=1.0, mask=None):
    conf, err = _valid_arrays(confidence, error, mask)
    return naive_top_means(conf, (err > threshold).astype(np.float64), densities, ties)


def naive_sparsification(confidence, error, fractions, mask=None):
    conf, err = _valid_arrays(confidence, error, mask)
    return naive_top_means(conf, err, [1 - f for f in fractions], "average")


@pytest.fixture(scope="session")
def reference():
    """The naive references, as a namespace."""

    class Reference:
        roc = staticmethod(naive_roc)
        sparsification = staticmethod(naive_sparsification)
        top_means = staticmethod(naive_top_means)

    return Reference
