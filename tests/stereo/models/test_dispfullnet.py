"""DispFullNet: the published size and layers, output contract, gradients, precision and layout."""

import math

import pytest
import torch
import torch.nn.functional as F
from focused_stereo.models import DispFullNet, MultiScaleOutput, Prediction
from focused_stereo.models.correlation import correlation_1d_reference
from torch import nn

PUBLISHED_PARAMETERS = 42_444_413
# Head inputs at width 1.0: 1024, 512, 256, 128, 64, 32 and 32 channels (2048 in all), 7 heads.
PAPER_HEAD_PARAMETERS = 9 * 2048 + 7  # one 3x3 conv to a logit each: 18,439
HIDDEN_HEAD_PARAMETERS = 32 * 9 * 2048 + 7 * (32 + 9 * 32 + 1)  # conv to 32, conv to 1: 592,071


def count(model):
    return sum(p.numel() for p in model.parameters())


def tiny(**kwargs):
    kwargs.setdefault("width", 0.125)
    kwargs.setdefault("max_displacement", 6)
    kwargs.setdefault("generator", torch.Generator().manual_seed(0))
    return DispFullNet(**kwargs)


def random_pair(b, h, w, seed=0):
    g = torch.Generator().manual_seed(seed)
    return torch.rand(b, 3, h, w, generator=g), torch.rand(b, 3, h, w, generator=g)


def test_published_parameter_count():
    assert count(DispFullNet(width=1.0, confidence=False)) == PUBLISHED_PARAMETERS


def test_confidence_heads_parameter_count():
    with_heads = count(DispFullNet(width=1.0, confidence=True))
    assert with_heads - PUBLISHED_PARAMETERS == HIDDEN_HEAD_PARAMETERS
    paper_heads = count(DispFullNet(width=1.0, confidence=True, confidence_hidden=0))
    assert paper_heads - PUBLISHED_PARAMETERS == PAPER_HEAD_PARAMETERS


# The published layer table (CRL's deploy_kitti.prototxt), written out independently of the model:
# module -> (kernel, stride, padding, channels in, channels out at width 1.0, leaky ReLU after).
ENCODER = {
    "conv1.0": (7, 2, 3, 3, 64, True),
    "conv2.0": (5, 2, 2, 64, 128, True),
    "conv_redir.0": (1, 1, 0, 128, 64, True),
    "conv3.0": (5, 2, 2, 81 + 64, 256, True),
    "conv3_1.0": (3, 1, 1, 256, 256, True),
    "conv4.0": (3, 2, 1, 256, 512, True),
    "conv4_1.0": (3, 1, 1, 512, 512, True),
    "conv5.0": (3, 2, 1, 512, 512, True),
    "conv5_1.0": (3, 1, 1, 512, 512, True),
    "conv6.0": (3, 2, 1, 512, 1024, True),
    "conv6_1.0": (3, 1, 1, 1024, 1024, True),
}
# Decoder levels, 1/32 to 1/1: (features in, skip channels, deconv out, iconv out).
LEVELS = [(1024, 512, 512, 512), (512, 512, 256, 256), (256, 256, 128, 128),
          (128, 128, 64, 64), (64, 64, 32, 32), (32, 3, 16, 32)]
LAYERS = dict(ENCODER)
for _i, (_c, _skip, _up, _out) in enumerate(LEVELS):
    LAYERS[f"decoder.{_i}.deconv.0"] = (4, 2, 1, _c, _up, True)
    LAYERS[f"decoder.{_i}.upsample_prediction"] = (4, 2, 1, 1, 1, False)
    LAYERS[f"decoder.{_i}.iconv"] = (3, 1, 1, _skip + _up + 1, _out, False)  # no activation
for _i, _c in enumerate([1024] + [level[-1] for level in LEVELS]):  # pr6 ... pr0
    LAYERS[f"prediction_heads.{_i}"] = (3, 1, 1, _c, 1, False)


def test_layer_table():
    layers = {
        name: (m.kernel_size, m.stride, m.padding, m.in_channels, m.out_channels)
        for name, m in DispFullNet(confidence=False).named_modules()
        if isinstance(m, nn.Conv2d | nn.ConvTranspose2d)
    }
    expected = {name: ((k, k), (s, s), (p, p), c_in, c_out)
                for name, (k, s, p, c_in, c_out, _) in LAYERS.items()}
    assert layers == expected


def table_forward(model, left, right):
    """The training-mode output computed from the layer table with the model's weights."""
    modules = dict(model.named_modules())

    def layer(name, x):
        _, stride, padding, *_, lrelu = LAYERS[name]  # the kernel is the weight's
        m = modules[name]
        op = F.conv_transpose2d if isinstance(m, nn.ConvTranspose2d) else F.conv2d
        x = op(x, m.weight, m.bias, stride=stride, padding=padding)
        return F.leaky_relu(x, 0.1) if lrelu else x

    def confidence_head(head, x):
        if isinstance(head, nn.Conv2d):  # the paper's single conv
            return F.conv2d(x, head.weight, head.bias, padding=1)
        x = F.leaky_relu(F.conv2d(x, head[0].weight, head[0].bias, padding=1), 0.1)
        return F.conv2d(x, head[2].weight, head[2].bias, padding=1)

    height, width = left.shape[-2:]
    pad = (0, -width % 64, 0, -height % 64)  # bottom and right, by edge replication
    mean = torch.tensor([0.485, 0.456, 0.406]).view(1, 3, 1, 1)
    image_l, image_r = (F.pad(x - mean, pad, mode="replicate") for x in (left, right))
    conv1_l, conv1_r = layer("conv1.0", image_l), layer("conv1.0", image_r)
    conv2_l, conv2_r = layer("conv2.0", conv1_l), layer("conv2.0", conv1_r)
    x = torch.cat([correlation_1d_reference(conv2_l, conv2_r, model.max_displacement),
                   layer("conv_redir.0", conv2_l)], dim=1)
    encoder = {}
    for name in ("conv3", "conv3_1", "conv4", "conv4_1", "conv5", "conv5_1", "conv6", "conv6_1"):
        x = encoder[name] = layer(f"{name}.0", x)
    skips = [encoder["conv5_1"], encoder["conv4_1"], encoder["conv3_1"], conv2_l, conv1_l, image_l]
    features = [x]
    predictions = [layer("prediction_heads.0", x)]
    for i, skip in enumerate(skips):
        up = layer(f"decoder.{i}.deconv.0", x)
        up_prediction = layer(f"decoder.{i}.upsample_prediction", predictions[-1])
        x = layer(f"decoder.{i}.iconv", torch.cat([skip, up, up_prediction], dim=1))
        features.append(x)
        predictions.append(layer(f"prediction_heads.{i + 1}", x))
    logits = [confidence_head(head, f) for head, f in zip(model.confidence_heads, features,
                                                         strict=True)]
    # Finest first, each scale cropped to the cells that cover the input.
    crops = [(..., slice(0, -(-height // 2**s)), slice(0, -(-width // 2**s))) for s in range(7)]
    return ([p[c] for p, c in zip(predictions[::-1], crops, strict=True)],
            [g[c] for g, c in zip(logits[::-1], crops, strict=True)])


@pytest.mark.parametrize("hidden", [0, 32])
def test_forward_follows_the_layer_table(hidden):
    # Wiring, activations, strides, paddings, correlation, preprocessing and crops: none of them
    # changes a parameter count. An odd size pads both dimensions; bias noise makes every bias
    # count (they start at zero).
    model = tiny(confidence_hidden=hidden).train()
    with torch.no_grad():
        for p in model.parameters():
            if p.dim() == 1:
                p.normal_(0, 0.1, generator=torch.Generator().manual_seed(p.numel()))
    left, right = random_pair(2, 70, 100)
    with torch.no_grad():
        out = model(left, right)
        disparities, logits = table_forward(model, left, right)
    for s in range(7):
        torch.testing.assert_close(out.disparities[s], disparities[s])
        torch.testing.assert_close(out.logits[s], logits[s])


@pytest.mark.parametrize("width", [0.5, 0.25, 0.01])
def test_width_scales_channels(width):
    model = DispFullNet(width=width, confidence=False, max_displacement=40)
    assert model.conv1[0].out_channels == max(1, round(64 * width))
    assert model.conv6_1[0].out_channels == max(1, round(1024 * width))
    # The correlation keeps its 2D + 1 channels whatever the width.
    assert model.conv3[0].in_channels == 81 + max(1, round(64 * width))
    assert model.decoder[-1].deconv[0].out_channels == max(1, round(16 * width))
    assert count(model) < PUBLISHED_PARAMETERS * max(width, 0.01) ** 2 * 1.5 + 50_000


@pytest.mark.parametrize(("h", "w"), [(64, 128), (70, 100), (33, 47), (5, 7), (130, 65)])
def test_train_output_shapes(h, w):
    model = tiny().train()
    out = model(*random_pair(2, h, w))
    assert isinstance(out, MultiScaleOutput)
    assert len(out.disparities) == len(out.logits) == 7
    for s, (disparity, logits) in enumerate(zip(out.disparities, out.logits, strict=True)):
        expected = (2, 1, math.ceil(h / 2**s), math.ceil(w / 2**s))
        assert disparity.shape == expected
        assert logits.shape == expected


def shifted_down(model, bias=-5.0):
    """Push every scale's raw prediction below zero through the prediction heads' biases."""
    with torch.no_grad():
        for head in model.prediction_heads:
            head.bias.fill_(bias)
    return model


def test_train_predictions_are_raw_and_keep_gradients_below_zero():
    # A ReLU in training mode would give negative predictions zero gradient (a dead model).
    model = shifted_down(tiny()).train()
    out = model(*random_pair(2, 40, 60))
    finest = out.disparities[0]
    assert (finest < 0).any()
    # Non-negative targets: the L1 gradient pulls the negative pixels up, and it reaches the head.
    F.l1_loss(finest, torch.full_like(finest, 3.0)).backward()
    bias_grad = model.prediction_heads[-1].bias.grad
    assert bias_grad is not None and bias_grad.item() < 0


def test_eval_disparity_is_clamped_at_zero():
    model = shifted_down(tiny())
    left, right = random_pair(2, 40, 60)
    with torch.no_grad():
        raw = model.train()(left, right).disparities[0]
        prediction = model.eval()(left, right)
    assert (raw < 0).any()
    assert (prediction.disparity >= 0).all()
    torch.testing.assert_close(prediction.disparity, raw.clamp_min(0))


def test_without_confidence_heads():
    model = tiny(confidence=False)
    left, right = random_pair(1, 40, 60)
    assert not model.confidence
    assert model.train()(left, right).logits is None
    prediction = model.eval()(left, right)
    assert isinstance(prediction, Prediction)
    assert prediction.confidence is None
    assert prediction.disparity.shape == (1, 1, 40, 60)


def test_eval_output_is_finest_train_scale():
    model = tiny()
    left, right = random_pair(2, 45, 70)
    with torch.no_grad():
        train_out = model.train()(left, right)
        prediction = model.eval()(left, right)
    assert prediction.disparity.shape == prediction.confidence.shape == (2, 1, 45, 70)
    torch.testing.assert_close(prediction.disparity, F.relu(train_out.disparities[0]))
    torch.testing.assert_close(prediction.confidence, torch.sigmoid(train_out.logits[0]))
    assert ((prediction.confidence > 0) & (prediction.confidence < 1)).all()
    # Zero confidence-head biases: the initial confidence is moderate.
    assert 0.3 < prediction.confidence.median() < 0.7


def test_padding_then_crop():
    # Any size is replicate-padded at the bottom/right to a multiple of 64, outputs cropped back.
    model = tiny().train()
    left, right = random_pair(1, 50, 90)
    padded = [F.pad(x, (0, 128 - 90, 0, 64 - 50), mode="replicate") for x in (left, right)]
    with torch.no_grad():
        out = model(left, right)
        out_padded = model(*padded)
    for s, (a, b) in enumerate(zip(out.disparities, out_padded.disparities, strict=True)):
        h, w = math.ceil(50 / 2**s), math.ceil(90 / 2**s)
        torch.testing.assert_close(a, b[..., :h, :w])


def test_every_parameter_gets_a_gradient():
    model = tiny().train()
    out = model(*random_pair(2, 128, 192))
    loss = sum(d.mean() for d in out.disparities) + sum(g.mean() for g in out.logits)
    loss.backward()
    for name, p in model.named_parameters():
        assert p.grad is not None, name
        assert torch.isfinite(p.grad).all(), name
        assert p.grad.abs().sum() > 0, name


def test_deterministic_under_fixed_seed():
    left, right = random_pair(1, 64, 96)

    def train_two_steps(seed):
        model = tiny(generator=torch.Generator().manual_seed(seed))
        optimiser = torch.optim.Adam(model.parameters(), lr=1e-3)
        for _ in range(2):
            out = model(left, right)
            loss = sum(d.mean() for d in out.disparities) + out.logits[0].mean()
            optimiser.zero_grad()
            loss.backward()
            optimiser.step()
        return torch.cat([p.detach().flatten() for p in model.parameters()])

    first, again, other = train_two_steps(0), train_two_steps(0), train_two_steps(1)
    assert torch.equal(first, again)
    assert not torch.equal(first, other)


def test_kaiming_initialisation():
    model = DispFullNet(width=0.5, generator=torch.Generator().manual_seed(0))
    weight = model.conv6_1[0].weight
    fan_in = weight.shape[1] * 9
    expected_std = math.sqrt(2 / (1 + 0.1**2)) / math.sqrt(fan_in)
    assert abs(weight.std().item() / expected_std - 1) < 0.02
    assert all(m.bias.abs().max() == 0 for m in model.modules() if isinstance(m, torch.nn.Conv2d))


def test_learned_upsampling_starts_bilinear():
    # The 1->1 prediction up-samplers start as bilinear interpolation: constants stay constant.
    level = tiny().decoder[0]
    constant = torch.full((1, 1, 4, 6), 7.0)
    up = level.upsample_prediction(constant)
    assert up.shape == (1, 1, 8, 12)
    torch.testing.assert_close(up[..., 1:-1, 1:-1], torch.full((1, 1, 6, 10), 7.0))


def test_autocast_bfloat16():
    model = tiny().eval()
    left, right = random_pair(1, 64, 128)
    with torch.no_grad():
        reference = model(left, right)
        with torch.autocast("cpu", dtype=torch.bfloat16):
            low = model(left, right)
    assert low.disparity.dtype == torch.bfloat16
    assert torch.isfinite(low.disparity.float()).all()
    assert torch.isfinite(low.confidence.float()).all()
    scale = reference.disparity.abs().max()
    assert (low.disparity.float() - reference.disparity).abs().max() < 0.1 * scale + 1e-3
    assert (low.confidence.float() - reference.confidence).abs().max() < 0.05


def test_autocast_bfloat16_backward():
    model = tiny().train()
    with torch.autocast("cpu", dtype=torch.bfloat16):
        out = model(*random_pair(1, 64, 64))
        loss = sum(d.float().mean() for d in out.disparities)
        loss = loss + sum(g.float().mean() for g in out.logits)  # reaches the confidence heads
    loss.backward()
    for name, p in model.named_parameters():  # a missing gradient fails, not skips
        assert p.grad is not None, name
        assert torch.isfinite(p.grad).all(), name
        assert p.grad.abs().sum() > 0, name


def test_channels_last_matches_contiguous():
    model = tiny().eval()
    left, right = random_pair(2, 64, 96)
    with torch.no_grad():
        reference = model(left, right)
        model = model.to(memory_format=torch.channels_last)
        out = model(*(x.to(memory_format=torch.channels_last) for x in (left, right)))
    torch.testing.assert_close(out.disparity, reference.disparity, atol=1e-4, rtol=1e-4)
    torch.testing.assert_close(out.confidence, reference.confidence, atol=1e-5, rtol=1e-4)


def test_bad_arguments():
    for width, message in ((0.0, "needs width > 0"), (math.nan, "width must be finite"),
                           (math.inf, "width must be finite")):
        with pytest.raises(ValueError, match=f"DispFullNet.*{message}"):
            DispFullNet(width=width)
    with pytest.raises(ValueError, match="needs max_displacement >= 0"):
        DispFullNet(width=0.1, max_displacement=-1)
    # Each would otherwise build a model: True as 1 displacement (3 correlation channels), a
    # NaN mean as an all-NaN output; or fail deep in a layer with a message naming neither.
    bad = [("max_displacement", True), ("max_displacement", 2.5), ("confidence_hidden", 2.5),
           ("confidence", 1), ("negative_slope", math.nan), ("input_mean", (math.nan, 0.0, 0.0))]
    for name, value in bad:
        with pytest.raises((TypeError, ValueError), match=f"DispFullNet.*{name}"):
            DispFullNet(width=0.1, **{name: value})
    with pytest.raises(ValueError, match="input_mean"):
        DispFullNet(width=0.1, input_mean=(0.5,))
    with pytest.raises(TypeError):
        DispFullNet(0.5)  # keyword-only
    model = tiny()
    left, right = random_pair(1, 32, 32)
    with pytest.raises(ValueError, match=r"\[B, 3, H, W\]"):
        model(left, right[..., :16])
    with pytest.raises(ValueError, match=r"\[B, 3, H, W\]"):
        model(left[:, :1], right[:, :1])
