"""Deformable convolution via grid_sample, against a naive loop of the definition and onnxruntime's DeformConv."""

from __future__ import annotations

import math

import numpy as np
import onnxruntime as ort
import pytest
import torch
from onnx import TensorProto, helper

from tadp.models.ops.deform_conv import DeformConv2d, deform_conv2d, deform_conv2d_at


def bilinear(image: np.ndarray, y: float, x: float) -> float:
    """torchvision's bilinear_interpolate: zero outside (-1, H) x (-1, W), out-of-map corners read zero."""
    height, width = image.shape
    if y <= -1 or y >= height or x <= -1 or x >= width:
        return 0.0
    y0, x0 = math.floor(y), math.floor(x)
    ly, lx = y - y0, x - x0
    value = 0.0
    for yy, wy in ((y0, 1 - ly), (y0 + 1, ly)):
        for xx, wx in ((x0, 1 - lx), (x0 + 1, lx)):
            if 0 <= yy < height and 0 <= xx < width:
                value += wy * wx * image[yy, xx]
    return value


def pair(value) -> tuple[int, int]:
    return (value, value) if isinstance(value, int) else tuple(value)


def expected_fn(x, offset, weight, bias, stride, padding, dilation, mask):
    """The definition, one sample at a time, in float64. ``stride``, ``padding``, ``dilation``: an int or
    ``(y, x)``."""
    (stride_y, stride_x), (pad_y, pad_x), (dil_y, dil_x) = pair(stride), pair(padding), pair(dilation)
    x, offset, weight = (t.double().numpy() for t in (x, offset, weight))
    mask = None if mask is None else mask.double().numpy()
    batch, channels, height, width = x.shape
    out_channels, group_channels, kh, kw = weight.shape
    groups, taps = channels // group_channels, kh * kw
    out_h, out_w = offset.shape[-2:]
    offset_groups = offset.shape[1] // (2 * taps)
    per_offset_group = channels // offset_groups
    columns = np.zeros((batch, channels, taps, out_h, out_w))
    for b in range(batch):
        for c in range(channels):
            g = c // per_offset_group
            for i in range(kh):
                for j in range(kw):
                    k = i * kw + j
                    for ho in range(out_h):
                        for wo in range(out_w):
                            dy = offset[b, 2 * (g * taps + k), ho, wo]
                            dx = offset[b, 2 * (g * taps + k) + 1, ho, wo]
                            y = ho * stride_y - pad_y + i * dil_y + dy
                            xx = wo * stride_x - pad_x + j * dil_x + dx
                            v = bilinear(x[b, c], y, xx)
                            if mask is not None:
                                v *= mask[b, g * taps + k, ho, wo]
                            columns[b, c, k, ho, wo] = v
    out = np.zeros((batch, out_channels, out_h, out_w))
    per_group_out = out_channels // groups
    for o in range(out_channels):
        g = o // per_group_out
        cols = columns[:, g * group_channels:(g + 1) * group_channels].reshape(batch, -1, out_h, out_w)
        out[:, o] = np.einsum("k,bkhw->bhw", weight[o].reshape(-1), cols)
    if bias is not None:
        out += bias.double().numpy()[None, :, None, None]
    return out


def make_case(seed, kind, groups=1, offset_groups=1, stride=1, padding=1, dilation=1, modulated=True,
              batch=2, channels=4, height=6, width=5, out_channels=6, kernel=3):
    gen = torch.Generator().manual_seed(seed)
    (kh, kw), (sy, sx), (py, px), (dy, dx) = pair(kernel), pair(stride), pair(padding), pair(dilation)
    x = torch.randn(batch, channels, height, width, generator=gen)
    weight = torch.randn(out_channels, channels // groups, kh, kw, generator=gen)
    bias = torch.randn(out_channels, generator=gen)
    out_h = (height + 2 * py - dy * (kh - 1) - 1) // sy + 1
    out_w = (width + 2 * px - dx * (kw - 1) - 1) // sx + 1
    shape = (batch, 2 * offset_groups * kh * kw, out_h, out_w)
    if kind == "fractional":
        offset = 1.5 * torch.randn(shape, generator=gen)
    elif kind == "integer":
        offset = torch.randint(-2, 3, shape, generator=gen).float()
    else:  # far outside the map, mixed with in-map samples
        offset = torch.randn(shape, generator=gen) * 0.5
        far = torch.rand(shape, generator=gen) < 0.5
        offset[far] = 40.0 * torch.sign(torch.randn(int(far.sum()), generator=gen))
    mask = torch.rand(batch, offset_groups * kh * kw, out_h, out_w, generator=gen) if modulated else None
    return x, offset, weight, bias, stride, padding, dilation, mask


CASES = [
    dict(kind="fractional"), dict(kind="integer"), dict(kind="far"),
    dict(kind="fractional", modulated=False), dict(kind="far", modulated=False),
    dict(kind="fractional", stride=2, padding=0), dict(kind="fractional", dilation=2, padding=2),
    dict(kind="fractional", groups=2, offset_groups=2), dict(kind="integer", offset_groups=2),
    # Each axis its own: a rule that reads one axis's setting for the other fails one of these.
    dict(kind="fractional", dilation=(1, 2), padding=(1, 2)), dict(kind="fractional", dilation=(2, 1), padding=(2, 1)),
    dict(kind="fractional", stride=(2, 1), padding=(0, 1)), dict(kind="fractional", kernel=(3, 1), padding=(1, 0)),
]


@pytest.mark.parametrize("case", CASES, ids=lambda c: "-".join(f"{k}={v}" for k, v in c.items()))
def test_matches_definition(case):
    args = make_case(0, **case)
    got = deform_conv2d(args[0], args[1], args[2], args[3], *args[4:7], mask=args[7])
    np.testing.assert_allclose(got.numpy(), expected_fn(*args), atol=1e-4, rtol=0)


def onnxruntime_deform_conv(x, offset, weight, bias, stride, padding, dilation, mask):
    """onnxruntime's own ``DeformConv`` (ONNX opset 19) as an independent second reference."""
    groups = x.shape[1] // weight.shape[1]
    offset_groups = offset.shape[1] // (2 * weight.shape[2] * weight.shape[3])
    if mask is None:
        mask = torch.ones(offset.shape[0], offset.shape[1] // 2, *offset.shape[2:])
    names = ["X", "W", "offset", "B", "mask"]
    (pad_y, pad_x) = pair(padding)
    node = helper.make_node("DeformConv", names, ["Y"], kernel_shape=list(weight.shape[2:]),
                            strides=list(pair(stride)), pads=[pad_y, pad_x, pad_y, pad_x],
                            dilations=list(pair(dilation)), group=groups, offset_group=offset_groups)
    inputs = [helper.make_tensor_value_info(n, TensorProto.FLOAT, None) for n in names]
    graph = helper.make_graph([node], "deform", inputs, [helper.make_tensor_value_info("Y", TensorProto.FLOAT, None)])
    model = helper.make_model(graph, opset_imports=[helper.make_opsetid("", 19)])
    session = ort.InferenceSession(model.SerializeToString(), providers=["CPUExecutionProvider"])
    feeds = dict(zip(names, (t.float().numpy() for t in (x, weight, offset, bias, mask))))
    return session.run(None, feeds)[0]


@pytest.mark.parametrize("case", CASES, ids=lambda c: "-".join(f"{k}={v}" for k, v in c.items()))
def test_matches_onnxruntime_deform_conv(case):
    args = make_case(1, **case)
    got = deform_conv2d(args[0], args[1], args[2], args[3], *args[4:7], mask=args[7])
    np.testing.assert_allclose(got.numpy(), onnxruntime_deform_conv(*args), atol=1e-4, rtol=0)


def at_locations(dense: np.ndarray, locations: torch.Tensor) -> np.ndarray:
    """``[1, Cout, Ho, Wo]`` -> ``[K, Cout]`` at the flat locations."""
    return dense[0].reshape(dense.shape[1], -1)[:, locations.numpy()].T


@pytest.mark.parametrize("case", CASES, ids=lambda c: "-".join(f"{k}={v}" for k, v in c.items()))
def test_at_locations_matches_definition_and_the_dense_op(case):
    """Sampling only some outputs: the definition's values there, and the dense op's up to the GEMM's rounding.
    Locations in any order, repeated, first and last included."""
    x, offset, weight, bias, stride, padding, dilation, mask = make_case(4, batch=1, **case)
    out_h, out_w = offset.shape[-2:]
    locations = torch.tensor([out_h * out_w - 1, 0, 7 % (out_h * out_w), 0, (out_h * out_w) // 2])
    got = deform_conv2d_at(x, offset, weight, locations, bias, stride, padding, dilation, mask)
    assert got.shape == (len(locations), weight.shape[0]) and got.dtype == torch.float32
    expected = at_locations(expected_fn(x, offset, weight, bias, stride, padding, dilation, mask), locations)
    np.testing.assert_allclose(got.numpy(), expected, atol=1e-4, rtol=0)
    dense = deform_conv2d(x, offset, weight, bias, stride, padding, dilation, mask).numpy()
    np.testing.assert_allclose(got.numpy(), at_locations(dense, locations), atol=2e-6, rtol=1e-6)


def test_at_locations_float64_gradients_empty_and_errors():
    x, offset, weight, bias, stride, padding, dilation, mask = make_case(5, "fractional", batch=1, channels=2,
                                                                          height=4, width=4, out_channels=2)
    offset = offset.double() + 0.25  # off the kinks of bilinear interpolation
    inputs = [t.double().requires_grad_() for t in (x, offset, weight, bias, mask)]
    locations = torch.tensor([3, 9, 3, 15])

    def fn(x, offset, weight, bias, mask):
        return deform_conv2d_at(x, offset, weight, locations, bias, stride, padding, dilation, mask)

    assert fn(*inputs).dtype == torch.float64
    assert torch.autograd.gradcheck(fn, inputs, atol=1e-6)
    module = DeformConv2d(2, 2, 3, padding=1)
    assert module.at(x, offset.float(), torch.zeros(0, dtype=torch.int64)).shape == (0, 2)
    with pytest.raises(ValueError, match="batch of one"):
        module.at(x.repeat(2, 1, 1, 1), offset.float().repeat(2, 1, 1, 1), locations)
    with pytest.raises(ValueError, match="offset must be"):
        module.at(x, offset.float()[:, :17], locations)


def test_zero_offsets_are_plain_convolution():
    x, offset, weight, bias, *_ = make_case(2, "fractional", modulated=False)
    got = deform_conv2d(x, torch.zeros_like(offset), weight, bias, 1, 1, 1)
    torch.testing.assert_close(got, torch.nn.functional.conv2d(x, weight, bias, 1, 1), atol=1e-5, rtol=1e-5)


def test_float64_and_gradients():
    x, offset, weight, bias, stride, padding, dilation, mask = make_case(3, "fractional", batch=1, channels=2,
                                                                          height=4, width=4, out_channels=2)
    # Keep samples off integer positions, where bilinear interpolation has kinks that break finite differences.
    offset = offset.double() + 0.25
    inputs = [t.double().requires_grad_() for t in (x, offset, weight, bias, mask)]

    def fn(x, offset, weight, bias, mask):
        return deform_conv2d(x, offset, weight, bias, stride, padding, dilation, mask)

    assert fn(*inputs).dtype == torch.float64
    assert torch.autograd.gradcheck(fn, inputs, atol=1e-6)


def test_empty_batch():
    module = DeformConv2d(4, 6, 3, padding=1)
    out = module(torch.zeros(0, 4, 6, 5), torch.zeros(0, 18, 6, 5))
    assert out.shape == (0, 6, 6, 5)


def test_module_api_and_shape_errors():
    module = DeformConv2d(4, 6, 3, padding=1, bias=False)
    assert module.weight.shape == (6, 4, 3, 3) and module.bias is None
    with pytest.raises(ValueError, match="offset must be"):
        module(torch.zeros(1, 4, 6, 5), torch.zeros(1, 17, 6, 5))
    with pytest.raises(ValueError, match="mask must be"):
        module(torch.zeros(1, 4, 6, 5), torch.zeros(1, 18, 6, 5), torch.zeros(1, 8, 6, 5))
