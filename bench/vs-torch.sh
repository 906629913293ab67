#!/usr/bin/env bash
# Training and inference speed of ccl (flex) against the peer a PyTorch user would pick on the
# CPU, measured side by side: PointNetVLAD against PyTorch eager, the sparse backbones
# (minkloc3d-small, logg3d-small) against PyTorch + spconv 2.3.8 (bench/torch_sparse.py): the two alternate ROUNDS times (so that a noisy neighbour slows
# both), and the median of each is reported with the ratio. Each round reports two rates: its
# median batch's (the ratios' basis: a batch stalled by the host does not move it) and its
# mean over all batches. The sparse rows also carry each side's multiply-adds per cloud of a
# forward pass (ccl's from its kernel maps, spconv's from its own) and ccl's share of this
# machine's matmul rate. Needs `pip install torch numpy spconv==2.3.8`.
#
#   bench/vs-torch.sh [ROUNDS] [OUT]  (default 3 rounds, written to results/bench/vs-torch.json;
#   CCL=path picks the ccl binary, by default the release build under CARGO_TARGET_DIR)
set -euo pipefail
cd "$(dirname "$0")/.."
rounds="${1:-3}"
ccl="${CCL:-${CARGO_TARGET_DIR:-$HOME/.cache/ccl-target}/release/ccl}"
out="${2:-results/bench/vs-torch.json}"
tmp=$(mktemp -d)
trap 'rm -rf "$tmp"' EXIT

run() { # name peer-command ccl-args
    local name=$1
    for r in $(seq "$rounds"); do
        python3 $2 2>/dev/null | tail -1 >>"$tmp/$name.torch"
        "$ccl" bench --backend flex $3 --json "$tmp/ccl.json" >/dev/null
        cat "$tmp/ccl.json" >>"$tmp/$name.ccl"
        echo >>"$tmp/$name.ccl"
    done
}
names="pointnetvlad-small pointnetvlad minkloc3d-small logg3d-small"
run pointnetvlad-small "bench/torch_pointnetvlad.py --width 0.25 --clusters 16 --points 1024 --batch 32 --steps 10" \
    "--backbone pointnetvlad-small --batch 32 --iterations 15"
run pointnetvlad "bench/torch_pointnetvlad.py --points 4096 --batch 8 --steps 5" \
    "--backbone pointnetvlad --batch 8 --iterations 5"
run minkloc3d-small "bench/torch_sparse.py --net minkloc3d --batch 32 --steps 5" \
    "--backbone minkloc3d-small --batch 32 --iterations 5"
run logg3d-small "bench/torch_sparse.py --net logg3d --batch 32 --steps 3" \
    "--backbone logg3d-small --batch 32 --iterations 3"

python3 - "$tmp" "$rounds" $names >"$out.partial" <<'PY'
import json, statistics, sys, pathlib
tmp, rounds = pathlib.Path(sys.argv[1]), int(sys.argv[2])
rows = {}
for name in sys.argv[3:]:
    torch = [json.loads(l) for l in (tmp / f"{name}.torch").read_text().splitlines() if l.strip()]
    ccl = [json.loads(l) for l in (tmp / f"{name}.ccl").read_text().split("\n\n") if l.strip()]
    med = lambda xs, k: statistics.median(x[k] for x in xs)
    row = {"rounds": rounds}
    for who, xs in [("torch", torch), ("ccl", ccl)]:
        for phase in ["train", "infer"]:
            row[f"{who}_{phase}_median_clouds_per_s"] = med(xs, f"{phase}_median_clouds_per_s")
            row[f"{who}_{phase}_clouds_per_s"] = med(xs, f"{phase}_clouds_per_s")
    for phase in ["train", "infer"]:
        row[f"{phase}_ratio"] = row[f"ccl_{phase}_median_clouds_per_s"] / row[f"torch_{phase}_median_clouds_per_s"]
        row[f"{phase}_mean_ratio"] = row[f"ccl_{phase}_clouds_per_s"] / row[f"torch_{phase}_clouds_per_s"]
    row["torch_peak_rss_mb"] = max(x["peak_rss_mb"] for x in torch)
    row["ccl_peak_rss_mb"] = max(x["peak_rss_mb"] for x in ccl)
    if "voxels_per_cloud" in torch[0]:
        row["torch_voxels_per_cloud"] = torch[0]["voxels_per_cloud"]
        row["ccl_voxels_per_cloud"] = ccl[0]["voxels_per_cloud"]
        row["torch_forward_mmacs_per_cloud"] = torch[0]["forward_mmacs_per_cloud"]
    step = lambda x, phase: next(w for w in x["work"] if w["phase"] == phase)
    row["ccl_forward_mmacs_per_cloud"] = step(ccl[0], "inference")["mmacs_per_cloud"]
    row["ccl_matmul_gflops"] = statistics.median(x["matmul_gflops"] for x in ccl)
    for phase, key in [("training step", "train"), ("inference", "infer")]:
        row[f"ccl_{key}_of_matmul"] = statistics.median(step(x, phase)["of_matmul"] for x in ccl)
    row["torch"] = torch[0]["framework"]
    row["machine"] = ccl[0].get("machine", "unknown")
    rows[name] = row
print(json.dumps(rows, indent=2))
PY
mv "$out.partial" "$out"
python3 - "$out" <<'PY'
import json, sys
for name, r in json.load(open(sys.argv[1])).items():
    rate = lambda phase: (f"{r[f'ccl_{phase}_median_clouds_per_s']:.1f} vs {r[f'torch_{phase}_median_clouds_per_s']:.1f} "
                          f"clouds/s ({r[f'{phase}_ratio']:.2f}×; means {r[f'ccl_{phase}_clouds_per_s']:.1f} vs "
                          f"{r[f'torch_{phase}_clouds_per_s']:.1f}, {r[f'{phase}_mean_ratio']:.2f}×)")
    print(f"{name}: training {rate('train')}, inference {rate('infer')}, "
          f"peak RSS {r['ccl_peak_rss_mb']:.0f} vs {r['torch_peak_rss_mb']:.0f} MB")
PY
