#!/usr/bin/env python3
"""Makes tests/fixtures/weights/pointnetvlad-small.pth: a state dict written by torch.save with
pointnetvlad-small's parameter names and PyTorch's layouts, every value from a pattern that
tests/weights.rs recomputes, so the test checks that ccl reads a PyTorch file into the right
places without Python.

    ccl export safetensors CHECKPOINT --out /tmp/p.safetensors   # any pointnetvlad-small checkpoint
    python3 bench/torch_weights.py /tmp/p.safetensors tests/fixtures/weights/pointnetvlad-small.pth

Only the names and shapes of the export are used. The values repeat with a short period, and
the file is re-zipped with deflate (torch.save stores its entries uncompressed), so that the
fixture is small. Needs `pip install torch safetensors`.
"""
import sys, zipfile, io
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


src, out = sys.argv[1], sys.argv[2]
state = {}
with safe_open(src, "pt") as f:
    for name in f.keys():
        shape = f.get_slice(name).get_shape()
        n = 1
        for d in shape:
            n *= d
        state[name] = pattern(name, n, name.endswith("running_var")).reshape(shape)
buffer = io.BytesIO()
torch.save(state, buffer)
stored = zipfile.ZipFile(io.BytesIO(buffer.getvalue()))
with zipfile.ZipFile(out, "w", compression=zipfile.ZIP_DEFLATED) as z:
    for info in stored.infolist():
        z.writestr(info.filename, stored.read(info.filename))
print(f"wrote {out}: {len(state)} tensors")
