#!/usr/bin/env bash
# Two ccl builds side by side, as docs/speed.md's before-and-after tables are made: `ccl
# bench` on minkloc3d-small (batch 32), logg3d-small (batch 16) and minkloc3d-small's
# LifelongPR step, each run by the old binary and the new one back to back, round after
# round, so that a host slowing down slows both; the medians over the rounds are printed
# with their ratios, and the rounds themselves, whose spread says how noisy the machine was.
#
#   bench/before-after.sh OLD NEW [ROUNDS]  (binaries; default 3 rounds)
set -euo pipefail
cd "$(dirname "$0")/.."
old=$1 new=$2 rounds="${3:-3}"
tmp=$(mktemp -d)
trap 'rm -rf "$tmp"' EXIT

bench() { # side round name ccl-bench-args
    local side=$1 round=$2 name=$3 bin=$old
    shift 3
    [ "$side" = new ] && bin=$new
    "$bin" bench --backend flex "$@" --json "$tmp/$name.$side.$round.json" >/dev/null
}
for r in $(seq "$rounds"); do
    # Each bench runs old and new back to back, the first of the two alternating by round,
    # so that drift within a round falls on both sides.
    sides="old new"
    [ $((r % 2)) = 0 ] && sides="new old"
    for side in $sides; do bench "$side" "$r" minkloc3d-small --backbone minkloc3d-small --batch 32 --iterations 15; done
    for side in $sides; do bench "$side" "$r" logg3d-small --backbone logg3d-small --batch 16 --iterations 10; done
    for side in $sides; do
        bench "$side" "$r" minkloc3d-small-lifelongpr --backbone minkloc3d-small --method lifelongpr --iterations 10
    done
done

python3 - "$tmp" "$rounds" <<'PY'
import json, statistics, sys
tmp, rounds = sys.argv[1], int(sys.argv[2])
print("| bench | training (clouds/s) | inference (clouds/s) | training step, GFLOP/s | peak memory | matmul rate, old / new |")
print("|---|---|---|---|---|---|")
for name in ["minkloc3d-small", "logg3d-small", "minkloc3d-small-lifelongpr"]:
    side = {s: [json.load(open(f"{tmp}/{name}.{s}.{r}.json")) for r in range(1, rounds + 1)]
            for s in ["old", "new"]}
    med = lambda s, f: statistics.median(f(d) for d in side[s])
    step = lambda d: next(w for w in d["work"] if w["phase"] == "training step")["gflops"]
    cell = lambda f, fmt: f"{fmt(med('old', f))} → {fmt(med('new', f))} ({med('new', f) / med('old', f):.2f}×)"
    one = lambda v: f"{v:.1f}"
    print(f"| {name} | {cell(lambda d: d['train_median_clouds_per_s'], one)} "
          f"| {cell(lambda d: d['infer_median_clouds_per_s'], one)} | {one(med('old', step))} → {one(med('new', step))} "
          f"| {max(d['peak_rss_mb'] for d in side['old']):.0f} → {max(d['peak_rss_mb'] for d in side['new']):.0f} MB "
          f"| {med('old', lambda d: d['matmul_gflops']):.0f} / {med('new', lambda d: d['matmul_gflops']):.0f} GFLOP/s |")
    for s in ["old", "new"]:
        print(f"  {name} {s}, training median per round: "
              + ", ".join(f"{d['train_median_clouds_per_s']:.1f}" for d in side[s]))
PY
