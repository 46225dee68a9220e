#!/usr/bin/env python3
"""The DD-PPO scaling model of BENCHMARKS.md ("DD-PPO scaling, on paper").

Reads `navthinker bench allreduce --json` lines on stdin (any number of
rounds, worlds and payloads), prints the fitted bandwidth and per-step
latency for each world size, then the predicted efficiency table.

    navthinker bench allreduce ... --json | python3 scripts/bench/scaling.py [--latency-steps 3]

The assumptions are the ones stated in BENCHMARKS.md; they are constants
below.
"""
import argparse
import json
import statistics
import sys

CPU_BW = 2.23e9  # the ring's CPU side: the fitted 2-process loopback bandwidth (bytes/s)
LAT = 50e-6      # assumed seconds per ring step on Ethernet (TCP, one hop)
ETA = 0.8        # assumed usable fraction of the line rate
# floats of the actor-critic, its all-reduces per update, floats of the world model, its all-reduces
NETS = {"test-2core": (2165789, 4, 216972, 2), "default": (4151125, 4, 750836, 4)}


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("--latency-steps", type=int, default=3, help="ring steps per all-reduce, in units of n - 1")
    a = ap.parse_args()
    pts = {}
    for line in sys.stdin:
        if line.strip():
            v = json.loads(line)
            pts.setdefault((v["workers"], v["floats"]), []).append(v["median_ms"] / 1e3)
    med = {k: statistics.median(v) for k, v in pts.items()}
    for n in sorted({k[0] for k in med}):
        fs = sorted(f for (m, f) in med if m == n)
        f1, f2 = fs[0], fs[-1]
        b1, b2 = (2 * (n - 1) / n * 4 * f for f in (f1, f2))
        bw = (b2 - b1) / (med[(n, f2)] - med[(n, f1)])
        lat = (med[(n, f1)] - b1 / bw) / (2 * (n - 1))
        pts_s = ", ".join(f"{f / 1e6:.0f}M: {med[(n, f)] * 1e3:.1f} ms" for f in fs)
        print(f"n={n}: bandwidth {bw / 1e9:.2f} GB/s, latency per ring step {lat * 1e6:.0f} us ({pts_s})")

    def t_allreduce(n, floats, link):
        bw = min(link * ETA, CPU_BW)
        return 2 * (n - 1) / n * 4 * floats / bw + a.latency_steps * (n - 1) * LAT

    print("| networks | compute C | link | 8 workers | 32 workers | 128 workers |")
    for name, (pac, kac, pwm, kwm) in NETS.items():
        for c in (3.1, 0.5):
            for gb in (10, 25, 100):
                cells = []
                for n in (8, 32, 128):
                    t = kac * t_allreduce(n, pac, gb * 1e9 / 8) + kwm * t_allreduce(n, pwm, gb * 1e9 / 8) + (n - 1) * LAT
                    cells.append(f"{c / (c + t) * 100:.1f} % ({t * 1e3:.0f} ms)")
                print(f"| {name} | {c} s | {gb} Gb/s | " + " | ".join(cells) + " |")


if __name__ == "__main__":
    main()
