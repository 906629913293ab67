#!/usr/bin/env python3
"""PyTorch + spconv 2.3.8 CPU reference for ccl's sparse backbones: training-step and inference
throughput of minkloc3d-small or logg3d-small, written from the architectures (REFERENCE §7;
src/model/minkloc3d.rs and src/model/logg3d.rs), on clouds shaped as `ccl bench` makes them
(40 % ground plane, the rest on six random walls, 1024 points in [-1, 1], voxels of 0.02).

Usage: torch_sparse.py --net minkloc3d|logg3d [--batch B] [--steps S] [--json OUT]

It prints one JSON line: rates as `ccl bench` reports them (mean and median batch), the voxels
per cloud (so the two workloads can be matched) and the multiply-adds per cloud of a forward
pass, counted from spconv's own kernel maps (the pairs of every offset) and the dense layers'
shapes. Needs `pip install torch numpy spconv==2.3.8`.

spconv's CPU backward asks for a CUDA stream; it is answered with 0 (no stream). Its CPU
convolutions take no bias, as ccl's sparse convolutions have none.
"""
import argparse, json, resource, statistics, time
import numpy as np
import torch
import torch.nn as nn
import torch.nn.functional as F
import spconv.pytorch as spconv
import spconv.pytorch.cppcore as cppcore
import spconv.pytorch.ops as spops

cppcore.get_current_stream = lambda: 0
spops.get_current_stream = lambda: 0

ap = argparse.ArgumentParser()
ap.add_argument("--net", choices=["minkloc3d", "logg3d"], default="minkloc3d")
ap.add_argument("--batch", type=int, default=32)
ap.add_argument("--points", type=int, default=1024)
ap.add_argument("--voxel", type=float, default=0.02)
ap.add_argument("--steps", type=int, default=5)
ap.add_argument("--json")
a = ap.parse_args()
torch.set_num_threads(2)
torch.manual_seed(1)


def scene(rng, points):
    """A cloud like `ccl bench`'s scene(): 40 % ground plane at z = -0.3, the rest on walls."""
    walls = [(rng.uniform(0, np.pi), rng.uniform(-0.8, 0.8), rng.uniform(0.2, 0.9)) for _ in range(6)]
    out = np.empty((points, 3), np.float32)
    for i in range(points):
        u, v = rng.uniform(-1, 1), rng.uniform(-1, 1)
        if i % 5 < 2:
            out[i] = (u, v, -0.3)
            continue
        angle, o, h = walls[i % 6]
        nx, ny, t = np.cos(angle), np.sin(angle), u * h
        out[i] = (o * nx - t * ny, o * ny + t * nx, -0.3 + 0.4 * (v + 1))
    return out


def voxelize(clouds, voxel):
    """Unique voxels per cloud, feature 1 (as ccl's quantisation): a SparseConvTensor."""
    rows = []
    for b, cloud in enumerate(clouds):
        v = np.unique(np.floor(cloud / voxel).astype(np.int32), axis=0)
        rows.append(np.concatenate([np.full((len(v), 1), b, np.int32), v], 1))
    idx = np.concatenate(rows)
    # A shift by a multiple of the coarsest stride (16) keeps ccl's grid of cells at every
    # stride, floor(c / 2s) · 2s, so both engines see the same voxels at every level.
    idx[:, 1:] += 128
    assert idx[:, 1:].min() >= 0
    shape = (idx[:, 1:].max(0) + 1).tolist()
    feats = torch.ones(len(idx), 1)
    return spconv.SparseConvTensor(feats, torch.from_numpy(idx), shape, len(clouds))


def bn_relu(c, relu=True):
    return spconv.SparseSequential(nn.BatchNorm1d(c), nn.ReLU()) if relu else nn.BatchNorm1d(c)


class Residual(nn.Module):
    """Two 3³ convolutions with BatchNorm and a skip (1×1 + BatchNorm when the width changes)."""

    def __init__(s, cin, cout, key):
        super().__init__()
        s.c1 = spconv.SubMConv3d(cin, cout, 3, bias=False, indice_key=key)
        s.b1 = nn.BatchNorm1d(cout)
        s.c2 = spconv.SubMConv3d(cout, cout, 3, bias=False, indice_key=key)
        s.b2 = nn.BatchNorm1d(cout)
        s.skip = None if cin == cout else nn.Sequential(nn.Linear(cin, cout, bias=False), nn.BatchNorm1d(cout))

    def forward(s, x):
        h = s.c1(x)
        h = h.replace_feature(F.relu(s.b1(h.features)))
        h = s.c2(h)
        skip = x.features if s.skip is None else s.skip(x.features)
        return h.replace_feature(F.relu(s.b2(h.features) + skip))


def gem(x, p, eps=1e-6):
    """(mean over each cloud's voxels of clamp(x, eps)^p)^(1/p)."""
    b = x.indices[:, 0].long()
    powered = x.features.clamp(min=eps).pow(p)
    sums = torch.zeros(x.batch_size, powered.shape[1]).index_add_(0, b, powered)
    counts = torch.bincount(b, minlength=x.batch_size).clamp(min=1).unsqueeze(1)
    return (sums / counts).pow(1.0 / p)


class MinkLoc3d(nn.Module):
    """conv0 5³ → three [2³ stride-2 conv → BasicBlock] (32, 64, 64) → 1×1 to 256 at stride 8 →
    2³ transposed conv to stride 4 + 1×1 of the stride-4 features → GeM."""

    def __init__(s, planes=(32, 64, 64), f=256):
        super().__init__()
        s.conv0 = spconv.SubMConv3d(1, planes[0], 5, bias=False, indice_key="subm5")
        s.bn0 = nn.BatchNorm1d(planes[0])
        width, s.down, s.down_bn, s.blocks = planes[0], nn.ModuleList(), nn.ModuleList(), nn.ModuleList()
        for i, plane in enumerate(planes):
            s.down.append(spconv.SparseConv3d(width, width, 2, stride=2, bias=False, indice_key=f"down{i + 1}"))
            s.down_bn.append(nn.BatchNorm1d(width))
            s.blocks.append(Residual(width, plane, f"subm{i + 1}"))
            width = plane
        s.top = nn.Linear(planes[-1], f, bias=False)
        s.up = spconv.SparseInverseConv3d(f, f, 2, indice_key=f"down{len(planes)}", bias=False)
        s.lateral = nn.Linear(planes[-2], f, bias=False)
        s.p = nn.Parameter(torch.tensor([3.0]))

    def forward(s, x):
        x = x.replace_feature(F.relu(s.bn0(s.conv0(x).features)))
        pyramid = []
        for conv, bn, block in zip(s.down, s.down_bn, s.blocks):
            x = conv(x)
            x = block(x.replace_feature(F.relu(bn(x.features))))
            pyramid.append(x)
        up = s.up(x.replace_feature(s.top(x.features)))
        fused = up.replace_feature(up.features + s.lateral(pyramid[-2].features))
        return gem(fused, s.p)


class LoGG3d(nn.Module):
    """SPVCNN's sparse U-Net at width 0.64: stem (two 3³) → four [2³ stride 2 → two residual
    blocks] → four [2³ transposed → concatenated skip → two residual blocks] → Linear → max."""

    def __init__(s, c=(20, 20, 40, 81, 163, 163, 81, 61, 61), f=256):
        super().__init__()
        s.stem = nn.ModuleList([spconv.SubMConv3d(1, c[0], 3, bias=False, indice_key="subm0"),
                                spconv.SubMConv3d(c[0], c[0], 3, bias=False, indice_key="subm0")])
        s.stem_bn = nn.ModuleList([nn.BatchNorm1d(c[0]), nn.BatchNorm1d(c[0])])
        s.down, s.down_bn, s.down_blocks = nn.ModuleList(), nn.ModuleList(), nn.ModuleList()
        for i in range(1, 5):
            s.down.append(spconv.SparseConv3d(c[i - 1], c[i - 1], 2, stride=2, bias=False, indice_key=f"down{i}"))
            s.down_bn.append(nn.BatchNorm1d(c[i - 1]))
            s.down_blocks.append(nn.ModuleList([Residual(c[i - 1], c[i], f"subm{i}"), Residual(c[i], c[i], f"subm{i}")]))
        s.up, s.up_bn, s.up_blocks = nn.ModuleList(), nn.ModuleList(), nn.ModuleList()
        for i in range(1, 5):
            s.up.append(spconv.SparseInverseConv3d(c[3 + i], c[4 + i], 2, indice_key=f"down{5 - i}", bias=False))
            s.up_bn.append(nn.BatchNorm1d(c[4 + i]))
            s.up_blocks.append(nn.ModuleList([Residual(c[4 + i] + c[4 - i], c[4 + i], f"subm{4 - i}"),
                                              Residual(c[4 + i], c[4 + i], f"subm{4 - i}")]))
        s.head = nn.Linear(c[8], f)

    def forward(s, x):
        for conv, bn in zip(s.stem, s.stem_bn):
            x = conv(x)
            x = x.replace_feature(F.relu(bn(x.features)))
        skips = [x]
        for conv, bn, blocks in zip(s.down, s.down_bn, s.down_blocks):
            x = conv(x)
            x = x.replace_feature(F.relu(bn(x.features)))
            for block in blocks:
                x = block(x)
            skips.append(x)
        for i, (conv, bn, blocks) in enumerate(zip(s.up, s.up_bn, s.up_blocks)):
            x = conv(x)
            x = x.replace_feature(torch.cat([F.relu(bn(x.features)), skips[3 - i].features], 1))
            for block in blocks:
                x = block(x)
        per_point = s.head(x.features)
        b = x.indices[:, 0].long()
        out = torch.full((x.batch_size, per_point.shape[1]), float("-inf"))
        return out.scatter_reduce(0, b.unsqueeze(1).expand_as(per_point), per_point, "amax")


def count_macs(model, x):
    """Multiply-adds of one forward pass: each spconv layer's pairs (from its kernel map) × its
    widths, each Linear's rows × its widths."""
    macs, hooks = [0], []

    def sparse_hook(m, inputs, out):
        pairs = int(out.indice_dict[m.indice_key].indice_pair_num.sum())
        if m.subm:
            # A submanifold map holds one of each pair of opposite offsets (the other is the
            # same pairs swapped) and leaves out the centre, a product of every row.
            pairs = 2 * pairs + out.features.shape[0]
        macs[0] += pairs * m.in_channels * m.out_channels

    def linear_hook(m, inputs, out):
        macs[0] += inputs[0].shape[0] * m.in_features * m.out_features

    for m in model.modules():
        if isinstance(m, spconv.conv.SparseConvolution):
            hooks.append(m.register_forward_hook(sparse_hook))
        elif isinstance(m, nn.Linear):
            hooks.append(m.register_forward_hook(linear_hook))
    with torch.no_grad():
        model(x)
    for h in hooks:
        h.remove()
    return macs[0]


rng = np.random.default_rng(7)
clouds = [scene(rng, a.points) for _ in range(a.batch)]
m = MinkLoc3d() if a.net == "minkloc3d" else LoGG3d()
params = sum(p.numel() for p in m.parameters())
opt = torch.optim.Adam(m.parameters(), 1e-3)


def step():
    # Voxelisation is part of ccl's step, so it is part of this one.
    opt.zero_grad()
    y = m(voxelize(clouds, a.voxel))
    d = torch.cdist(y, y)
    loss = F.relu(d[:, 0:1] - d + 0.2).mean()
    loss.backward()
    opt.step()


def timed(f):
    times = []
    for _ in range(a.steps):
        t = time.perf_counter()
        f()
        times.append(time.perf_counter() - t)
    return times


voxels = voxelize(clouds, a.voxel).features.shape[0] / a.batch
step()
train_s = timed(step)
m.eval()
macs = count_macs(m, voxelize(clouds, a.voxel))
with torch.no_grad():
    m(voxelize(clouds, a.voxel))
    infer_s = timed(lambda: m(voxelize(clouds, a.voxel)))
res = dict(framework=f"torch {torch.__version__} + spconv {spconv.__version__ if hasattr(spconv, '__version__') else '2.3.8'} cpu, 2 threads",
           net=a.net, params=params, batch=a.batch, points=a.points, voxels_per_cloud=voxels,
           forward_mmacs_per_cloud=macs / a.batch / 1e6,
           train_clouds_per_s=a.batch * a.steps / sum(train_s),
           infer_clouds_per_s=a.batch * a.steps / sum(infer_s),
           train_median_clouds_per_s=a.batch / statistics.median(train_s),
           infer_median_clouds_per_s=a.batch / statistics.median(infer_s),
           peak_rss_mb=resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024)
print(json.dumps(res))
if a.json:
    json.dump(res, open(a.json, "w"))
