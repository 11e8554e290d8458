#!/usr/bin/env python3
"""How far one flight's ANEES strays from 1 when the noise model is exactly
right (docs/accuracy.md, "What one flight's ANEES can say").

    python3 bench/scripts/nees_spread.py OUT/trace.csv [FLIGHTS]

A stand-in for the PKF, per world axis: position, velocity and the fixes'
persistent shift (the `fix_noise` model: white part `white_scale * fix_s`,
Gauss-Markov part `persistent_scale * fix_s` with `time_constant_s`),
updated with each fix's centre and its own sigma `fix_s`, predicted with the
truth's velocity change less a random perturbation of the model's sigma
(`perturbation_sigma`, 0.1 m/s a tick). It flies the trace's truth and fix
times twice:

- on the trace's own fixes, as a check that the stand-in's NEES is near the
  pipeline's;
- FLIGHTS times (default 40) on fixes drawn from the model itself, each fix
  at its own sigma: the spread of the ANEES and the per-axis NEES over
  these flights is what an honest filter shows over a flight of this length.

The model's terms are read from the run's pipeline.json beside the trace.
Needs only the standard library; runs in about a second a flight.
"""
import csv
import json
import math
import os
import random
import sys


def mat_mul(a, b):
    return [[sum(a[i][k] * b[k][j] for k in range(3)) for j in range(3)] for i in range(3)]


def transpose(a):
    return [list(r) for r in zip(*a)]


def fly(truth, fixes, model, rng, dt, q):
    """Per-axis NEES sequences of the stand-in over `truth` with `fixes`
    (None where there is no fix; else (centre, sigma) per axis)."""
    cw, cm, tc = model
    nees = [[] for _ in range(3)]
    for ax in range(3):
        a = math.exp(-dt / tc[ax])
        f = [[1, dt, 0], [0, 1, 0], [0, 0, a]]
        x = [truth[0][ax] + rng.gauss(0, 20), truth[0][3 + ax] + rng.gauss(0, 2), 0.0]
        p = [[400.0, 0, 0], [0, 4.0, 0], [0, 0, 0]]
        level = 0.0
        for k in range(len(truth)):
            if k > 0:
                dv = truth[k][3 + ax] - truth[k - 1][3 + ax] - rng.gauss(0, q)
                x = [x[0] + x[1] * dt + dv * dt / 2, x[1] + dv, a * x[2]]
                p = mat_mul(mat_mul(f, p), transpose(f))
                p[0][0] += (q * dt / 2) ** 2
                p[0][1] += q * q * dt / 2
                p[1][0] += q * q * dt / 2
                p[1][1] += q * q
                p[2][2] += level * (1 - a * a)
            if fixes[k] is not None:
                centre, sigma = fixes[k][0][ax], fixes[k][1][ax]
                new_level = (cm[ax] * sigma) ** 2
                if level == 0.0:
                    p[2][2] = new_level
                level = new_level
                # The fix sees X + b: H = [1, 0, 1].
                ph = [p[i][0] + p[i][2] for i in range(3)]
                s = ph[0] + ph[2] + (cw * sigma) ** 2
                v = centre - (x[0] + x[2])
                gain = [ph[i] / s for i in range(3)]
                x = [x[i] + gain[i] * v for i in range(3)]
                p = [[p[i][j] - gain[i] * gain[j] * s for j in range(3)] for i in range(3)]
            e = truth[k][ax] - x[0]
            nees[ax].append(e * e / p[0][0])
    return nees


def summary(nees, skip):
    axes = [sum(n[skip:]) / len(n[skip:]) for n in nees]
    return sum(axes) / 3, axes


def percentile(v, p):
    v = sorted(v)
    return v[min(len(v) - 1, max(0, round(p * (len(v) - 1))))]


def main():
    trace = sys.argv[1]
    flights = int(sys.argv[2]) if len(sys.argv) > 2 else 40
    config = json.load(open(os.path.join(os.path.dirname(trace), "pipeline.json")))
    fn = config["fix_noise"]
    model = (fn["white_scale"], fn["persistent_scale"], fn["time_constant_s"])
    dt, q = config["dt"], config["perturbation_sigma"]
    rows = list(csv.DictReader(open(trace)))
    truth = [[float(r[k]) for k in ("x", "y", "z", "vx", "vy", "vz")] for r in rows]
    fixes = []
    for r in rows:
        sigma = [float(r[k]) for k in ("fix_sx", "fix_sy", "fix_sz")]
        if r["fix_status"] == "0" and all(s > 0 for s in sigma):
            fixes.append(([float(r[k]) for k in ("fix_x", "fix_y", "fix_z")], sigma))
        else:
            fixes.append(None)
    skip = 50  # the first 5 s: the launch sigmas converging
    rng = random.Random(1)
    own = [summary(fly(truth, fixes, model, rng, dt, q), skip) for _ in range(4)]
    print(f"ticks {len(rows)}, fixes {sum(f is not None for f in fixes)}; model {model}")
    print(
        "the trace's fixes: ANEES %.2f, per axis %s (4 perturbation draws)"
        % (
            sum(o[0] for o in own) / 4,
            " / ".join("%.2f" % (sum(o[1][i] for o in own) / 4) for i in range(3)),
        )
    )
    anees, axes = [], []
    for _ in range(flights):
        drawn = []
        shift = [rng.gauss(0, 1) for _ in range(3)]
        for f in fixes:
            # The persistent part runs on between fixes, in units of each fix's sigma.
            shift = [
                math.exp(-dt / model[2][i]) * shift[i]
                + math.sqrt(1 - math.exp(-2 * dt / model[2][i])) * rng.gauss(0, 1)
                for i in range(3)
            ]
            if f is None:
                drawn.append(None)
                continue
            k = len(drawn)
            centre = [
                truth[k][i] + f[1][i] * (model[1][i] * shift[i] + model[0] * rng.gauss(0, 1))
                for i in range(3)
            ]
            drawn.append((centre, f[1]))
        a, ax = summary(fly(truth, drawn, model, rng, dt, q), skip)
        anees.append(a)
        axes.extend(ax)
    print(
        "fixes drawn from the model, %d flights: ANEES mean %.2f, 5%%-95%% %.2f-%.2f; "
        "per-axis NEES 5%%-95%% %.2f-%.2f"
        % (
            flights,
            sum(anees) / flights,
            percentile(anees, 0.05),
            percentile(anees, 0.95),
            percentile(axes, 0.05),
            percentile(axes, 0.95),
        )
    )


if __name__ == "__main__":
    main()
