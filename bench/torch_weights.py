#!/usr/bin/env python3
"""Makes the fixtures of tests/weights.rs: state dicts written by torch.save with a backbone's
tensor names (ccl's, or a published release's with --release) and PyTorch's layouts, every
value from a pattern of ccl's name that the test recomputes, so the test checks without Python
that ccl reads a PyTorch file into the right places.

    ccl export safetensors CHECKPOINT --out /tmp/p.safetensors   # any checkpoint of the backbone
    python3 bench/torch_weights.py /tmp/p.safetensors tests/fixtures/weights/pointnetvlad-small.pth
    python3 bench/torch_weights.py /tmp/m.safetensors tests/fixtures/weights/minkloc3d-small-release.pth \
        --release minkloc3d

--release minkloc3d names the tensors as jac99/MinkLoc3D's model does (MinkowskiEngine
layers: `backbone.conv0.kernel`, `backbone.bn0.bn.weight`, ..., `pooling.p`) and adds the
`num_batches_tracked` counters PyTorch's BatchNorm keeps. --describe (pointnetvlad-small)
also writes OUT's `.descriptors.json`: the descriptors PyTorch computes from those weights
with ccl's PointNetVLAD written here in PyTorch, for the two clouds the test feeds ccl.

Only the names and shapes of the export are used. The values repeat with a short period, and
the file is re-zipped with deflate (torch.save stores its entries uncompressed), so that the
fixture is small. Needs `pip install torch safetensors`.
"""
import io, re, sys, zipfile
import torch
from safetensors import safe_open


def pattern(name, n, running_var):
    """Value i of tensor `name` (row-major, PyTorch's layout): ((7 i + Σ bytes(name)) mod 17 − 8)
    / 100, and 1 + (i mod 5) / 10 for a BatchNorm running variance."""
    i = torch.arange(n, dtype=torch.int64)
    if running_var:
        return 1.0 + (i % 5).to(torch.float32) / 10
    h = sum(name.encode())
    return (((7 * i + h) % 17) - 8).to(torch.float32) / 100


# ccl's names → jac99/MinkLoc3D's (the inverse of ccl's `--release minkloc3d` key map).
MINKLOC3D = [
    (r"^conv0\.weight$", "backbone.conv0.kernel"),
    (r"^bn0\.(.+)$", r"backbone.bn0.bn.\1"),
    (r"^down\.(\d+)\.weight$", r"backbone.convs.\1.kernel"),
    (r"^down_bn\.(\d+)\.(.+)$", r"backbone.bn.\1.bn.\2"),
    (r"^blocks\.(\d+)\.conv(\d)\.weight$", r"backbone.blocks.\1.0.conv\2.kernel"),
    (r"^blocks\.(\d+)\.bn(\d)\.(.+)$", r"backbone.blocks.\1.0.norm\2.bn.\3"),
    (r"^blocks\.(\d+)\.shortcut\.0\.weight$", r"backbone.blocks.\1.0.downsample.0.kernel"),
    (r"^blocks\.(\d+)\.shortcut\.1\.(.+)$", r"backbone.blocks.\1.0.downsample.1.bn.\2"),
    (r"^top\.weight$", "backbone.conv1x1.0.kernel"),
    (r"^lateral\.weight$", "backbone.conv1x1.1.kernel"),
    (r"^up\.weight$", "backbone.tconvs.0.kernel"),
    (r"^pool\.p$", "pooling.p"),
]


def renamed(name, release):
    if release is None:
        return name
    for pattern_, to in MINKLOC3D:
        if re.match(pattern_, name):
            return re.sub(pattern_, to, name)
    raise SystemExit(f"{name}: no name in release {release}")


args = [a for a in sys.argv[1:] if not a.startswith("--")]
if "--describe" in sys.argv:
    sys.argv.remove("--describe")
    sys.argv.append("--describe")
release = sys.argv[sys.argv.index("--release") + 1] if "--release" in sys.argv else None
if release:
    args.remove(release)
src, out = args
state = {}
with safe_open(src, "pt") as f:
    for name in f.keys():
        shape = f.get_slice(name).get_shape()
        n = 1
        for d in shape:
            n *= d
        key = renamed(name, release)
        state[key] = pattern(name, n, name.endswith("running_var")).reshape(shape)
        if release and key.endswith("bn.running_var"):
            state[key[: -len("running_var")] + "num_batches_tracked"] = torch.tensor(100)
buffer = io.BytesIO()
torch.save(state, buffer)
stored = zipfile.ZipFile(io.BytesIO(buffer.getvalue()))
with zipfile.ZipFile(out, "w", compression=zipfile.ZIP_DEFLATED) as z:
    for info in stored.infolist():
        z.writestr(info.filename, stored.read(info.filename))
print(f"wrote {out}: {len(state)} tensors")


# --describe: the descriptors of the PyTorch network written from ccl's PointNetVLAD
# (src/model/pointnetvlad.rs, pointnet.rs, netvlad.rs) with the fixture's weights, in
# evaluation mode, for the two clouds tests/weights.rs feeds ccl.
def pointnetvlad_descriptors(sd, points=1024):
    F = torch.nn.functional
    bn = lambda x, p: F.batch_norm(x, sd[p + ".running_mean"], sd[p + ".running_var"],
                                   sd[p + ".weight"], sd[p + ".bias"], False, 0.0, 1e-5)

    def shared_mlp(x, p, layers):  # [B, C, N], every layer conv → BN → ReLU
        for i in range(layers):
            w, b = sd[f"{p}.layers.{i}.weight"], sd[f"{p}.layers.{i}.bias"]
            x = F.relu(bn(torch.einsum("oc,bcn->bon", w, x) + b[None, :, None], f"{p}.norms.{i}"))
        return x

    def tnet(x, p, k):
        pooled = shared_mlp(x, f"{p}.points", 3).max(dim=2).values
        for i in range(2):
            pooled = F.relu(bn(F.linear(pooled, sd[f"{p}.global.layers.{i}.weight"],
                                        sd[f"{p}.global.layers.{i}.bias"]), f"{p}.global.norms.{i}"))
        t = F.linear(pooled, sd[f"{p}.out.weight"], sd[f"{p}.out.bias"]) + torch.eye(k).reshape(1, k * k)
        return t.reshape(-1, k, k)

    def l2(x, dim):
        return x / x.pow(2).sum(dim, keepdim=True).sqrt().clamp(min=1e-12)

    i = torch.arange(2 * points * 3)
    clouds = (((i * 37) % 101).to(torch.float32) / 50 - 1) * 0.9
    x = clouds.reshape(2, points, 3).transpose(1, 2)  # [B, 3, N]
    x = tnet(x, "input_transform", 3).transpose(1, 2) @ x
    x = shared_mlp(x, "mlp1", 2)
    x = tnet(x, "feature_transform", x.shape[1]).transpose(1, 2) @ x
    x = shared_mlp(x, "mlp2", 3)  # [B, D, N]
    b, d, _ = x.shape
    logits = bn(torch.einsum("dk,bdn->bkn", sd["vlad.assignment"], x), "vlad.assignment_norm")
    assign = logits.softmax(dim=1)  # [B, K, N]
    vlad = torch.einsum("bdn,bkn->bdk", x, assign) - assign.sum(2)[:, None, :] * sd["vlad.centres"][None]
    vlad = l2(l2(vlad, 1).reshape(b, -1), 1)
    out = bn(vlad @ sd["vlad.hidden"], "vlad.hidden_norm")
    gates = torch.sigmoid(bn(out @ sd["vlad.gating.weights"], "vlad.gating.norm"))
    return out * gates


if "--describe" in sys.argv:
    import json
    described = pointnetvlad_descriptors(state)
    path = out.replace(".pth", ".descriptors.json")
    with open(path, "w") as f:
        json.dump({"shape": list(described.shape), "values": described.flatten().tolist()}, f)
    print(f"wrote {path}")
