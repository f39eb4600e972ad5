#!/usr/bin/env python3
"""KITTI drift of a partial 13-column estimate by kitti-odom-eval's segment rule (issue 20).

Written independently of vo's Rust code, from the rule as stated in docs/protocols.md §7:
first frames are ground-truth frames 0, 10, 20, ... of the whole sequence, distances run along
the whole ground truth, and a segment counts only when the estimate holds both its first and
its last frame. No alignment (the devkit itself). Pure Python, no dependencies.

    python3 tools/kitti_partial_drift.py GT.txt EST13.txt [EVERY]

With EVERY, every EVERY-th estimate line is dropped (line positions p with p % EVERY == EVERY - 1),
which leaves gaps inside the estimate; a test rebuilds the same subset. Prints t_err (%),
r_err (deg/100 m) and the number of segments.
"""
import math
import sys

LENGTHS = [100.0, 200.0, 300.0, 400.0, 500.0, 600.0, 700.0, 800.0]
STEP = 10


def mat(vals):
    return [vals[0:4], vals[4:8], vals[8:12], [0.0, 0.0, 0.0, 1.0]]


def mul(a, b):
    return [[sum(a[i][k] * b[k][j] for k in range(4)) for j in range(4)] for i in range(4)]


def inv(m):
    # Gauss-Jordan with partial pivoting: a general inverse, as the devkit takes.
    a = [row[:] + [1.0 if i == j else 0.0 for j in range(4)] for i, row in enumerate(m)]
    for c in range(4):
        p = max(range(c, 4), key=lambda r: abs(a[r][c]))
        a[c], a[p] = a[p], a[c]
        pv = a[c][c]
        a[c] = [v / pv for v in a[c]]
        for r in range(4):
            if r != c and a[r][c] != 0.0:
                f = a[r][c]
                a[r] = [x - f * y for x, y in zip(a[r], a[c])]
    return [row[4:] for row in a]


def main():
    gt = [mat([float(x) for x in line.split()]) for line in open(sys.argv[1]) if line.strip()]
    every = int(sys.argv[3]) if len(sys.argv) > 3 else 0
    est = {}
    for pos, line in enumerate(l for l in open(sys.argv[2]) if l.strip()):
        if every and pos % every == every - 1:
            continue
        v = [float(x) for x in line.split()]
        est[int(v[0])] = mat(v[1:])
    dist = [0.0]
    for i in range(1, len(gt)):
        d = [gt[i][r][3] - gt[i - 1][r][3] for r in range(3)]
        dist.append(dist[-1] + math.sqrt(sum(x * x for x in d)))
    t_sum = r_sum = 0.0
    n = 0
    for first in range(0, len(gt), STEP):
        for length in LENGTHS:
            last = next((i for i in range(first, len(gt)) if dist[i] > dist[first] + length), -1)
            if last == -1 or first not in est or last not in est:
                continue
            dg = mul(inv(gt[first]), gt[last])
            dp = mul(inv(est[first]), est[last])
            e = mul(inv(dp), dg)
            c = max(-1.0, min(1.0, (e[0][0] + e[1][1] + e[2][2] - 1.0) / 2.0))
            t_sum += math.sqrt(e[0][3] ** 2 + e[1][3] ** 2 + e[2][3] ** 2) / length
            r_sum += math.acos(c) / length
            n += 1
    print(f"t_err_pct {100.0 * t_sum / n:.9f}")
    print(f"r_err_deg_per_100m {math.degrees(r_sum / n) * 100.0:.9f}")
    print(f"segments {n}")


if __name__ == "__main__":
    main()
