#!/usr/bin/env python3
"""Multi-session Recall@1 of every ordered pair of runs (query run → database run), from the
descriptors `ccl eval … --export DIR` writes, beside how far apart the two runs' submaps lie
(the median distance from a query run's submap to the nearest submap of the database run;
`·` where the two runs share no place).
Which run pairs a descriptor fails on, and whether it is the date or the submap offset.

    pip install numpy
    python3 bench/run_pair_recall.py DIR [--threshold 25] [--environment oxford]"""
import argparse, csv
import numpy as np

ap = argparse.ArgumentParser()
ap.add_argument("export")
ap.add_argument("--threshold", type=float, default=25.0)
ap.add_argument("--environment", default="oxford")
a = ap.parse_args()
rows = list(csv.DictReader(open(f"{a.export}/index.csv")))
descriptors = np.load(f"{a.export}/descriptors.npy")
keep = np.array([r["environment"] == a.environment for r in rows])
rows, descriptors = [r for r in rows if r["environment"] == a.environment], descriptors[keep]
where = np.array([[float(r["northing"]), float(r["easting"])] for r in rows])
run = np.array([r["run"] for r in rows])
query = np.array([r["query"] == "1" for r in rows])
runs = sorted(set(run))
print(f"{a.environment}: R@1 (offset m) of each query run (row) against each database run (column)")
print("query \\ database".ljust(22) + "".join(r[:10].rjust(16) for r in runs))
for qr in runs:
    cells = []
    for dr in runs:
        if qr == dr:
            cells.append("–".rjust(16))
            continue
        db = np.nonzero(run == dr)[0]
        hits = total = 0
        offsets = []
        for q in np.nonzero((run == qr) & query)[0]:
            d = np.linalg.norm(where[db] - where[q], axis=1)
            if not (d <= a.threshold).any():
                continue
            offsets.append(d.min())
            total += 1
            hits += d[np.argmin(np.linalg.norm(descriptors[db] - descriptors[q], axis=1))] <= a.threshold
        cell = f"{100 * hits / total:.1f} ({np.median(offsets):.1f})" if total else "·"
        cells.append(cell.rjust(16))
    print(qr[:20].ljust(22) + "".join(cells))
