#!/usr/bin/env bash
# The deployment example of docs/robot.md. The methods table's minkloc3d-small cells after
# their second step (oxford, dcc) become bundles; the demo benchmark's riverside drives become
# ROS 2 bags; each bundle learns riverside from its training drive as one continual step,
# scored on riverside's two test drives and the old sites' test splits; the adapted model
# then localises the training drive's scans against riverside's new place index.
#
#   ccl run experiments/methods.toml --out results/methods   # the cells, if not yet trained
#   examples/robot.sh                                         # → runs/robot/
set -euo pipefail
ccl=${CCL:-target/release/ccl}
results=${RESULTS:-results/methods}
out=${OUT:-runs/robot}
seed=${SEED:-1}
methods=${METHODS:-fine-tuning incloud ccl}
mkdir -p "$out/bags"
for seq in Riverside01 Riverside02 Riverside03; do
  bag=$out/bags/$seq.mcap
  [ -f "$bag" ] || "$ccl" export mcap "data/demo/riverside/$seq" --out "$bag"
done
for method in $methods; do
  dir=$out/$method
  mkdir -p "$dir"
  "$ccl" bundle export "$results/cells/${method}__minkloc3d-small__s$seed" --step 2 \
    --out "$dir/deployed"
  /usr/bin/time -f "adapt: %e s wall, %M kB peak resident" \
    "$ccl" adapt --bundle "$dir/deployed" --site riverside \
      --mcap "$out/bags/Riverside01.mcap" \
      --test-mcap "$out/bags/Riverside02.mcap" --test-mcap "$out/bags/Riverside03.mcap" \
      --out "$dir/adapted" | tee "$dir/adapt.txt"
  "$ccl" localize --index "$dir/adapted/riverside.index" --checkpoint "$dir/adapted/model.bpk" \
    --mcap "$out/bags/Riverside01.mcap" --top 1 --json "$dir/localize.jsonl" | tail -2
done
