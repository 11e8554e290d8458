#!/usr/bin/env python3
"""How far a run's fixes are from independent: per axis, the fixes' error
against their own covariance and its correlation from fix to fix
(docs/accuracy.md, "The noise model").

    python3 bench/scripts/fix_correlation.py OUT/trace.csv

Per axis, with z = (fix - truth) / fix_s (fix_s the ransac stage's own
sigma, before `fix_noise.white_scale`; `lodestar fix-noise` fits the same
statistics into the noise model):

- c2: the mean of z^2 (1 if the fix's covariance were its error's);
- rho(L): the autocorrelation of z between fixes L ticks apart;
- tau: the integrated autocorrelation time 1 + 2 sum rho(L), summed up to
  the first negative rho (how many consecutive fixes carry one independent
  error);
- factor: sqrt(c2 tau), the sigma inflation under which a filter that
  averages many fixes would see its error at its covariance.

Needs only the standard library.
"""
import csv
import math
import sys


def main():
    rows = [r for r in csv.DictReader(open(sys.argv[1])) if r["fix_status"] == "0"]
    print(f"fixes {len(rows)}")
    print("| axis | c2 | rho(1) | rho(10) | rho(50) | rho(100) | tau, fixes | factor sqrt(c2 tau) |")
    print("|---|---:|---:|---:|---:|---:|---:|---:|")
    for a in "xyz":
        z = {}
        for r in rows:
            z[int(r["tick"])] = (float(r["fix_" + a]) - float(r[a])) / float(r["fix_s" + a])
        c2 = sum(v * v for v in z.values()) / len(z)
        mean = sum(z.values()) / len(z)
        var = sum((v - mean) ** 2 for v in z.values()) / len(z)
        rho = []
        for lag in range(1, 601):
            p = [(z[t] - mean) * (z[t + lag] - mean) for t in z if t + lag in z]
            rho.append(sum(p) / len(p) / var if len(p) > 20 else 0.0)
        total = 0.0
        for r in rho:
            if r < 0:
                break
            total += r
        tau = 1 + 2 * total
        print(
            f"| {a} | {c2:.2f} | {rho[0]:.2f} | {rho[9]:.2f} | {rho[49]:.2f} | {rho[99]:.2f} "
            f"| {tau:.1f} | {math.sqrt(c2 * tau):.2f} |"
        )


if __name__ == "__main__":
    main()
