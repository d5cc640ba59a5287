"""DispFullNet: DispNetC with a full-resolution output level, plus per-scale confidence heads."""

from __future__ import annotations

import math
from collections.abc import Sequence
from typing import NamedTuple

import torch
import torch.nn.functional as F
from torch import Tensor, nn

from focused_loss._checks import bool_parameter, int_parameter, real_parameter
from focused_stereo.models.correlation import correlation_1d

__all__ = ["DispFullNet", "MultiScaleOutput", "Prediction"]

# Number of output scales (1/1 ... 1/64) and the input size multiple they require.
NUM_SCALES = 7
SIZE_MULTIPLE = 2 ** (NUM_SCALES - 1)


class MultiScaleOutput(NamedTuple):
    """Training-mode output, finest scale first (1/1, 1/2, ..., 1/64).

    ``disparities[s]`` is ``[B, 1, ceil(H / 2**s), ceil(W / 2**s)]``, in pixels of the input
    resolution: the raw, un-clamped regression (it can be negative), so that a prediction that
    overshoots below zero still gets a gradient from the non-negative targets. ``logits[s]`` has
    the same shape (confidence before the sigmoid), or ``logits`` is ``None`` for a model built
    with ``confidence=False``.
    """

    disparities: tuple[Tensor, ...]
    logits: tuple[Tensor, ...] | None


class Prediction(NamedTuple):
    """Inference-mode output at the input resolution.

    ``disparity`` is ``[B, 1, H, W]``, positive, in pixels; ``confidence`` is ``[B, 1, H, W]`` in
    ``[0, 1]`` (higher = more confident), or ``None`` for a model built with ``confidence=False``.
    """

    disparity: Tensor
    confidence: Tensor | None


def _conv(in_channels: int, out_channels: int, kernel: int, stride: int = 1) -> nn.Conv2d:
    return nn.Conv2d(in_channels, out_channels, kernel, stride=stride, padding=kernel // 2)


def _up(in_channels: int, out_channels: int) -> nn.ConvTranspose2d:
    # 4x4 stride-2 transposed conv, padding 1: exactly doubles the resolution.
    return nn.ConvTranspose2d(in_channels, out_channels, 4, stride=2, padding=1)


class _DecoderLevel(nn.Module):
    """One up level: up-sample features and the coarser prediction, fuse with the skip, refine."""

    def __init__(
        self,
        in_channels: int,
        skip_channels: int,
        deconv_channels: int,
        out_channels: int,
        negative_slope: float,
    ) -> None:
        super().__init__()
        self.deconv = nn.Sequential(
            _up(in_channels, deconv_channels), nn.LeakyReLU(negative_slope, inplace=True)
        )
        self.upsample_prediction = _up(1, 1)
        # No activation after iconv: as in the published layer table.
        self.iconv = _conv(skip_channels + deconv_channels + 1, out_channels, 3)

    def forward(self, features: Tensor, prediction: Tensor, skip: Tensor) -> Tensor:
        up_features = self.deconv(features)
        up_prediction = self.upsample_prediction(prediction)
        return self.iconv(torch.cat([skip, up_features, up_prediction], dim=1))


class DispFullNet(nn.Module):
    r"""DispFullNet stereo network with optional per-scale confidence heads.

    The published DispFullNet (the first stage of Cascade Residual Learning): a shared-weight
    two-layer encoder, a 1-D correlation of the 1/4-resolution features over
    ``-max_displacement..max_displacement`` (mean over channels), an encoder down to 1/64 and a
    decoder back to full resolution that predicts a disparity at each of seven scales and up-samples
    every prediction with a learned 4x4 transposed convolution into the next level. At
    ``width=1.0, confidence=False`` it has exactly the published 42,444,413 parameters.

    ``confidence=True`` adds a confidence head per scale on the features of that scale's prediction
    conv: a 3x3 conv to 32 channels, a leaky ReLU and a 3x3 conv to the logit (592,071 parameters
    at ``width=1.0``; ``confidence_hidden=0`` gives the paper's single 3x3 conv, 18,439 parameters);
    ``sigmoid(logit)`` is the confidence ``c`` of the focused loss.

    Conventions:
        - **Disparity sign**: positive. A left pixel at ``x`` matches the right pixel at
          ``x - d``. (The original release predicts negative flow-x and clamps with
          ``min(x, 0)``.) Training mode returns the raw, un-clamped predictions: a ReLU there
          would zero the gradient of every pixel predicted below zero, and a model pushed
          negative (e.g. by a loss spike) would then predict 0 forever. The targets are
          non-negative, so the loss pulls such predictions back up. Eval mode clamps with a
          ReLU, so ``Prediction.disparity`` is never negative. The raw prediction is also what
          the learned up-sampling passes to the next level.
        - **Units**: every scale's prediction head regresses disparity directly in pixels of the
          input resolution (targets at a coarse scale are down-sampled, not divided by the
          scale), so ``disparities[s]`` needs no rescaling.
        - **Input**: RGB in ``[0, 1]``, any ``H, W``. The model subtracts the fixed per-channel
          ``input_mean``, pads the bottom and right edges by edge replication up to a multiple of
          64, and crops every output back: scale ``s`` (factor ``2**s``) keeps the top-left
          ``ceil(H / 2**s) x ceil(W / 2**s)`` cells, the ones that cover input pixels.
        - **Initialisation**: Kaiming-normal (fan-in, leaky-ReLU slope ``negative_slope``) for
          every conv and transposed conv, zero biases. The 1->1 prediction up-samplers start as
          bilinear interpolation, so the coarse-to-fine refinement starts from a plain up-sampled
          prediction. Zero confidence-head biases make the initial confidence about 0.5.

    Args:
        width: multiplies every feature channel count (rounded, at least 1); the correlation
            keeps its ``2 * max_displacement + 1`` channels and the image its 3.
        confidence: add the per-scale confidence heads.
        confidence_hidden: hidden channels of each confidence head: ``n > 0`` is a 3x3 conv to
            ``n`` channels, a leaky ReLU and a 3x3 conv to the logit (it ranks errors better than
            one conv: see the reproduction study); ``0`` is the paper's single 3x3 conv.
        max_displacement: largest displacement of the correlation at 1/4 resolution
            (40 at 1/4 is +-160 px at full resolution).
        negative_slope: slope of the leaky ReLUs (0.1 in the release).
        input_mean: per-channel RGB mean subtracted from the ``[0, 1]`` input.
        generator: random generator for the initialisation (``None``: the global one).

    Shape:
        - Input: ``left``, ``right``: ``[B, 3, H, W]``.
        - Train mode: :class:`MultiScaleOutput` with 7 scales, finest first; scale ``s`` is
          ``[B, 1, ceil(H / 2**s), ceil(W / 2**s)]``.
        - Eval mode: :class:`Prediction` with ``[B, 1, H, W]`` disparity and confidence.

    Example:
        >>> model = DispFullNet(width=0.125, max_displacement=8)
        >>> left, right = torch.rand(1, 3, 70, 100), torch.rand(1, 3, 70, 100)
        >>> [d.shape[-2:] for d in model(left, right).disparities][:2]
        [torch.Size([70, 100]), torch.Size([35, 50])]
        >>> model.eval()(left, right).confidence.shape
        torch.Size([1, 1, 70, 100])
    """

    def __init__(
        self,
        *,
        width: float = 1.0,
        confidence: bool = True,
        confidence_hidden: int = 32,
        max_displacement: int = 40,
        negative_slope: float = 0.1,
        input_mean: Sequence[float] = (0.485, 0.456, 0.406),
        generator: torch.Generator | None = None,
    ) -> None:
        super().__init__()
        # The library's checks: NaN, infinities, bools (True as max_displacement 1) and
        # fractional counts are refused with the argument's name, not met deep in a layer.
        width = real_parameter("DispFullNet", "width", width, above=0.0)
        confidence = bool_parameter("DispFullNet", "confidence", confidence)
        confidence_hidden = int_parameter(
            "DispFullNet", "confidence_hidden", confidence_hidden, at_least=0)
        max_displacement = int_parameter(
            "DispFullNet", "max_displacement", max_displacement, at_least=0)
        negative_slope = real_parameter("DispFullNet", "negative_slope", negative_slope)
        if len(input_mean) != 3:
            raise ValueError(f"input_mean needs 3 values (RGB), got {len(input_mean)}")
        input_mean = [real_parameter("DispFullNet", "input_mean", m) for m in input_mean]
        self.width = width
        self.max_displacement = max_displacement
        self.negative_slope = negative_slope
        self.register_buffer(
            "input_mean", torch.tensor(list(input_mean)).view(1, 3, 1, 1), persistent=False
        )

        def ch(channels: int) -> int:
            return max(1, round(channels * width))

        def conv_lrelu(in_channels: int, out_channels: int, kernel: int, stride: int = 1):
            return nn.Sequential(
                _conv(in_channels, out_channels, kernel, stride),
                nn.LeakyReLU(negative_slope, inplace=True),
            )

        c1, c2, redir, c3, c4, c5, c6 = (ch(c) for c in (64, 128, 64, 256, 512, 512, 1024))
        # Shared encoder (applied to both views).
        self.conv1 = conv_lrelu(3, c1, 7, 2)
        self.conv2 = conv_lrelu(c1, c2, 5, 2)
        self.conv_redir = conv_lrelu(c2, redir, 1)
        self.conv3 = conv_lrelu(2 * max_displacement + 1 + redir, c3, 5, 2)
        self.conv3_1 = conv_lrelu(c3, c3, 3)
        self.conv4 = conv_lrelu(c3, c4, 3, 2)
        self.conv4_1 = conv_lrelu(c4, c4, 3)
        self.conv5 = conv_lrelu(c4, c5, 3, 2)
        self.conv5_1 = conv_lrelu(c5, c5, 3)
        self.conv6 = conv_lrelu(c5, c6, 3, 2)
        self.conv6_1 = conv_lrelu(c6, c6, 3)

        # Decoder, coarse to fine: (skip channels, deconv channels, iconv channels) per level,
        # for 1/32, 1/16, 1/8, 1/4, 1/2 and 1/1 (the last concatenates the normalised left image).
        levels = [
            (c5, ch(512), ch(512)),
            (c4, ch(256), ch(256)),
            (c3, ch(128), ch(128)),
            (c2, ch(64), ch(64)),
            (c1, ch(32), ch(32)),
            (3, ch(16), ch(32)),
        ]
        self.decoder = nn.ModuleList()
        head_channels = [c6]
        for skip_channels, deconv_channels, out_channels in levels:
            self.decoder.append(
                _DecoderLevel(
                    head_channels[-1], skip_channels, deconv_channels, out_channels, negative_slope
                )
            )
            head_channels.append(out_channels)
        # Heads are stored coarse to fine (pr6 ... pr0), like the decoder.
        self.prediction_heads = nn.ModuleList(_conv(c, 1, 3) for c in head_channels)
        self.confidence_heads = (
            nn.ModuleList(
                _confidence_head(c, confidence_hidden, negative_slope) for c in head_channels
            )
            if confidence
            else None
        )
        self._initialise(generator)

    @property
    def confidence(self) -> bool:
        """Whether the model has confidence heads."""
        return self.confidence_heads is not None

    def _initialise(self, generator: torch.Generator | None) -> None:
        gain = nn.init.calculate_gain("leaky_relu", self.negative_slope)
        for module in self.modules():
            if isinstance(module, nn.ConvTranspose2d):
                # Each output of a stride-s transposed conv sees in_channels * (k / s)^2 inputs.
                kh, kw = module.kernel_size
                sh, sw = module.stride
                fan_in = module.in_channels * (kh / sh) * (kw / sw)
            elif isinstance(module, nn.Conv2d):
                fan_in = module.in_channels * module.kernel_size[0] * module.kernel_size[1]
            else:
                continue
            with torch.no_grad():
                module.weight.normal_(0.0, gain / math.sqrt(fan_in), generator=generator)
                module.bias.zero_()
        for level in self.decoder:
            with torch.no_grad():
                level.upsample_prediction.weight.copy_(_bilinear_kernel(4))

    def forward(self, left: Tensor, right: Tensor) -> MultiScaleOutput | Prediction:
        """Predict disparity (and confidence) for a rectified pair; see the class docstring."""
        if left.dim() != 4 or left.shape[1] != 3 or left.shape != right.shape:
            raise ValueError(
                "DispFullNet expects left and right RGB images of the same shape [B, 3, H, W], "
                f"got {tuple(left.shape)} and {tuple(right.shape)}"
            )
        batch = left.shape[0]
        height, width = left.shape[-2:]
        image_left = self._preprocess(left)
        image_right = self._preprocess(right)

        # One call of the shared encoder on both views.
        both1 = self.conv1(torch.cat([image_left, image_right], dim=0))
        both2 = self.conv2(both1)
        conv1_left = both1[:batch]
        conv2_left, conv2_right = both2[:batch], both2[batch:]

        corr = correlation_1d(conv2_left, conv2_right, self.max_displacement)
        x = torch.cat([corr, self.conv_redir(conv2_left)], dim=1)
        conv3 = self.conv3_1(self.conv3(x))
        conv4 = self.conv4_1(self.conv4(conv3))
        conv5 = self.conv5_1(self.conv5(conv4))
        features = self.conv6_1(self.conv6(conv5))

        skips = (conv5, conv4, conv3, conv2_left, conv1_left, image_left)
        level_features = [features]
        predictions = [self.prediction_heads[0](features)]
        for level, head, skip in zip(self.decoder, self.prediction_heads[1:], skips, strict=True):
            features = level(features, predictions[-1], skip)
            level_features.append(features)
            predictions.append(head(features))

        if not self.training:
            disparity = F.relu(predictions[-1][..., :height, :width])
            conf = None
            if self.confidence_heads is not None:
                logit = self.confidence_heads[-1](level_features[-1])
                conf = torch.sigmoid(logit[..., :height, :width])
            return Prediction(disparity=disparity, confidence=conf)

        # Finest first; scale s keeps the cells covering the input.
        disparities = []
        for s, prediction in enumerate(reversed(predictions)):
            h, w = -(-height // 2**s), -(-width // 2**s)
            disparities.append(prediction[..., :h, :w])
        logits = None
        if self.confidence_heads is not None:
            logits = []
            for s, (head, feats) in enumerate(
                zip(reversed(self.confidence_heads), reversed(level_features), strict=True)
            ):
                h, w = -(-height // 2**s), -(-width // 2**s)
                logits.append(head(feats)[..., :h, :w])
            logits = tuple(logits)
        return MultiScaleOutput(disparities=tuple(disparities), logits=logits)

    def _preprocess(self, image: Tensor) -> Tensor:
        image = image - self.input_mean.to(image.dtype)
        height, width = image.shape[-2:]
        pad_bottom = -height % SIZE_MULTIPLE
        pad_right = -width % SIZE_MULTIPLE
        if pad_bottom or pad_right:
            image = F.pad(image, (0, pad_right, 0, pad_bottom), mode="replicate")
        return image


def _confidence_head(in_channels: int, hidden: int, negative_slope: float) -> nn.Module:
    """A 3x3 conv to one logit; with ``hidden`` channels, a 3x3 conv and a leaky ReLU before it."""
    if hidden == 0:
        return _conv(in_channels, 1, 3)
    return nn.Sequential(
        _conv(in_channels, hidden, 3),
        nn.LeakyReLU(negative_slope, inplace=True),
        _conv(hidden, 1, 3),
    )


def _bilinear_kernel(size: int) -> Tensor:
    """``[1, 1, size, size]`` kernel that makes a stride-2 transposed conv bilinear up-sampling."""
    factor = (size + 1) // 2
    center = factor - 0.5 if size % 2 == 0 else factor - 1
    taps = 1 - (torch.arange(size, dtype=torch.float32) - center).abs() / factor
    return (taps[:, None] * taps[None, :]).view(1, 1, size, size)
