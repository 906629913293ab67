#!/usr/bin/env python3
"""An independent check of what pointnetvlad-small can learn on one PNV-layout environment:
the same network without T-Nets (ccl's `pointnetvlad-small-no-tnet`), the same training set,
positives (≤ positive_m) and negatives (> non_negative_m), the same pair batches (16 pairs, each
scan used once per epoch), batch-hard triplet loss (margin 0.2, Euclidean), Adam 1e-3 with
weight decay 1e-3, 1024 random points per cloud, no augmentation (ccl's `augment = false`),
written in PyTorch eager. It scores multi-session Recall@1 on the test regions and, with
--probe-region, on squares of the training area ("does it fit its own places?"); at the end it
splits the test R@1 by how far the database run's nearest submap lies from the query.
--width 4 gives pointnetvlad's widths, --pool max a global max pool instead of NetVLAD, and
--crop F an augmentation that cuts up to a fraction F off one end of each training cloud: the
alternatives to the demo network that the README's probes tried.

    pip install torch numpy
    python3 bench/torch_learning_check.py data/demo/protocol.toml --epochs 64 \
        --probe-region 5735118,620286,70 --probe-region 5735528,620076,70

Compare with `ccl run` of the same recipe on a protocol holding only that environment and
`ccl eval` of its checkpoint (README, "Where its learning stops"). A diagnostic, not a test."""
import argparse, csv, pathlib, time, tomllib
import numpy as np
import torch
import torch.nn as nn
import torch.nn.functional as F

ap = argparse.ArgumentParser()
ap.add_argument("protocol")
ap.add_argument("--environment", default="oxford")
ap.add_argument("--epochs", type=int, default=64)
ap.add_argument("--lr", type=float, default=1e-3)
ap.add_argument("--seed", type=int, default=1)
ap.add_argument("--width", type=int, default=1, help="channel multiple (4: pointnetvlad's widths and 64 clusters)")
ap.add_argument("--pool", choices=["netvlad", "max"], default="netvlad", help="max: an L2-normalised global max pool")
ap.add_argument("--crop", type=float, default=0.0,
                help="augmentation: cut up to this fraction of a training cloud from one end of its main axis")
ap.add_argument("--probe-region", action="append", default=[], help="northing,easting,half_size_m")
a = ap.parse_args()
torch.set_num_threads(2)
torch.manual_seed(a.seed)
protocol = pathlib.Path(a.protocol)
spec = next(e for e in tomllib.loads(protocol.read_text())["environment"] if e["name"] == a.environment)
root = protocol.parent / spec["root"]
square = lambda r: (r["northing"], r["easting"], r["half_size_m"])
held_out = [square(r) for r in spec.get("test_regions", []) + spec.get("validation_regions", [])]
test_regions = [square(r) for r in spec["test_regions"]]
probe = [tuple(map(float, s.split(","))) for s in a.probe_region]
inside = lambda n, e, regions: any(abs(n - rn) <= h and abs(e - re) <= h for rn, re, h in regions)


def read(run, folder):
    out = []
    for r in csv.DictReader(open(root / run / f"pointcloud_locations_{folder}.csv")):
        pts = np.fromfile(root / run / f"pointcloud_{folder}" / f"{r['timestamp']}.bin", "<f8")
        out.append((float(r["northing"]), float(r["easting"]), pts.reshape(-1, 3).astype(np.float32)))
    return out


train = [s for run in spec["training_runs"] for s in read(run, "20m_10overlap") if not inside(s[0], s[1], held_out)]
test = [read(run, "20m") for run in spec["test_runs"]]
pos = np.array([[n, e] for n, e, _ in train])
clouds = np.stack([c for _, _, c in train])
dist = np.linalg.norm(pos[:, None] - pos[None], axis=2)
positive = (dist <= spec["positive_m"]) & ~np.eye(len(train), dtype=bool)
negative = dist > spec["non_negative_m"]


class PointNetVladNoTNet(nn.Module):
    def __init__(s, w=1, clusters=16, out=256):
        super().__init__()
        widths = (3, 16 * w, 16 * w, 16 * w, 32 * w, 256 * w)
        clusters = clusters * w
        d = widths[-1]
        s.convs = nn.ModuleList(nn.Conv1d(i, o, 1) for i, o in zip(widths, widths[1:]))
        s.norms = nn.ModuleList(nn.BatchNorm1d(o) for o in widths[1:])
        s.assignment, s.assignment_norm = nn.Parameter(torch.randn(d, clusters) / d**0.5), nn.BatchNorm1d(clusters)
        s.centres = nn.Parameter(torch.randn(d, clusters) / d**0.5)
        s.hidden, s.hidden_norm = nn.Parameter(torch.randn(clusters * d, out) / d**0.5), nn.BatchNorm1d(out)
        s.gating, s.gating_norm = nn.Parameter(torch.randn(out, out) / out**0.5), nn.BatchNorm1d(out)

    def forward(s, x):  # [B, N, 3] → [B, 256]
        x = x.transpose(1, 2)
        for conv, norm in zip(s.convs, s.norms):
            x = F.relu(norm(conv(x)))
        b = x.shape[0]
        if a.pool == "max":
            return F.normalize(x.max(2)[0], dim=1)
        assign = F.softmax(s.assignment_norm(torch.einsum("dk,bdn->bkn", s.assignment, x)), dim=1)
        vlad = torch.bmm(x, assign.transpose(1, 2)) - assign.sum(2).unsqueeze(1) * s.centres
        vlad = F.normalize(F.normalize(vlad, dim=1).reshape(b, -1), dim=1)
        y = s.hidden_norm(vlad @ s.hidden)
        return y * torch.sigmoid(s.gating_norm(y @ s.gating))


def crop(cloud, rng):
    """A shifted cut of the same place, roughly: drop one end of the submap along its main
    horizontal axis, refill to the same size by resampling the rest, and re-centre."""
    xy = cloud[:, :2] - cloud[:, :2].mean(0)
    axis = np.linalg.svd(xy, full_matrices=False)[2][0]
    t = xy @ axis
    f = rng.uniform(0, a.crop)
    keep = t <= np.quantile(t, 1 - f) if rng.random() < 0.5 else t >= np.quantile(t, f)
    kept = cloud[keep]
    kept = kept[rng.choice(len(kept), len(cloud))]
    return (kept - kept.mean(0)).astype(np.float32)


def subsample(cloud, rng, n=1024):
    return cloud[np.sort(rng.choice(len(cloud), n, replace=False))]


def epoch_batches(rng, pairs=16):
    used, anchors, positives, batches = np.zeros(len(train), bool), [], [], []
    for i in rng.permutation(len(train)):
        free = [j for j in np.nonzero(positive[i])[0] if not used[j]]
        if used[i] or not free:
            continue
        j = free[rng.integers(len(free))]
        used[i] = used[j] = True
        anchors.append(i)
        positives.append(j)
        if len(anchors) == pairs:
            batches.append(anchors + positives)
            anchors, positives = [], []
    return batches


def batch_hard_triplet(y, batch, margin=0.2):
    d = torch.cdist(y, y).clamp_min(1e-6)
    p, n = torch.tensor(positive[batch][:, batch]), torch.tensor(negative[batch][:, batch])
    hinge = (d.masked_fill(~p, -1).max(1)[0] - d.masked_fill(~n, 1e9).min(1)[0] + margin).clamp_min(0)
    hinge = hinge * (p.any(1) & n.any(1)).float()
    return hinge.sum() / max(1, int((hinge > 0).sum()))


@torch.no_grad()
def retrievals(model, regions):
    """Multi-session retrieval: queries of one run in `regions`, the database every submap of
    another. One (distance to the nearest database submap, distance to the retrieved one) per query."""
    model.eval()
    rng = np.random.default_rng(7)
    desc = [torch.cat([model(torch.tensor(np.stack([subsample(c, rng) for _, _, c in run[i:i + 64]])))
                       for i in range(0, len(run), 64)]).numpy() for run in test]
    out = []
    for i, queries in enumerate(test):
        for j, database in enumerate(test):
            if i == j:
                continue
            where = np.array([[n, e] for n, e, _ in database])
            for q, (n, e, _) in enumerate(queries):
                d = np.linalg.norm(where - [n, e], axis=1)
                if inside(n, e, regions) and (d <= spec["threshold_m"]).any():
                    out.append((d.min(), d[np.argmin(np.linalg.norm(desc[j] - desc[i][q], axis=1))]))
    model.train()
    return np.array(out)


def recall_at_1(model, regions):
    return 100 * np.mean(retrievals(model, regions)[:, 1] <= spec["threshold_m"])


def split_by_offset(model, regions, near_m=3.0):
    """R@1 of the queries whose database run has a submap within near_m of them, and of the rest,
    with where the rest's wrong retrievals lie."""
    r = retrievals(model, regions)
    hit = r[:, 1] <= spec["threshold_m"]
    for name, rows in (("near", r[:, 0] < near_m), ("far", r[:, 0] >= near_m)):
        wrong = r[rows & ~hit, 1]
        print(f"  {name} (offset {'<' if name == 'near' else '≥'} {near_m:g} m): {rows.sum()} queries, "
              f"R@1 {100 * hit[rows].mean():.1f}; wrong retrievals "
              + ", ".join(f"{lo:g}–{hi:g} m {100 * np.mean((wrong > lo) & (wrong <= hi)):.0f} %"
                          for lo, hi in ((25, 100), (100, 200), (200, np.inf))))


def report(epoch, loss=None, rate=None):
    line = f"epoch {epoch}:" + (f" loss {loss:.3f}" if loss is not None else "")
    line += f" test R@1 {recall_at_1(model, test_regions):.1f}"
    if probe:
        line += f" training-place R@1 {recall_at_1(model, probe):.1f}"
    print(line + (f" ({rate:.0f} clouds/s)" if rate else ""), flush=True)


model = PointNetVladNoTNet(a.width)
optimizer = torch.optim.Adam(model.parameters(), a.lr, weight_decay=1e-3)
rng = np.random.default_rng(a.seed)
print(f"{a.environment}: {len(train)} training clouds, {positive.sum(1).mean():.1f} positives each")
report(0)
start, seen = time.time(), 0
for epoch in range(1, a.epochs + 1):
    losses = []
    for batch in epoch_batches(rng):
        x = torch.tensor(np.stack([subsample(crop(clouds[i], rng) if a.crop > 0 else clouds[i], rng) for i in batch]))
        loss = batch_hard_triplet(model(x), batch)
        optimizer.zero_grad()
        loss.backward()
        optimizer.step()
        losses.append(loss.item())
        seen += len(batch)
    if epoch in (1, 4, 8) or epoch % 16 == 0 or epoch == a.epochs:
        report(epoch, float(np.mean(losses)), seen / (time.time() - start))
print("test regions by run-pair offset:")
split_by_offset(model, test_regions)
