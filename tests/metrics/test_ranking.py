"""The radix select behind the curves: its integer types and images without a valid pixel."""

import torch

from focused_loss.metrics._ranking import _index_dtype
from focused_loss.metrics.confidence import as_images, top_means


def test_bool_values_double_the_histogram_cells_in_the_index_type():
    # 16385 rows of 65536 coarse cells fit int32, but not twice that (bool (cell, value) pairs)
    assert _index_dtype(16385, torch.float64) == torch.int32
    assert _index_dtype(16385, torch.bool) == torch.int64
    assert _index_dtype(2, torch.bool) == torch.int32


def test_an_image_without_valid_pixels_gives_zeros_with_float_values():
    generator = torch.Generator().manual_seed(0)
    confidence = torch.rand(2, 1, 5, generator=generator)
    error = torch.rand(2, 1, 5, generator=generator)
    mask = torch.ones(2, 1, 5, dtype=torch.bool)
    mask[1] = False
    conf, err, image, num_images = as_images("test", confidence, error, mask, per_image=True)
    densities = torch.tensor([0.5, 1.0], dtype=torch.float64)
    values = torch.where(image < num_images, err.double(), 0)
    means, counts, totals = top_means(conf, values, image, num_images, densities, "average")
    assert means.dtype == torch.float64
    assert means[1].tolist() == [0.0, 0.0] and counts.tolist() == [5.0, 0.0]
    assert float(totals[0]) == float(error[0].double().sum())
    order = confidence[0, 0].argsort(descending=True)
    assert float(means[0, 1]) == float(error[0, 0].double().mean())
    top = 3  # the round(0.5 * 5) most confident of 5, rounding half up
    assert abs(float(means[0, 0]) - float(error[0, 0, order[:top]].double().mean())) < 1e-12
