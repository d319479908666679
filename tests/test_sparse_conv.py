"""Sparse convolution as gathered dense ops, against real spconv (CPU, one thread) and a dense slow reference."""

from __future__ import annotations

import numpy as np
import pytest
import torch
import torch.nn.functional as F

from tadp.models.ops import sparse as ours
from tadp.models.ops.sparse import index_maps
from support import KITTI_SHAPE, load_frame, voxel_indices



@pytest.fixture(autouse=True)
def one_thread():
    # spconv's CPU kernels give wrong features with more than one thread; compare single-threaded.
    previous = torch.get_num_threads()
    torch.set_num_threads(1)
    yield
    torch.set_num_threads(previous)


def spconv_module():
    try:
        import spconv.pytorch as spconv
    except ImportError:  # the dev extra installs it; CI must have it
        pytest.fail("spconv is not installed: `make setup` installs the dev extra with it")
    return spconv


def clustered_indices(rng: np.random.Generator, shape, count: int, batch_size: int = 1) -> np.ndarray:
    """Sites in blobs, as LiDAR returns cluster on surfaces: unique ``[V, 4]`` int32."""
    sites = []
    for b in range(batch_size):
        centres = rng.integers(0, shape, size=(max(count // 40, 1), 3))
        blob = centres[rng.integers(0, len(centres), count)] + rng.normal(0, 3, (count, 3)).round().astype(int)
        blob = np.clip(blob, 0, np.array(shape) - 1)
        blob = np.unique(blob, axis=0)
        sites.append(np.concatenate([np.full((len(blob), 1), b), blob], axis=1))
    return np.concatenate(sites).astype(np.int32)


def assert_same_sparse(ours_out, ref_out, atol=1e-4):
    """Output sites equal as sets; features at each site within ``atol``."""
    ours_sites = {tuple(r): i for i, r in enumerate(ours_out.indices.tolist())}
    ref_sites = [tuple(r) for r in ref_out.indices.tolist()]
    assert len(ours_sites) == len(ours_out.indices), "output sites are not unique"
    assert set(ours_sites) == set(ref_sites)
    assert list(ours_out.spatial_shape) == list(ref_out.spatial_shape)
    if ref_sites:
        order = torch.tensor([ours_sites[s] for s in ref_sites])
        diff = (ours_out.features[order] - ref_out.features).abs().max().item()
        assert diff <= atol, f"max abs diff {diff}"


LAYERS = [
    ("SubMConv3d", dict(kernel_size=3, padding=1)),
    ("SubMConv3d", dict(kernel_size=(3, 1, 3), dilation=(1, 1, 2))),
    ("SparseConv3d", dict(kernel_size=3, stride=2, padding=1)),
    ("SparseConv3d", dict(kernel_size=(3, 1, 1), stride=(2, 1, 1), padding=0)),  # OpenPCDet's conv_out
    ("SparseConv3d", dict(kernel_size=3, stride=1, padding=0)),
    ("SparseConv3d", dict(kernel_size=(2, 3, 2), stride=(1, 2, 3), padding=(1, 0, 1), dilation=(2, 1, 1))),
    # taps further apart than the stride and wider than two strides: 3 candidate outputs per axis
    ("SparseConv3d", dict(kernel_size=(3, 5, 3), stride=(2, 3, 2), padding=(2, 2, 0), dilation=(2, 2, 1))),
]


def run_both(layer, kwargs, indices, shape, batch_size, cin=4, cout=8, seed=0, max_sites=None):
    spconv = spconv_module()
    torch.manual_seed(seed)
    mine = getattr(ours, layer)(cin, cout, **kwargs)
    ref = getattr(spconv, layer)(cin, cout, **kwargs)
    ref.load_state_dict(mine.state_dict())
    idx = torch.from_numpy(indices)
    features = torch.randn(len(idx), cin)
    out_mine = mine(ours.SparseConvTensor(features, idx, shape, batch_size, max_sites=max_sites))
    out_ref = ref(spconv.SparseConvTensor(features, idx, shape, batch_size))
    return out_mine, out_ref


@pytest.mark.parametrize("frame", ["000008", "000003"])
@pytest.mark.parametrize("layer,kwargs", LAYERS[:4], ids=lambda v: str(v))
def test_matches_spconv_on_real_frames(kitti_dir, frame, layer, kwargs):
    indices = voxel_indices(load_frame(kitti_dir, frame))
    assert len(indices) > 10000
    assert_same_sparse(*run_both(layer, kwargs, indices, KITTI_SHAPE, 1))


@pytest.mark.parametrize("layer,kwargs", LAYERS, ids=lambda v: str(v))
@pytest.mark.parametrize("batch_size", [1, 2])
def test_matches_spconv_on_clustered_sites(layer, kwargs, batch_size):
    shape = [21, 60, 50]
    indices = clustered_indices(np.random.default_rng(7), shape, 3000, batch_size)
    assert_same_sparse(*run_both(layer, kwargs, indices, shape, batch_size))


@pytest.mark.parametrize("layer,kwargs", [entry for entry in LAYERS if entry[0] == "SparseConv3d"],
                         ids=lambda v: str(v))
@pytest.mark.parametrize("mask_bits", [index_maps._MASK_BITS, 7, 2], ids=lambda b: f"{b}-bit-words")
def test_output_sites_from_multi_word_z_masks(layer, kwargs, mask_bits, monkeypatch):
    """A regular conv picks the z of its output columns from the input columns' z occupancy, ``_MASK_BITS`` slots
    to an int32 word. On a grid of KITTI's second-level depth (23 padded slots: one 31-bit word) and on KITTI's
    input depth (43: two words), and with narrower words (4 to 22 of them), so that an output's window of z taps
    straddles words or skips a whole one (2-bit words, dilated taps 0, 2, 4). Against spconv."""
    monkeypatch.setattr(index_maps, "_MASK_BITS", mask_bits)
    for shape in ([21, 60, 50], [41, 30, 25]):
        indices = clustered_indices(np.random.default_rng(11), shape, 2500, batch_size=2)
        assert_same_sparse(*run_both(layer, kwargs, indices, shape, 2))


@pytest.mark.parametrize("layer,kwargs", [LAYERS[0], LAYERS[2], LAYERS[5]], ids=lambda v: str(v))
def test_int16_column_ids_up_to_their_bound(layer, kwargs):
    """Where the sites are known to be fewer than 65,536 (``max_sites``), the input level's column table is int16,
    ids 1..N stored as ``id - 32768``. At the bound itself, 65,535 sites (the last id stored as 32767, the empty
    column as -32768), the maps are still spconv's; one site more is an int32 table."""
    shape = [41, 100, 90]  # 43 padded z slots: two mask words
    indices = clustered_indices(np.random.default_rng(5), shape, 160000, batch_size=2)
    indices = indices[np.random.default_rng(6).permutation(len(indices))[:65535]]
    assert len(indices) == 65535
    assert_same_sparse(*run_both(layer, kwargs, indices, shape, 2, cout=2, max_sites=65535))
    table = index_maps.build_site_table(torch.from_numpy(indices), shape, 2, max_sites=65535)
    assert table.column_of_cell.dtype == torch.int16 and int(table.column_of_cell.max()) == 65535 - 32768
    assert index_maps.build_site_table(torch.from_numpy(indices), shape, 2, max_sites=65536).column_of_cell.dtype \
        == torch.int32


def test_more_sites_than_max_sites_is_an_error():
    indices = torch.tensor([[0, 0, 0, 0], [0, 1, 1, 1]], dtype=torch.int32)
    with pytest.raises(ValueError, match="max_sites=1"):
        ours.SparseConvTensor(torch.zeros(2, 4), indices, [4, 4, 4], 1, max_sites=1)


@pytest.mark.parametrize("frame", ["000005"])
def test_backbone_chain_matches_spconv_on_a_real_frame(kitti_dir, frame):
    """VoxelBackBone8x's geometry (three stride-2 convs, conv_out's (3, 1, 1) one), a few channels, on a full
    sweep: each strided conv past the first takes its candidates from the previous level's columns. With a bound
    on the sites below 65,536, as the detector passes its voxelizer's cap: the first level's column ids in int16."""
    spconv = spconv_module()

    def chain(lib):
        return lib.SparseSequential(
            lib.SubMConv3d(4, 4, 3, padding=1, indice_key="subm1"),
            lib.SparseConv3d(4, 4, 3, stride=2, padding=1, indice_key="spconv2"),
            lib.SubMConv3d(4, 4, 3, padding=1, indice_key="subm2"),
            lib.SparseConv3d(4, 4, 3, stride=2, padding=1, indice_key="spconv3"),
            lib.SparseConv3d(4, 4, 3, stride=2, padding=(0, 1, 1), indice_key="spconv4"),
            lib.SubMConv3d(4, 4, 3, padding=1, indice_key="subm4"),
            lib.SparseConv3d(4, 4, (3, 1, 1), stride=(2, 1, 1), padding=0, indice_key="spconv_down2"),
        )

    idx = torch.from_numpy(voxel_indices(load_frame(kitti_dir, frame)))
    assert len(idx) > 30000
    torch.manual_seed(0)
    mine, ref = chain(ours), chain(spconv)
    ref.load_state_dict(mine.state_dict())
    features = torch.randn(len(idx), 4)
    with torch.no_grad():
        out_mine = mine(ours.SparseConvTensor(features, idx, KITTI_SHAPE, 1, max_sites=65535))
        out_ref = ref(spconv.SparseConvTensor(features, idx, KITTI_SHAPE, 1))
    assert out_mine.spatial_shape == [2, 200, 176]
    assert_same_sparse(out_mine, out_ref)


def test_grid_border_sites():
    shape = [5, 7, 9]
    corners = np.array([[0, z, y, x] for z in (0, 4) for y in (0, 6) for x in (0, 8)], dtype=np.int32)
    for layer, kwargs in LAYERS:
        assert_same_sparse(*run_both(layer, kwargs, corners, shape, 1))


def test_single_site():
    site = np.array([[0, 2, 3, 4]], dtype=np.int32)
    for layer, kwargs in LAYERS:
        assert_same_sparse(*run_both(layer, kwargs, site, [5, 7, 9], 1))


@pytest.mark.parametrize("layer,kwargs", LAYERS, ids=lambda v: str(v))
def test_no_sites(layer, kwargs):
    conv = getattr(ours, layer)(4, 8, **kwargs)
    x = ours.SparseConvTensor(torch.zeros(0, 4), torch.zeros(0, 4, dtype=torch.int32), [9, 12, 10], 1)
    out = conv(x)
    assert out.features.shape == (0, 8) and out.indices.shape == (0, 4)
    assert out.dense().abs().sum() == 0


def test_inverse_conv_and_shared_keys_match_spconv():
    """A U-Net-like chain: subm layers sharing a key, a strided conv recording one, its inverse using it."""
    spconv = spconv_module()
    shape = [21, 60, 50]
    idx = torch.from_numpy(clustered_indices(np.random.default_rng(3), shape, 2500))

    def chain(lib):
        return lib.SparseSequential(
            lib.SubMConv3d(4, 8, 3, padding=1, indice_key="subm1"),
            torch.nn.ReLU(),
            lib.SubMConv3d(8, 8, 3, padding=1, indice_key="subm1"),
            lib.SparseConv3d(8, 16, 3, stride=2, padding=1, indice_key="down1"),
            torch.nn.BatchNorm1d(16),
            lib.SubMConv3d(16, 16, 3, padding=1, indice_key="subm2"),
            lib.SparseInverseConv3d(16, 8, 3, indice_key="down1"),
            lib.SubMConv3d(8, 4, 3, padding=1, indice_key="subm1"),
        ).eval()

    torch.manual_seed(0)
    mine, ref = chain(ours), chain(spconv)
    with torch.no_grad():
        for p in mine.parameters():
            p.uniform_(-0.3, 0.3)
        mine[4].running_mean.uniform_(-0.1, 0.1)
        mine[4].running_var.uniform_(0.5, 1.5)
    ref.load_state_dict(mine.state_dict())
    # spconv's CPU kernels refuse a fused bias in eval mode; in train mode they add it apart, same numbers.
    ref.train()
    ref[4].eval()
    features = torch.randn(len(idx), 4)
    out_mine = mine(ours.SparseConvTensor(features, idx, shape, 1))
    out_ref = ref(spconv.SparseConvTensor(features, idx, shape, 1))
    assert_same_sparse(out_mine, out_ref)
    # The inverse returns to the input sites, in the input's order, as spconv does.
    assert torch.equal(out_mine.indices, idx)


def test_dense_layout_matches_spconv():
    spconv = spconv_module()
    shape = [6, 10, 8]
    idx = torch.from_numpy(clustered_indices(np.random.default_rng(1), shape, 120, batch_size=2))
    features = torch.randn(len(idx), 3)
    mine = ours.SparseConvTensor(features, idx, shape, 2).dense()
    ref = spconv.SparseConvTensor(features, idx, shape, 2).dense()
    assert mine.shape == (2, 3, 6, 10, 8)
    assert torch.equal(mine, ref)


def dense_reference(layer, conv, idx, features, shape, batch_size):
    """Slow reference from the definition: dense conv3d over the scattered grid, read at the output sites.

    A regular conv's output sites are the cells whose window holds an active input (dense conv of the
    occupancy with a ones kernel > 0); a submanifold conv's are the input sites."""
    grid = ours.SparseConvTensor(features, idx, shape, batch_size).dense()
    weight = conv.weight.permute(0, 4, 1, 2, 3)  # [Cout, Cin, kz, ky, kx]
    g = conv.geometry
    if layer == "SubMConv3d":
        pad = tuple((k // 2) * d for k, d in zip(g.kernel_size, g.dilation))
        out = F.conv3d(grid, weight, conv.bias, 1, pad, g.dilation)
        sites = idx.long()
    else:
        out = F.conv3d(grid, weight, conv.bias, g.stride, g.padding, g.dilation)
        occupancy = (grid.abs().sum(1, keepdim=True) > 0).to(grid.dtype)
        reach = F.conv3d(occupancy, torch.ones(1, 1, *g.kernel_size, dtype=grid.dtype), None, g.stride,
                         g.padding, g.dilation)
        sites = torch.nonzero(reach[:, 0] > 0)
    return sites, out[sites[:, 0], :, sites[:, 1], sites[:, 2], sites[:, 3]]


@pytest.mark.parametrize("dtype", [torch.float32, torch.float64])
@pytest.mark.parametrize("layer,kwargs", LAYERS, ids=lambda v: str(v))
def test_matches_dense_definition(layer, kwargs, dtype):
    shape = [7, 11, 9]
    idx = torch.from_numpy(clustered_indices(np.random.default_rng(5), shape, 80, batch_size=2))
    torch.manual_seed(1)
    conv = getattr(ours, layer)(3, 5, **kwargs).to(dtype)
    features = torch.randn(len(idx), 3, dtype=dtype) + 2.0  # nonzero, so occupancy is visible in the grid
    out = conv(ours.SparseConvTensor(features, idx, shape, 2))
    sites, expected = dense_reference(layer, conv, idx, features, shape, 2)
    got = {tuple(r): i for i, r in enumerate(out.indices.tolist())}
    assert set(got) == {tuple(r) for r in sites.tolist()}
    order = torch.tensor([got[tuple(r)] for r in sites.tolist()])
    torch.testing.assert_close(out.features[order], expected, atol=1e-5 if dtype == torch.float32 else 1e-12,
                               rtol=1e-5)


@pytest.mark.parametrize("layer,kwargs", LAYERS[::2], ids=lambda v: str(v))
def test_gradients(layer, kwargs):
    shape = [5, 6, 7]
    idx = torch.from_numpy(clustered_indices(np.random.default_rng(2), shape, 30))
    conv = getattr(ours, layer)(2, 3, **kwargs).double()
    features = torch.randn(len(idx), 2, dtype=torch.float64, requires_grad=True)

    def fn(f, w, b):
        return torch.func.functional_call(conv, {"weight": w, "bias": b},
                                          (ours.SparseConvTensor(f, idx, shape, 1),)).features

    assert torch.autograd.gradcheck(fn, (features, conv.weight.detach().clone().requires_grad_(),
                                         conv.bias.detach().clone().requires_grad_()))


def test_loads_spconv_state_dicts_in_both_layouts():
    spconv = spconv_module()
    ref = spconv.SubMConv3d(4, 16, 3, padding=1, bias=False)
    mine = ours.SubMConv3d(4, 16, 3, padding=1, bias=False)
    mine.load_state_dict(ref.state_dict())
    assert torch.equal(mine.weight, ref.weight)
    # spconv 1.x checkpoints (many OpenPCDet releases) hold [kz, ky, kx, Cin, Cout].
    legacy = {"weight": ref.weight.detach().permute(1, 2, 3, 4, 0).contiguous()}
    mine.load_state_dict(legacy)
    assert torch.equal(mine.weight, ref.weight)


def test_key_misuse_is_reported():
    x = ours.SparseConvTensor(torch.randn(3, 2), torch.tensor([[0, 1, 1, 1], [0, 1, 2, 1], [0, 2, 2, 2]],
                                                               dtype=torch.int32), [4, 4, 4], 1)
    with pytest.raises(KeyError, match="needs the map"):
        ours.SparseInverseConv3d(2, 2, 3, indice_key="nothing")(x)
    ours.SparseConv3d(2, 2, 3, stride=2, padding=1, indice_key="down")(x)
    with pytest.raises(ValueError, match="already exists"):
        ours.SparseConv3d(2, 2, 3, stride=2, padding=1, indice_key="down")(x)
    with pytest.raises(ValueError, match="input channels"):
        ours.SubMConv3d(3, 2, 3)(x)
    with pytest.raises(TypeError, match="int32"):
        ours.SparseConvTensor(torch.randn(1, 2), torch.zeros(1, 4, dtype=torch.int64), [4, 4, 4], 1)


def test_real_pair_flops_are_the_pairs_spconv_executes(kitti_dir):
    """``sparse_pair_flops`` (the benchmark's FLOPs on real pairs) against the pair lists spconv builds for the
    same backbone and voxels. spconv stores a strided conv's pairs per tap; for a submanifold conv it stores one
    of each mirrored tap pair (offsets k and -k give the same pairs swapped) and runs the centre tap on every site,
    so its executed pairs are ``2 * stored + sites``."""
    from tadp.bench.spconv_twin import spconv_backbone
    from tadp.models import build_model
    from tadp.models.info import sparse_pair_flops

    spconv = spconv_module()
    model = build_model("tadp_lite_kitti_car", None).eval()
    points = torch.from_numpy(load_frame(kitti_dir, "000008"))
    ref, _ = spconv_backbone(model.backbone_3d)
    with torch.no_grad():
        features, coords = model.voxelize(points)
        indices = torch.cat([torch.zeros_like(coords[:, :1]), coords], dim=1)
        x = ref(spconv.SparseConvTensor(features, indices, model.backbone_3d.sparse_shape, 1))
    expected, layers = 0, 0
    for module in ref.modules():
        if isinstance(module, (spconv.SubMConv3d, spconv.SparseConv3d)):
            recorded = x.indice_dict[module.indice_key]
            stored = int(recorded.indice_pair_num.sum())
            pairs = 2 * stored + len(recorded.indices) if isinstance(module, spconv.SubMConv3d) else stored
            expected += 2 * pairs * module.in_channels * module.out_channels
            layers += 1
    assert layers == 12 and expected > 0
    assert sparse_pair_flops(model, points) == expected


def test_shared_site_table_has_the_margins_asked_for_on_each_side():
    """A level's tables are shared by its convolutions; one added for margins ``low`` / ``high`` covers both (no
    convolution of spconv's geometry asks for more above than below, so this pins the table's own contract), and
    every offset lookup within them gives the row of the site there, or ``N`` past the grid, against a dict."""
    shape = [5, 6, 7]
    indices = clustered_indices(np.random.default_rng(7), shape, 40, batch_size=1)
    tables: list = [index_maps.build_site_table(torch.from_numpy(indices), shape, 1, (1, 1, 1), (1, 1, 1))]
    table = index_maps.site_table(tables, torch.from_numpy(indices), shape, 1, (0, 0, 0), (2, 3, 2))
    assert table.covers((0, 0, 0), (2, 3, 2)) and len(tables) == 2
    taps = ((0, 1, 2), (0, 1, 2, 3), (0, 1, 2))
    rows = index_maps.gather_neighbors(table, torch.from_numpy(indices), (0, 0, 0), taps).numpy()
    where = {tuple(site): row for row, site in enumerate(indices.tolist())}
    expected = [[where.get((b, z + tz, y + ty, x + tx), len(indices)) for tz in taps[0] for ty in taps[1]
                 for tx in taps[2]] for b, z, y, x in indices.tolist()]
    np.testing.assert_array_equal(rows, expected)
