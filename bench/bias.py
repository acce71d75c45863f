"""The first-hit depth bias of studio view banks (dhmlite.render.bias): how far the depth
maps `curate render` made from the cleaned scans sit from the true surface seen by the same
cameras, per subject folder given (e.g. one cleaned as is and one with `curate clean
--smooth 10`, each then rendered).

    python bench/bias.py SUBJECT [SUBJECT ...] [--split val] [--window 3]

Per subject: the signed mean and median of bank - truth (mm; < 0: the bank sees the
surface in front of the true skin, a fatter hand), the mean absolute difference, over the
pixels where both hit and agree within --window mm, pooled over every view of every frame
of --split that has a view bank. Prints a table, then one JSON line.
"""

from __future__ import annotations

import argparse
import json
import time
from pathlib import Path


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("subjects", type=Path, nargs="+", help="studio subject folders with views/")
    ap.add_argument("--split", default=None, help="train, val or test (default: every frame with a view bank)")
    ap.add_argument("--window", type=float, default=3.0, help="mm: pixels farther apart are left out")
    args = ap.parse_args(argv)
    from dhmlite.render.bias import view_bank_bias

    rows = {}
    print(f"{'subject':40s} {'frames':>6s} {'pixels':>10s} {'mean mm':>8s} {'median':>8s} {'|mean|':>8s} {'s':>6s}")
    for s in args.subjects:
        t0 = time.perf_counter()
        r = view_bank_bias(s, args.split, args.window)
        r["seconds"] = time.perf_counter() - t0
        rows[str(s)] = {k: v for k, v in r.items() if k != "per_frame"}
        print(f"{str(s):40s} {r['frames']:6d} {r['pixels']:10d} {r['mean']:+8.3f} {r['median']:+8.3f} "
              f"{r['mean_abs']:8.3f} {r['seconds']:6.1f}")  # fmt: skip
    print(json.dumps(rows))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
