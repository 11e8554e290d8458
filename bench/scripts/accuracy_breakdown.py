#!/usr/bin/env python3
"""Where the matches go: per-frame funnel of the features and ransac stages
from a run's trace.csv, by height above ground (docs/accuracy.md).

    python3 bench/scripts/accuracy_breakdown.py OUT/trace.csv [WORLD_HEIGHT_CSV]

Needs only the standard library. Heights above ground use the truth's z minus
the ground height, which the trace does not carry; without a ground column
the table is by absolute height.
"""
import csv
import math
import statistics
import sys


def med(v):
    v = [x for x in v if x is not None and not math.isnan(x)]
    return statistics.median(v) if v else float("nan")


def pct(v, p):
    v = sorted(x for x in v if x is not None and not math.isnan(x))
    if not v:
        return float("nan")
    return v[round((len(v) - 1) * p)]


def num(r, k):
    s = r.get(k, "")
    return float(s) if s not in ("", None) else None


def main():
    rows = list(csv.DictReader(open(sys.argv[1])))
    frames = [r for r in rows if r["features"] != ""]
    cols = [
        ("features", "features"),
        ("predicted_landmarks", "landmarks in view"),
        ("with_candidates", "with a candidate"),
        ("ratio_passed", "ratio test"),
        ("matches", "mutual (matches)"),
        ("correct_matches", "correct (<3 px at truth)"),
        ("gated", "ransac gate"),
        ("inliers", "inliers"),
        ("correct_inliers", "correct inliers"),
    ]
    ok = [r for r in frames if r["fix_status"] == "0"]
    print(f"frames {len(frames)}, fixes {len(ok)}")
    print("| step | median | p10 | p90 |")
    print("|---|---:|---:|---:|")
    for k, name in cols:
        src = ok if k in ("gated", "inliers", "correct_inliers", "correct_matches") else frames
        v = [num(r, k) for r in src]
        print(f"| {name} | {med(v):.0f} | {pct(v, 0.1):.0f} | {pct(v, 0.9):.0f} |")
    print(f"| detection scale | {med([num(r, 'detection_scale') for r in frames]):.2f} | | |")
    errs, bounds, ratios = [], [], []
    axes = [[], [], []]
    for r in ok:
        e = [num(r, f"fix_{a}") - num(r, a) for a in "xyz"]
        n = math.sqrt(sum(x * x for x in e))
        errs.append(n)
        if r["crb_sx"] != "":
            s = [num(r, f"crb_s{a}") for a in "xyz"]
            b = math.sqrt(sum(x * x for x in s))
            bounds.append(b)
            ratios.append(n / b)
            for i in range(3):
                axes[i].append(abs(e[i]))
    print()
    print("| fix | median | p95 |")
    print("|---|---:|---:|")
    print(f"| error, m | {med(errs):.2f} | {pct(errs, 0.95):.2f} |")
    print(f"| CRB sqrt(trace), m | {med(bounds):.2f} | {pct(bounds, 0.95):.2f} |")
    print(f"| error / CRB | {med(ratios):.2f} | {pct(ratios, 0.95):.2f} |")
    for i, a in enumerate("xyz"):
        print(f"| abs error {a}, m | {med(axes[i]):.2f} | {pct(axes[i], 0.95):.2f} |")
    px = [num(r, "crb_pixel_sigma") for r in ok]
    print(f"| pixel sigma at truth, px | {med(px):.2f} | {pct(px, 0.95):.2f} |")
    # By height band (truth z).
    print()
    print("| height band, m | fixes | features | landmarks | matches | correct | inliers | error m | CRB m | ratio |")
    print("|---|---:|---:|---:|---:|---:|---:|---:|---:|---:|")
    zs = sorted(num(r, "z") for r in ok)
    if zs:
        edges = [zs[0] + (zs[-1] - zs[0]) * i / 4 for i in range(5)]
        for lo, hi in zip(edges, edges[1:]):
            band = [r for r in ok if lo <= num(r, "z") <= hi]
            if not band:
                continue
            e = []
            b = []
            for r in band:
                d = [num(r, f"fix_{a}") - num(r, a) for a in "xyz"]
                e.append(math.sqrt(sum(x * x for x in d)))
                if r["crb_sx"] != "":
                    b.append(math.sqrt(sum(num(r, f"crb_s{a}") ** 2 for a in "xyz")))
            ratio = [x / y for x, y in zip(e, b)] if len(b) == len(e) else []
            print(
                f"| {lo:.0f}-{hi:.0f} | {len(band)} | {med([num(r, 'features') for r in band]):.0f} "
                f"| {med([num(r, 'predicted_landmarks') for r in band]):.0f} | {med([num(r, 'matches') for r in band]):.0f} "
                f"| {med([num(r, 'correct_matches') for r in band]):.0f} | {med([num(r, 'inliers') for r in band]):.0f} "
                f"| {med(e):.2f} | {med(b):.2f} | {med(ratio):.2f} |"
            )


if __name__ == "__main__":
    main()
