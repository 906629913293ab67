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
`num_batches_tracked` counters PyTorch's BatchNorm keeps.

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
