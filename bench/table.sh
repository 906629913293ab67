#!/usr/bin/env bash
# Every row of docs/speed.md's table in one run: `ccl bench` on flex for each backbone's
# inference pass and each method's training step (and Burn's compositions, `--unfused`, for
# the two small dense and sparse backbones), the JSON of each row written to OUT as
# BACKBONE-flex[-METHOD].json, then the table's rows printed as markdown. Run it on a quiet
# machine: the host's speed drifts, and each row prints the matmul rate measured beside it.
#
#   bench/table.sh [OUT]  (default results/bench; CCL=path picks the ccl binary, by default
#   the release build under CARGO_TARGET_DIR)
set -euo pipefail
cd "$(dirname "$0")/.."
ccl="${CCL:-${CARGO_TARGET_DIR:-$HOME/.cache/ccl-target}/release/ccl}"
out="${1:-results/bench}"
mkdir -p "$out"

row() { # file ccl-bench-args
    local file=$1
    shift
    "$ccl" bench --backend flex "$@" --json "$out/$file.partial" >/dev/null
    mv "$out/$file.partial" "$out/$file"
}
for method in fine-tuning incloud ccl lifelongpr; do
    suffix=""
    [ "$method" = fine-tuning ] || suffix="-$method"
    sparse=10
    [ "$method" = fine-tuning ] && sparse=15
    row "pointnetvlad-small-flex$suffix.json" --backbone pointnetvlad-small --method "$method" --iterations 15
    row "minkloc3d-small-flex$suffix.json" --backbone minkloc3d-small --method "$method" --iterations "$sparse"
done
row logg3d-small-flex.json --backbone logg3d-small --batch 16 --iterations 10
row pointnetvlad-flex.json --backbone pointnetvlad --batch 8 --iterations 6
row minkloc3d-flex.json --backbone minkloc3d --batch 8 --iterations 6
row pointnetvlad-small-flex-unfused.json --backbone pointnetvlad-small --unfused --iterations 15
row minkloc3d-small-flex-unfused.json --backbone minkloc3d-small --unfused --iterations 15

python3 - "$out" <<'PY'
import json, sys
out = sys.argv[1]
rows = [(b, m) for b in ["pointnetvlad-small", "minkloc3d-small"]
        for m in ["fine-tuning", "incloud", "ccl", "lifelongpr"]]
rows += [("logg3d-small", "fine-tuning"), ("pointnetvlad", "fine-tuning"), ("minkloc3d", "fine-tuning")]
load = lambda name: json.load(open(f"{out}/{name}.json"))
rates = []
print("| backbone | batch × points | step | inference (clouds/s) | training (clouds/s) "
      "| forward (M multiply-adds per cloud) | inference / training step, share of the matmul rate "
      "| peak memory | matmul rate beside it |")
print("|---|---|---|---|---|---|---|---|---|")
for backbone, method in rows:
    d = load(f"{backbone}-flex" + ("" if method == "fine-tuning" else f"-{method}"))
    work = {w["phase"]: w for w in d["work"]}
    alone = method == "fine-tuning"
    infer = f"{d['infer_median_clouds_per_s']:.0f}" if alone else "–"
    share = f"{100 * work['inference']['of_matmul']:.0f} %" if alone else "–"
    rates.append(d["matmul_gflops"])
    print(f"| {backbone} | {d['batch']} × {d['points']} | {method} | {infer} "
          f"| {d['train_median_clouds_per_s']:.1f} | {work['inference']['mmacs_per_cloud']:.1f} "
          f"| {share} / {100 * work['training step']['of_matmul']:.0f} % | {d['peak_rss_mb']:.0f} MB "
          f"| {d['matmul_gflops']:.0f} GFLOP/s |")
print(f"\nmatmul rate beside the rows: {min(rates):.0f}–{max(rates):.0f} GFLOP/s ({d['machine']})")
for backbone in ["pointnetvlad-small", "minkloc3d-small"]:
    fused, unfused = load(f"{backbone}-flex"), load(f"{backbone}-flex-unfused")
    ratio = lambda k: fused[k] / unfused[k]
    print(f"--unfused {backbone}: {unfused['infer_median_clouds_per_s']:.0f} inference / "
          f"{unfused['train_median_clouds_per_s']:.1f} training clouds/s "
          f"({ratio('infer_median_clouds_per_s'):.1f}× and {ratio('train_median_clouds_per_s'):.1f}× slower)")
PY
