#!/usr/bin/env python3
"""What a chained trajectory's snippet ATE is made of: rotation, step direction or step length.

Takes a predicted trajectory (KITTI format, e.g. from `vo export-trajectory`) and the ground truth,
forms the consecutive relative poses of both, and re-scores the 5-frame snippet ATE of docs/protocols.md
§7 (per-window least-squares scale, sqrt(SSE)/n) with parts of each predicted relative pose
replaced by the ground truth's. With nothing replaced it reproduces `vo eval-pose`'s number for the
same chaining. Also prints the scatter of the step lengths after the global scale fit.

Needs numpy (pip install numpy). Usage:
  vo export-trajectory --seq 09 --checkpoint RUN --out /tmp/09.txt
  python3 tools/pose_error_parts.py /tmp/09.txt data/synth/demo/odometry/poses/09.txt
"""
import sys

import numpy as np


def load(path):
    rows = np.loadtxt(path).reshape(-1, 3, 4)
    out = np.tile(np.eye(4), (len(rows), 1, 1))
    out[:, :3, :] = rows
    return out


def relative(traj):
    return [np.linalg.inv(traj[i]) @ traj[i + 1] for i in range(len(traj) - 1)]


def rigid(rot, t):
    m = np.eye(4)
    m[:3, :3] = rot
    m[:3, 3] = t
    return m


def unit(v):
    n = np.linalg.norm(v)
    return v / n if n > 1e-12 else v


def snippet_ate(rel_pred, rel_gt, window=5):
    errors = []
    for s in range(len(rel_pred) - window + 2):
        g, p = [np.eye(4)], [np.eye(4)]
        for k in range(window - 1):
            g.append(g[-1] @ rel_gt[s + k])
            p.append(p[-1] @ rel_pred[s + k])
        g = np.array([m[:3, 3] for m in g])
        p = np.array([m[:3, 3] for m in p])
        scale = (g * p).sum() / max((p * p).sum(), 1e-12)
        errors.append(np.sqrt(((scale * p - g) ** 2).sum()) / window)
    return np.mean(errors), np.std(errors)


def main():
    if len(sys.argv) != 3:
        sys.exit(__doc__)
    pred, gt = load(sys.argv[1]), load(sys.argv[2])
    if len(pred) != len(gt):
        sys.exit(f"error: {sys.argv[1]} has {len(pred)} poses, {sys.argv[2]} has {len(gt)}")
    rp, rg = relative(pred), relative(gt)
    length = lambda m: np.linalg.norm(m[:3, 3])
    variants = {
        "none (the model)": rp,
        "rotation": [rigid(g[:3, :3], p[:3, 3]) for p, g in zip(rp, rg)],
        "step direction": [rigid(p[:3, :3], unit(g[:3, 3]) * length(p)) for p, g in zip(rp, rg)],
        "step length": [rigid(p[:3, :3], unit(p[:3, 3]) * length(g)) for p, g in zip(rp, rg)],
        "direction and length": [rigid(p[:3, :3], g[:3, 3]) for p, g in zip(rp, rg)],
    }
    print("parts taken from GT       snippet ATE (5 frames), mean ± std")
    for name, rel in variants.items():
        mean, std = snippet_ate(rel, rg)
        print(f"  {name:24s}{mean:.5f} ± {std:.5f}")
    tp = np.array([m[:3, 3] for m in rp])
    tg = np.array([m[:3, 3] for m in rg])
    scale = (tp * tg).sum() / (tp * tp).sum()
    lp, lg = np.linalg.norm(tp * scale, axis=1), np.linalg.norm(tg, axis=1)
    moving = lg > 0.05
    ratio = lp[moving] / lg[moving]
    slope = np.polyfit(lg, lp, 1)[0]
    print(f"step length / GT over {moving.sum()} moving steps (global scale {scale:.4f}): "
          f"mean {ratio.mean():.3f}, std {ratio.std():.3f}; slope against GT {slope:.3f}")


if __name__ == "__main__":
    main()
