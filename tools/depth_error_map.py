#!/usr/bin/env python3
"""Where a depth model goes wrong on a synthetic world's Eigen-style split.

Scores `vo infer` depth maps against the world's dense GT (proj_depth), per pixel, inside the
Garg crop and below 80 m, after per-image median scaling (the protocol of `vo eval-depth`, but on
every GT pixel instead of the velodyne-style points), and writes the mean abs_rel per pixel over
the split as a grey image (black 0, white >= 1). Prints how much of the mean comes from pixels
off by more than 100 % and from the bottom corners.

Needs numpy and pypng (pip install numpy pypng). Usage:
  mkdir -p /tmp/split && while read l; do d=$(basename $(dirname $(dirname $(dirname $l))));
    cp WORLD/raw/$l /tmp/split/${d}_$(basename $l); done < WORLD/splits/test_files_eigen.txt
  vo infer --images /tmp/split --checkpoint RUN --out /tmp/inf --calib WORLD/odometry/sequences/09/calib.txt
  python3 tools/depth_error_map.py WORLD /tmp/inf docs/depth_error_map.png
"""
import os
import sys

import numpy as np
import png


def read_png(path):
    w, h, rows, _ = png.Reader(filename=path).asDirect()
    return np.vstack([np.asarray(r) for r in rows]).reshape(h, w, -1).astype(np.float64)


def main():
    if len(sys.argv) != 4:
        sys.exit(__doc__)
    world, infer_dir, out_png = sys.argv[1:]
    raw = os.path.join(world, "raw")
    split = os.path.join(world, "splits", "test_files_eigen.txt")
    err_sum = count = None
    per_image = []
    for line in open(split):
        line = line.strip()
        if not line:
            continue
        drive = line.split("/")[1]
        name = os.path.basename(line)
        gt_path = os.path.join(raw, line.replace("image_02/data", "proj_depth/groundtruth/image_02"))
        pred_path = os.path.join(infer_dir, "depth", f"{drive}_{name}")
        gt = read_png(gt_path)[..., 0] / 256.0
        pred = read_png(pred_path)[..., 0] / 256.0
        h, w = gt.shape
        # Nearest upsampling of the network-sized prediction to the GT grid.
        pred = pred[(np.arange(h) * pred.shape[0]) // h][:, (np.arange(w) * pred.shape[1]) // w]
        crop = np.zeros_like(gt, bool)
        crop[int(0.40810811 * h):int(0.99189189 * h), int(0.03594771 * w):int(0.96405229 * w)] = True
        valid = (gt > 1e-3) & (gt < 80) & crop
        pred = np.clip(pred * np.median(gt[valid]) / np.median(pred[valid]), 1e-3, 80)
        err = np.where(valid, np.abs(pred - gt) / np.maximum(gt, 1e-3), 0.0)
        if err_sum is None:
            err_sum, count = np.zeros_like(gt), np.zeros_like(gt)
        err_sum += err
        count += valid
        e = err[valid]
        per_image.append((e.mean(), (e > 1).mean(), e[e > 1].sum() / valid.sum()))
    if err_sum is None:
        sys.exit(f"{split}: no test frames")
    t = np.array(per_image)
    print(f"{len(per_image)} images; dense abs_rel {t[:, 0].mean():.4f}; pixels off by > 100 %: "
          f"{t[:, 1].mean():.4f} of the valid ones, carrying {t[:, 2].mean():.4f} of the abs_rel")
    h, w = err_sum.shape
    corner = np.zeros_like(err_sum, bool)
    corner[int(0.7 * h):, :int(0.15 * w)] = True
    corner[int(0.7 * h):, w - int(0.15 * w):] = True
    print(f"mean abs_rel in the bottom corners (30 % x 15 %, {count[corner].sum() / count.sum():.3f} of "
          f"the valid pixels) {err_sum[corner].sum() / count[corner].sum():.3f}, elsewhere "
          f"{err_sum[~corner].sum() / count[~corner].sum():.3f}")
    mean = err_sum / np.maximum(count, 1)
    png.from_array((np.clip(mean, 0, 1) * 255).astype(np.uint8).tolist(), "L").save(out_png)
    print(f"wrote {out_png}")


if __name__ == "__main__":
    main()
