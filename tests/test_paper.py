"""The paper's equations, each against an independent reference written from the text in numpy (float64).

Nothing here calls the module under test to compute the expected value: a reference only reads the module's
parameters (so both sides use the same fixed random weights) and recomputes the output from the paper's
definition with plain numpy loops and sums. Real-sized kernels (3x3, 5x5, 1x1), small widths and maps. Hold
this file against ``../shared/paper/TADP.tex``: Sec. III-B (TFRA, SC-Layer, MSFA Eq. 2), III-C (P-Stack Eq. 3,
DMap, height attention, Algorithm 1), CIA-SSD's IoU rectification and SECOND's box coder; the hyper-parameters
are asserted from the text (Sec. IV-A and III-D)."""

from __future__ import annotations

import math

import numpy as np
import pytest
import torch

from tadp.models.config import PostProcessConfig, TADHConfig, TFRANeckConfig, VoxelConfig, preset
from tadp.models.heads import TADH, HeadMaps
from tadp.models.msfa import MSFA
from tadp.models.tfra import TFRA, SCLayer, SelfCalibratedConv
from tadp.models.training.losses import LossWeights
from tadp.models.training.train import TrainConfig

TOLERANCE = 1e-5


# --- numpy building blocks, from their textbook definitions --------------------------------------------------

def a(t: torch.Tensor) -> np.ndarray:
    return t.detach().double().numpy()


def conv2d(x: np.ndarray, weight: np.ndarray, bias: np.ndarray | None = None, stride: int = 1,
           padding: int | None = None) -> np.ndarray:
    """x [C, H, W], weight [O, C, k, k] -> [O, H', W'] (zero padding, "same" by default)."""
    k = weight.shape[-1]
    padding = k // 2 if padding is None else padding
    c, h, w = x.shape
    padded = np.zeros((c, h + 2 * padding, w + 2 * padding))
    padded[:, padding:padding + h, padding:padding + w] = x
    out_h, out_w = (h + 2 * padding - k) // stride + 1, (w + 2 * padding - k) // stride + 1
    out = np.zeros((weight.shape[0], out_h, out_w))
    for i in range(k):
        for j in range(k):
            patch = padded[:, i:i + stride * out_h:stride, j:j + stride * out_w:stride]  # [C, H', W']
            out += np.einsum("oc,chw->ohw", weight[:, :, i, j], patch)
    return out + (0 if bias is None else bias[:, None, None])


def deconv2d(x: np.ndarray, weight: np.ndarray, stride: int) -> np.ndarray:
    """Transposed conv with kernel = stride: out[o, i*s + p, j*s + q] = sum_c x[c, i, j] w[c, o, p, q]."""
    c, h, w = x.shape
    out = np.zeros((weight.shape[1], h * stride, w * stride))
    for p in range(stride):
        for q in range(stride):
            out[:, p::stride, q::stride] = np.einsum("co,chw->ohw", weight[:, :, p, q], x)
    return out


def bn(x: np.ndarray, module: torch.nn.BatchNorm2d) -> np.ndarray:
    scale = a(module.weight) / np.sqrt(a(module.running_var) + module.eps)
    return (x - a(module.running_mean)[:, None, None]) * scale[:, None, None] + a(module.bias)[:, None, None]


def relu(x):
    return np.maximum(x, 0)


def sigmoid(x):
    return 1 / (1 + np.exp(-x))


def avg_pool(x: np.ndarray, k: int, stride: int, padding: int = 0) -> np.ndarray:
    """Average over the window's cells that lie inside the map (padding not counted)."""
    c, h, w = x.shape
    out_h, out_w = (h + 2 * padding - k) // stride + 1, (w + 2 * padding - k) // stride + 1
    out = np.zeros((c, out_h, out_w))
    for i in range(out_h):
        for j in range(out_w):
            y0, x0 = i * stride - padding, j * stride - padding
            window = x[:, max(y0, 0):min(y0 + k, h), max(x0, 0):min(x0 + k, w)]
            out[:, i, j] = window.mean(axis=(1, 2))
    return out


def bilinear_resize(x: np.ndarray, size: tuple[int, int]) -> np.ndarray:
    """Linear interpolation to ``size`` with half-pixel centres (source = (dst + 0.5) * in / out - 0.5)."""
    c, h, w = x.shape
    out = np.zeros((c, *size))
    for i in range(size[0]):
        for j in range(size[1]):
            sy = max((i + 0.5) * h / size[0] - 0.5, 0.0)
            sx = max((j + 0.5) * w / size[1] - 0.5, 0.0)
            y0, x0 = min(int(sy), h - 1), min(int(sx), w - 1)
            y1, x1 = min(y0 + 1, h - 1), min(x0 + 1, w - 1)
            fy, fx = sy - y0, sx - x0
            out[:, i, j] = ((1 - fy) * (1 - fx) * x[:, y0, x0] + (1 - fy) * fx * x[:, y0, x1]
                            + fy * (1 - fx) * x[:, y1, x0] + fy * fx * x[:, y1, x1])
    return out


def deform_conv(x: np.ndarray, offset: np.ndarray, weight: np.ndarray, bias: np.ndarray) -> np.ndarray:
    """3x3 deformable conv, padding 1, stride 1 (Dai et al.): tap (i, j) of output (h, w) samples x bilinearly at
    (h - 1 + i + dy, w - 1 + j + dx), zero outside; offsets (dy, dx) per tap, tap-major."""
    c, height, width = x.shape

    def sample(ch, y, xx):
        total = 0.0
        y0, x0 = math.floor(y), math.floor(xx)
        for yy, wy in ((y0, 1 - (y - y0)), (y0 + 1, y - y0)):
            for xq, wx in ((x0, 1 - (xx - x0)), (x0 + 1, xx - x0)):
                if 0 <= yy < height and 0 <= xq < width:
                    total += wy * wx * x[ch, yy, xq]
        return total

    out = np.zeros((weight.shape[0], height, width))
    for h in range(height):
        for w in range(width):
            for tap in range(9):
                i, j = divmod(tap, 3)
                y, xx = h - 1 + i + offset[2 * tap, h, w], w - 1 + j + offset[2 * tap + 1, h, w]
                values = np.array([sample(ch, y, xx) for ch in range(c)])
                out[:, h, w] += weight[:, :, i, j] @ values
    return out + bias[:, None, None]


def conv_bn_seq(x, seq, stride=1, act=False):
    """A project ``conv_bn`` / ``conv_bn_relu`` block: [Conv2d, BatchNorm2d(, ReLU)]."""
    y = bn(conv2d(x, a(seq[0].weight), None, stride), seq[1])
    return relu(y) if act else y


def deconv_bn_relu_seq(x, seq):
    return relu(bn(deconv2d(x, a(seq[0].weight), seq[0].stride[0]), seq[1]))


def randomize(module: torch.nn.Module, seed: int) -> torch.nn.Module:
    """Fixed random weights everywhere, BatchNorm statistics included, in eval mode and float64."""
    g = torch.Generator().manual_seed(seed)
    with torch.no_grad():
        for name, p in module.named_parameters():
            p.copy_(torch.randn(p.shape, generator=g) * (0.5 if p.dim() > 1 else 0.2))
        for m in module.modules():
            if isinstance(m, torch.nn.BatchNorm2d):
                m.running_mean.copy_(torch.randn(m.running_mean.shape, generator=g) * 0.1)
                m.running_var.copy_(torch.rand(m.running_var.shape, generator=g) + 0.5)
    return module.double().eval()


def close(got: torch.Tensor, expected: np.ndarray) -> None:
    got = a(got)
    assert got.shape == expected.shape
    np.testing.assert_allclose(got, expected, atol=TOLERANCE, rtol=TOLERANCE)


# --- references of the paper's modules ----------------------------------------------------------------------

def scconv_ref(x: np.ndarray, m: SelfCalibratedConv) -> np.ndarray:
    """SCConv (Liu et al., CVPR 2020): split by 1x1 reductions; plain half K1; calibrated half
    Y = K4(K3(X) * sigmoid(X + Up(K2(AvgPool_r(X))))) with linear up-sampling ("k3 mode")."""
    calibrated = conv_bn_seq(x, m.reduce_calibrated, act=True)
    plain = conv_bn_seq(x, m.reduce_plain, act=True)
    rate = m.k2[0].kernel_size
    pooled = avg_pool(calibrated, rate, rate)
    context = bilinear_resize(bn(conv2d(pooled, a(m.k2[1].weight)), m.k2[2]), calibrated.shape[1:])
    gate = sigmoid(calibrated + context)
    k3 = conv_bn_seq(calibrated, m.k3)
    y1 = relu(conv_bn_seq(k3 * gate, m.k4))
    y2 = relu(conv_bn_seq(plain, m.k1))
    return np.concatenate([y1, y2])


def sclayer_ref(x: np.ndarray, m: SCLayer) -> np.ndarray:
    """SC-Layer: SCConv 3x3, SCConv 5x5, then a 1x1 ("fully connected") layer."""
    return conv_bn_seq(scconv_ref(scconv_ref(x, m.sc1), m.sc2), m.project, act=True)


def tfra_ref(x: np.ndarray, m: TFRA) -> tuple[np.ndarray, ...]:
    """TFRA (Fig. 2b): geometric / structural / semantic branches at strides 1 / 2 / 4, each refined by an
    SC-Layer with a self-residual; downward residuals (strided conv) into the coarser branch, upward residuals
    (deconvolution) back; deconvolutions unify all three to stride 1."""
    g0 = conv_bn_seq(x, m.stem_geometric, act=True)
    s0 = conv_bn_seq(g0, m.stem_structural, stride=2, act=True)
    m0 = conv_bn_seq(s0, m.stem_semantic, stride=2, act=True)
    g = g0 + sclayer_ref(g0, m.refine_geometric)
    s = s0 + sclayer_ref(s0, m.refine_structural) + conv_bn_seq(g, m.down_geometric, stride=2, act=True)
    sem = m0 + sclayer_ref(m0, m.refine_semantic) + conv_bn_seq(s, m.down_structural, stride=2, act=True)
    s = s + deconv_bn_relu_seq(sem, m.up_semantic)
    g = g + deconv_bn_relu_seq(s, m.up_structural)
    return (conv_bn_seq(g, m.unify_geometric, act=True), deconv_bn_relu_seq(s, m.unify_structural),
            deconv_bn_relu_seq(sem, m.unify_semantic))


def msfa_ref(levels: list[np.ndarray], m: MSFA) -> np.ndarray:
    """Eq. 2 for every ordered pair (m, n), m != n: M = P(x_n) * B(C(x_m)), F = B(C(M + x_m)), P a 3x3 average
    pooling; then SFA: per-pixel softmax over the six F of 1x1-conv logits, and the weighted sum."""
    pairs = [(i, j) for i in range(len(levels)) for j in range(len(levels)) if i != j]
    mapped, logits = [], []
    for k, (i, j) in enumerate(pairs):
        mapping = avg_pool(levels[j], 3, 1, 1) * conv_bn_seq(levels[i], m.target_transform[i])
        f = conv_bn_seq(mapping + levels[i], m.pair_transform[k])
        mapped.append(f)
        logits.append(conv2d(f, a(m.fusion_logit[k].weight), a(m.fusion_logit[k].bias))[0])
    logits = np.stack(logits)
    weights = np.exp(logits - logits.max(axis=0)) / np.exp(logits - logits.max(axis=0)).sum(axis=0)
    return sum(weights[k][None] * f for k, f in enumerate(mapped))


def tadh_ref(x: np.ndarray, geometric: np.ndarray | None, m: TADH) -> dict[str, np.ndarray]:
    """TADH: the prediction line (1x1 convs); P-Stack Eq. 3, X_k = B(ReLU(C_k(X_{k-1}))); the DMap from the
    concatenated stack plus the X_N residual, with height attention DMap * (1 + sigmoid(C(geometric)));
    Algorithm 1: class by the weight module (geometric mean of the two probabilities), box and direction by
    deformable convolution with the D_box offsets, IoU by (D_iou + P_iou) / 2."""
    line = {name: conv2d(x, a(conv.weight), a(conv.bias))
            for name, conv in (("cls", m.conv_cls), ("box", m.conv_box), ("dir", m.conv_dir_cls), ("iou", m.conv_iou))}
    stack, h = [], x
    for layer in m.perception_stack:
        h = bn(relu(conv2d(h, a(layer[0].weight))), layer[2])
        stack.append(h)
    dmap = conv2d(np.concatenate(stack), a(m.dmap.weight), a(m.dmap.bias)) + stack[-1]
    if geometric is not None:
        dmap = dmap * (1 + sigmoid(conv2d(geometric, a(m.height_attention.weight), a(m.height_attention.bias))))
    d_cls = conv2d(dmap, a(m.fc_cls.weight), a(m.fc_cls.bias))
    d_box = conv2d(dmap, a(m.fc_box.weight), a(m.fc_box.bias))
    d_iou = conv2d(dmap, a(m.fc_iou.weight), a(m.fc_iou.bias))
    return {"cls": np.sqrt(sigmoid(line["cls"]) * sigmoid(d_cls)),
            "box": deform_conv(line["box"], d_box, a(m.deform_box.weight), a(m.deform_box.bias)),
            "dir": deform_conv(line["dir"], d_box, a(m.deform_dir.weight), a(m.deform_dir.bias)),
            "iou": (d_iou + line["iou"]) / 2}


# --- the module under test against each reference ----------------------------------------------------------

@pytest.fixture(scope="module")
def feature_map():
    return torch.from_numpy(np.random.default_rng(0).normal(0, 1, (1, 8, 16, 16)))


@pytest.mark.parametrize("kernel", [3, 5])
def test_scconv(feature_map, kernel):
    module = randomize(SelfCalibratedConv(8, 8, kernel, pooling_rate=4), seed=kernel)
    with torch.no_grad():
        close(module(feature_map)[0], scconv_ref(a(feature_map[0]), module))


def test_sc_layer(feature_map):
    module = randomize(SCLayer(8, (3, 5), pooling_rate=4), seed=1)
    with torch.no_grad():
        close(module(feature_map)[0], sclayer_ref(a(feature_map[0]), module))


def test_tfra_wiring(feature_map):
    config = TFRANeckConfig(branch_channels=(4, 6, 8), unified_channels=5, kernels=(3, 5), pooling_rate=2)
    module = randomize(TFRA(config, 8), seed=2)
    with torch.no_grad():
        got = module(feature_map)
    for level, expected in zip(got, tfra_ref(a(feature_map[0]), module)):
        close(level[0], expected)


def test_msfa_eq2_and_the_sfa_softmax():
    module = randomize(MSFA(4), seed=3)
    levels = [torch.from_numpy(np.random.default_rng(k).normal(0, 1, (1, 4, 8, 8))) for k in range(3)]
    with torch.no_grad():
        close(module(levels)[0], msfa_ref([a(x[0]) for x in levels], module))


@pytest.mark.parametrize("height_attention", [True, False])
def test_tadh_pstack_dmap_height_attention_and_algorithm_1(height_attention):
    config = TADHConfig(stack_depth=4, stack_channels=6, height_attention=height_attention)
    module = randomize(TADH(config, 8, num_anchors=2, num_classes=1, num_dir_bins=2,
                            geometric_channels=5 if height_attention else None), seed=4)
    rng = np.random.default_rng(5)
    x = torch.from_numpy(rng.normal(0, 1, (1, 8, 6, 7)))
    geometric = torch.from_numpy(rng.normal(0, 1, (1, 5, 6, 7))) if height_attention else None
    with torch.no_grad():
        maps = module(x, geometric)
    expected = tadh_ref(a(x[0]), None if geometric is None else a(geometric[0]), module)
    close(maps.cls_probs[0], expected["cls"])
    close(maps.box[0], expected["box"])
    close(maps.dir[0], expected["dir"])
    close(maps.iou[0], expected["iou"])


# --- decoding: SECOND's residual coder, OpenPCDet's direction bins, CIA-SSD's IoU rectification -------------

def decode_ref(deltas: np.ndarray, anchor: np.ndarray, dir_bin: int, post: PostProcessConfig) -> np.ndarray:
    xa, ya, za, la, wa, ha, ra = anchor
    diagonal = math.hypot(la, wa)
    x, y, z = deltas[0] * diagonal + xa, deltas[1] * diagonal + ya, deltas[2] * ha + za
    l, w, h = math.exp(deltas[3]) * la, math.exp(deltas[4]) * wa, math.exp(deltas[5]) * ha
    yaw = deltas[6] + ra
    period = 2 * math.pi / post.num_dir_bins
    shifted = yaw - post.dir_offset
    wrapped = shifted - math.floor(shifted / period + post.dir_limit_offset) * period
    return np.array([x, y, z, l, w, h, wrapped + post.dir_offset + period * dir_bin])


def test_decoding_and_the_cia_ssd_rectification_with_iou_values_other_than_one():
    model = __import__("tadp.models", fromlist=["build_model"]).build_model("tiny")
    count = model.anchors.shape[0]
    height, width = model.config.bev_shape
    per_location = count // (height * width)
    rng = np.random.default_rng(6)
    cls = rng.uniform(0, 1, (1, per_location, height, width))
    box = rng.normal(0, 0.5, (1, per_location * 7, height, width))
    direction = rng.normal(0, 1, (1, per_location * 2, height, width))
    iou = rng.uniform(-1.2, 1.2, (1, per_location, height, width))  # past [-1, 1] too: the clamp matters
    maps = HeadMaps(*(torch.from_numpy(t).float() for t in (cls, box, direction, iou)))
    with torch.no_grad():
        every = model.decode_all(maps)
    post = model.config.post
    anchors = a(model.anchors)
    for index in rng.choice(count, 200, replace=False):
        cell, k = divmod(int(index), per_location)
        row, col = divmod(cell, width)
        quality = min(max((iou[0, k, row, col] + 1) / 2, 0.0), 1.0)
        score = cls[0, k, row, col] * quality ** 4
        assert float(every.scores[index]) == pytest.approx(score, rel=1e-5, abs=1e-7)
        dir_bin = int(np.argmax(direction[0, 2 * k:2 * k + 2, row, col]))
        expected = decode_ref(box[0, 7 * k:7 * k + 7, row, col], anchors[index], dir_bin, post)
        np.testing.assert_allclose(a(every.boxes[index]), expected, rtol=1e-5, atol=1e-4)


# --- hyper-parameters, from the paper's text ----------------------------------------------------------------

def test_hyper_parameters_are_the_papers():
    # Sec. III-D: lambda = 1 (cls), mu = 1 (iou), omega = 2 (box), delta = 0.2 (dir).
    assert LossWeights() == LossWeights(cls=1.0, iou=1.0, box=2.0, dir=0.2)
    # Sec. IV-A: batch 4, 60 epochs, Adam at 0.003 decayed by 0.4 every ten epochs.
    schedule = TrainConfig()
    assert (schedule.batch_size, schedule.epochs, schedule.lr, schedule.lr_decay, schedule.lr_decay_every) == \
        (4, 60, 0.003, 0.4, 10)
    # Table 2's best row, TADH with GIoU: Eq. 4's GIoU loss is on by default.
    assert schedule.giou is True
    # Focal loss as in CIA-SSD / SECOND: alpha 0.25, gamma 2.
    from tadp.models.training.losses import focal_loss
    assert focal_loss.__defaults__ == (0.25, 2.0)
    # Sec. IV-A: voxels 0.05 x 0.05 x 0.1 m, a 1408 x 1600 x 40 grid; SECOND's caps (5 points a voxel; 16,000
    # voxels in training, 40,000 at inference).
    voxel = preset("tadp_kitti_car").voxel
    assert voxel.voxel_size == (0.05, 0.05, 0.1) and voxel.grid_size == (1408, 1600, 40)
    assert (voxel.max_points_per_voxel, voxel.max_voxels_train, voxel.max_voxels_infer) == (5, 16000, 40000)
    assert VoxelConfig() == voxel
    # Sec. IV-A: SC-layer kernels 3 and 5, N = 4 in the P-Stack; SCNet's pooling rate r = 4; height attention on.
    full = preset("tadp_kitti_car")
    assert full.neck.kernels == (3, 5) and full.neck.pooling_rate == 4
    assert full.head.stack_depth == 4 and full.head.height_attention
    # Our documented widths (docs/model.md): branches 64 / 128 / 256 unified to 128; P-Stack 64 wide.
    assert full.neck.branch_channels == (64, 128, 256) and full.neck.unified_channels == 128
    assert full.head.stack_channels == 64
    # CIA-SSD's rectification power and OpenPCDet's direction bins.
    assert (full.post.iou_power, full.post.num_dir_bins, full.post.dir_offset) == (4.0, 2, 0.78539)
