"""Op-layer timings on a real frame: our sparse conv and DCN in torch and in onnxruntime, and spconv.

onnxruntime is timed in a spawned process that does no torch compute, because PyTorch's OpenMP threads keep
spinning after a torch op and slow onnxruntime down in the same process. spconv runs single-threaded: its CPU
kernels give wrong features with more threads.
"""

from __future__ import annotations

import argparse
import tempfile
from concurrent.futures import ProcessPoolExecutor
from multiprocessing import get_context
from pathlib import Path

import numpy as np
import torch

from tadp.core.cloud_formats import read_cloud
from tadp.models.config import preset
from tadp.models.ops import sparse as sp
from tadp.models.ops.deform_conv import DeformConv2d
from tadp.models.sparse_backbone import sparse_shape

from .gemm_forms import time_forms
from tadp.core.timing import median_ms

# The paper's KITTI car grid (1408 x 1600 x 40 voxels), taken from its preset.
KITTI_VOXELS = preset("tadp_kitti_car").voxel
SPATIAL_SHAPE = sparse_shape(KITTI_VOXELS.grid_size)


def frame_voxel_sites(path: str) -> np.ndarray:
    """Unique voxel sites ``[V, 4]`` int32 (batch, z, y, x) of a KITTI .bin inside the car range."""
    points = read_cloud(path)
    low, high = np.array(KITTI_VOXELS.point_range[:3]), np.array(KITTI_VOXELS.point_range[3:])
    size = np.array(KITTI_VOXELS.voxel_size)
    cell = np.floor((points[:, :3] - low) / size).astype(np.int64)
    grid = np.round((high - low) / size).astype(np.int64)
    cell = np.unique(cell[((cell >= 0) & (cell < grid)).all(axis=1)], axis=0)
    return np.concatenate([np.zeros((len(cell), 1)), cell[:, ::-1]], axis=1).astype(np.int32)


class _SparseLayer(torch.nn.Module):
    def __init__(self, layer: torch.nn.Module):
        super().__init__()
        self.layer = layer

    def forward(self, features, indices):
        return self.layer(sp.SparseConvTensor(features, indices, SPATIAL_SHAPE, 1)).features


def _time_onnx(path: str, feeds: dict, threads: int, repeat: int) -> float:
    from tadp.runtime.session import create_session

    session = create_session(path, threads)
    return median_ms(lambda: session.run(None, feeds), repeat)


def main(args: argparse.Namespace) -> int:
    sites = frame_voxel_sites(args.frame)
    indices = torch.from_numpy(sites)
    torch.manual_seed(0)
    features = torch.randn(len(sites), 16)
    layers = {
        "SubMConv3d 16->16": (sp.SubMConv3d(16, 16, 3, padding=1), "SubMConv3d", dict(padding=1)),
        "SparseConv3d 16->32 s2": (sp.SparseConv3d(16, 32, 3, stride=2, padding=1), "SparseConv3d",
                                   dict(stride=2, padding=1)),
    }
    rows, forms = [], {}
    with tempfile.TemporaryDirectory() as tmp, ProcessPoolExecutor(1, mp_context=get_context("spawn")) as pool:
        for name, (layer, spconv_name, kwargs) in layers.items():
            layer.eval()
            x = sp.SparseConvTensor(features, indices, SPATIAL_SHAPE, 1)
            torch.set_num_threads(args.threads)
            with torch.no_grad():
                index_map = layer.index_map(sp.SparseConvTensor(features, indices, SPATIAL_SHAPE, 1))
                t_map = median_ms(lambda: layer.index_map(
                    sp.SparseConvTensor(features, indices, SPATIAL_SHAPE, 1)), args.repeat)
                t_gemm = median_ms(lambda: sp.gather_gemm(features, index_map.neighbors, layer.weight,
                                                          layer.bias), args.repeat)
                t_torch = median_ms(lambda: layer(x), args.repeat)
            path = str(Path(tmp) / "layer.onnx")
            n = torch.export.Dim("num_voxels", min=0)
            torch.onnx.export(_SparseLayer(layer), (features, indices), path, dynamo=True, verbose=False,
                              dynamic_shapes=({0: n}, {0: n}))
            t_ort = pool.submit(_time_onnx, path, {"features": features.numpy(), "indices": sites}, args.threads,
                                args.repeat).result()
            t_spconv = _time_spconv(layer, spconv_name, kwargs, features, indices, args.repeat)
            flops = 2.0 * int((index_map.neighbors < len(sites)).sum()) * layer.in_channels * layer.out_channels
            rows.append((name, len(index_map.out_indices), t_map, t_gemm, t_torch, t_ort, t_spconv, flops))
            weight = layer.weight.detach().permute(1, 2, 3, 4, 0).reshape(-1, layer.in_channels, layer.out_channels)
            forms[name] = pool.submit(time_forms, features.numpy(), index_map.neighbors.numpy(), weight.numpy(),
                                      args.threads, args.repeat).result()

        torch.set_num_threads(args.threads)
        dcn = DeformConv2d(64, 64, 3, padding=1).eval()
        x = torch.randn(1, 64, 200, 176)
        offset = torch.randn(1, 18, 200, 176)
        with torch.no_grad():
            t_dcn = median_ms(lambda: dcn(x, offset), args.repeat)
        path = str(Path(tmp) / "dcn.onnx")
        torch.onnx.export(dcn, (x, offset), path, dynamo=True, verbose=False)
        t_dcn_ort = pool.submit(_time_onnx, path, {"input": x.numpy(), "offset": offset.numpy()}, args.threads,
                                args.repeat).result()

    print(f"frame {args.frame}: {len(sites)} voxels; torch/onnxruntime threads {args.threads}, spconv 1 thread; "
          f"median of {args.repeat} runs, ms")
    print("| layer | out sites | ours torch: map | ours torch: gather-GEMM | ours torch: total | "
          "ours onnxruntime: total | spconv (1 thread) | GFLOP (real pairs) |")
    print("|---|---|---|---|---|---|---|---|")
    for name, sites_out, t_map, t_gemm, t_torch, t_ort, t_spconv, flops in rows:
        print(f"| {name} | {sites_out} | {t_map:.1f} | {t_gemm:.1f} | {t_torch:.1f} | {t_ort:.1f} | "
              f"{t_spconv:.1f} | {flops / 1e9:.2f} |")
    print(f"| DeformConv2d 64->64 3x3 at 200x176 | - | - | - | {t_dcn:.1f} | {t_dcn_ort:.1f} | - | "
          f"{2 * 64 * 64 * 9 * 200 * 176 / 1e9:.2f} |")
    print("\nThe arithmetic alone in onnxruntime (ms), given the map: the exported all-taps GEMM against per-tap "
          "GEMMs over the real pairs (bench/gemm_forms.py)")
    print("| layer | real pairs / all | all taps | per tap | max abs difference |")
    print("|---|---|---|---|---|")
    for name, f in forms.items():
        print(f"| {name} | {f['real_pairs']} / {f['all_pairs']} ({f['real_pairs'] / max(f['all_pairs'], 1):.0%}) | "
              f"{f['ms']['all taps']:.1f} | {f['ms']['per tap']:.1f} | {f['max_abs_diff']:.1e} |")
    return 0


def _time_spconv(layer, spconv_name, kwargs, features, indices, repeat) -> float:
    try:
        import spconv.pytorch as spconv
    except ImportError:
        return float("nan")
    previous = torch.get_num_threads()
    torch.set_num_threads(1)
    try:
        ref = getattr(spconv, spconv_name)(layer.in_channels, layer.out_channels, 3, **kwargs)
        ref.load_state_dict(layer.state_dict())
        ref.train()  # spconv's CPU path refuses a fused bias in eval mode; train adds it apart
        with torch.no_grad():
            return median_ms(lambda: ref(spconv.SparseConvTensor(features, indices, SPATIAL_SHAPE, 1)), repeat)
    finally:
        torch.set_num_threads(previous)
