#!/usr/bin/env bash
# PointNetVLAD training and inference speed of ccl (flex) against PyTorch eager on the CPU,
# measured side by side: the two alternate ROUNDS times (so that a noisy neighbour slows
# both), and the median of each is reported with the ratio. Needs `pip install torch numpy`.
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

run() { # name torch-args ccl-args
    local name=$1
    for r in $(seq "$rounds"); do
        python3 bench/torch_pointnetvlad.py $2 | tail -1 >>"$tmp/$name.torch"
        "$ccl" bench --backend flex $3 --json "$tmp/ccl.json" >/dev/null
        cat "$tmp/ccl.json" >>"$tmp/$name.ccl"
        echo >>"$tmp/$name.ccl"
    done
}
run pointnetvlad-small "--width 0.25 --clusters 16 --points 1024 --batch 32 --steps 10" \
    "--backbone pointnetvlad-small --batch 32 --iterations 15"
run pointnetvlad "--points 4096 --batch 8" "--backbone pointnetvlad --batch 8 --iterations 5"

python3 - "$tmp" "$rounds" >"$out.partial" <<'PY'
import json, statistics, sys, pathlib
tmp, rounds = pathlib.Path(sys.argv[1]), int(sys.argv[2])
rows = {}
for name in ["pointnetvlad-small", "pointnetvlad"]:
    torch = [json.loads(l) for l in (tmp / f"{name}.torch").read_text().splitlines() if l.strip()]
    ccl = [json.loads(l) for l in (tmp / f"{name}.ccl").read_text().split("\n\n") if l.strip()]
    med = lambda xs, k: statistics.median(x[k] for x in xs)
    row = {
        "rounds": rounds,
        "torch_train_clouds_per_s": med(torch, "train_clouds_per_s"),
        "ccl_train_clouds_per_s": med(ccl, "train_clouds_per_s"),
        "torch_infer_clouds_per_s": med(torch, "infer_clouds_per_s"),
        "ccl_infer_clouds_per_s": med(ccl, "infer_clouds_per_s"),
        "torch_peak_rss_mb": max(x["peak_rss_mb"] for x in torch),
        "ccl_peak_rss_mb": max(x["peak_rss_mb"] for x in ccl),
        "torch": torch[0]["framework"],
        "machine": ccl[0].get("machine", "unknown"),
    }
    row["train_ratio"] = row["ccl_train_clouds_per_s"] / row["torch_train_clouds_per_s"]
    row["infer_ratio"] = row["ccl_infer_clouds_per_s"] / row["torch_infer_clouds_per_s"]
    rows[name] = row
print(json.dumps(rows, indent=2))
PY
mv "$out.partial" "$out"
python3 - "$out" <<'PY'
import json, sys
for name, r in json.load(open(sys.argv[1])).items():
    print(f"{name}: training {r['ccl_train_clouds_per_s']:.1f} vs {r['torch_train_clouds_per_s']:.1f} clouds/s "
          f"({r['train_ratio']:.2f}×), inference {r['ccl_infer_clouds_per_s']:.1f} vs {r['torch_infer_clouds_per_s']:.1f} "
          f"({r['infer_ratio']:.2f}×), peak RSS {r['ccl_peak_rss_mb']:.0f} vs {r['torch_peak_rss_mb']:.0f} MB")
PY
