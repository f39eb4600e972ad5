#!/usr/bin/env python3
"""SfmLearner-Pytorch parity fixture and export check for `vo` (issue 20).

Builds DispNetS and PoseExpNet from their published description (SfMLearner, Zhou et al. 2017,
and its PyTorch port's layer list; written here from that description, at a width multiplier so the
fixture stays small), and either

  make-fixture OUT   seeds the weights, saves `dispnet_model_best.pth.tar` and
                     `exp_pose_model_best.pth.tar` the way SfmLearner-Pytorch does
                     (`torch.save({'epoch': .., 'state_dict': ..})`), the pose net once more in the
                     legacy (pre-1.6, non-zip) format, a hostile checkpoint whose pickle names
                     `os.system`, a fixed input snippet and the expected outputs as float32 .npy;
  check-export DIR   loads the two files `vo export-weights` wrote with `torch.load(...,
                     weights_only=True)['state_dict']` into the classes with `strict=True`, runs
                     them on the fixture input and compares with the fixture's expected outputs.

Needs torch and numpy (not needed by `make test`: the fixture is committed).
"""
import argparse
import json
import os
import sys

import numpy as np
import torch
import torch.nn as nn
import torch.nn.functional as F

WIDTH = 1.0 / 16  # the fixture's width multiplier: vo's `width_mult`
MIN_CHANNELS = 4  # vo's floor on every layer's channels
H, W = 64, 208    # the fixture's input size
SEED = 20


def ch(c, width):
    return max(int(round(c * width)), MIN_CHANNELS)


# ---- DispNetS: 7 two-conv encoder blocks, upconv + iconv decoder, 4 disparity heads ----

def downsample_conv(c_in, c_out, k):
    return nn.Sequential(
        nn.Conv2d(c_in, c_out, k, stride=2, padding=(k - 1) // 2), nn.ReLU(inplace=True),
        nn.Conv2d(c_out, c_out, k, padding=(k - 1) // 2), nn.ReLU(inplace=True))


def conv3(c_in, c_out):
    return nn.Sequential(nn.Conv2d(c_in, c_out, 3, padding=1), nn.ReLU(inplace=True))


def upconv3(c_in, c_out):
    return nn.Sequential(
        nn.ConvTranspose2d(c_in, c_out, 3, stride=2, padding=1, output_padding=1),
        nn.ReLU(inplace=True))


def predict_disp(c_in):
    return nn.Sequential(nn.Conv2d(c_in, 1, 3, padding=1), nn.Sigmoid())


def crop_like(x, ref):
    return x[:, :, :ref.size(2), :ref.size(3)]


class DispNetS(nn.Module):
    def __init__(self, width=1.0, alpha=10.0, beta=0.01):
        super().__init__()
        self.alpha, self.beta = alpha, beta
        cp = [ch(c, width) for c in (32, 64, 128, 256, 512, 512, 512)]
        up = [ch(c, width) for c in (512, 512, 256, 128, 64, 32, 16)]
        kernels = (7, 5, 3, 3, 3, 3, 3)
        c_in = 3
        for i in range(7):
            setattr(self, f"conv{i + 1}", downsample_conv(c_in, cp[i], kernels[i]))
            c_in = cp[i]
        c_in = cp[6]
        for i, n in enumerate(range(7, 0, -1)):
            setattr(self, f"upconv{n}", upconv3(c_in, up[i]))
            c_in = up[i]
        # iconv n: cat(upconv n, encoder skip n-1, upsampled disp for n <= 3)
        skips = {7: cp[5], 6: cp[4], 5: cp[3], 4: cp[2], 3: cp[1], 2: cp[0], 1: 0}
        for i, n in enumerate(range(7, 0, -1)):
            extra = 1 if n <= 3 else 0
            setattr(self, f"iconv{n}", conv3(up[i] + skips[n] + extra, up[i]))
        for n, c in zip((4, 3, 2, 1), (up[3], up[4], up[5], up[6])):
            setattr(self, f"predict_disp{n}", predict_disp(c))

    def forward(self, x):
        enc = [x]
        for i in range(1, 8):
            enc.append(getattr(self, f"conv{i}")(enc[-1]))
        feat = enc[7]
        disps = {}
        for n in range(7, 0, -1):
            ref = enc[n - 1]
            parts = [crop_like(getattr(self, f"upconv{n}")(feat), ref)]
            if n > 1:
                parts.append(ref)
            if n <= 3:
                d = F.interpolate(disps[n + 1], scale_factor=2, mode="bilinear", align_corners=False)
                parts.append(crop_like(d, ref))
            feat = getattr(self, f"iconv{n}")(torch.cat(parts, 1))
            if n <= 4:
                disps[n] = self.alpha * getattr(self, f"predict_disp{n}")(feat) + self.beta
        return [disps[1], disps[2], disps[3], disps[4]]


# ---- PoseExpNet: 7 stride-2 convs, 1x1 pose head x0.01, explainability upconvs ----

def conv_s2(c_in, c_out, k):
    return nn.Sequential(nn.Conv2d(c_in, c_out, k, stride=2, padding=(k - 1) // 2),
                         nn.ReLU(inplace=True))


def upconv4(c_in, c_out):
    return nn.Sequential(nn.ConvTranspose2d(c_in, c_out, 4, stride=2, padding=1),
                         nn.ReLU(inplace=True))


class PoseExpNet(nn.Module):
    def __init__(self, nb_ref_imgs=2, output_exp=True, width=1.0):
        super().__init__()
        self.nb_ref_imgs, self.output_exp = nb_ref_imgs, output_exp
        cp = [ch(c, width) for c in (16, 32, 64, 128, 256, 256, 256)]
        kernels = (7, 5, 3, 3, 3, 3, 3)
        c_in = 3 * (1 + nb_ref_imgs)
        for i in range(7):
            setattr(self, f"conv{i + 1}", conv_s2(c_in, cp[i], kernels[i]))
            c_in = cp[i]
        self.pose_pred = nn.Conv2d(cp[6], 6 * nb_ref_imgs, 1, padding=0)
        if output_exp:
            up = [ch(c, width) for c in (256, 128, 64, 32, 16)]
            c_in = cp[4]
            for i, n in enumerate(range(5, 0, -1)):
                setattr(self, f"upconv{n}", upconv4(c_in, up[i]))
                c_in = up[i]
            for n, c in zip((4, 3, 2, 1), (up[1], up[2], up[3], up[4])):
                setattr(self, f"predict_mask{n}", nn.Conv2d(c, nb_ref_imgs, 3, padding=1))

    def forward(self, target, refs):
        x = torch.cat([target] + list(refs), 1)
        enc = [x]
        for i in range(1, 8):
            enc.append(getattr(self, f"conv{i}")(enc[-1]))
        pose = self.pose_pred(enc[7]).mean(3).mean(2)
        pose = 0.01 * pose.view(pose.size(0), self.nb_ref_imgs, 6)
        if not self.output_exp:
            return None, pose
        feat = enc[5]
        masks = {}
        for n in range(5, 0, -1):
            ref = enc[n - 1]
            feat = getattr(self, f"upconv{n}")(feat)[:, :, :ref.size(2), :ref.size(3)]
            if n <= 4:
                masks[n] = torch.sigmoid(getattr(self, f"predict_mask{n}")(feat))
        return [masks[1], masks[2], masks[3], masks[4]], pose


def seeded_nets(width):
    torch.manual_seed(SEED)
    disp, pose = DispNetS(width), PoseExpNet(2, True, width)
    with torch.no_grad():
        for net in (disp, pose):
            for name, p in net.named_parameters():
                # Xavier weights and small random biases (the published init zeroes the biases:
                # random ones make every bias count in the comparison).
                if name.endswith("weight"):
                    nn.init.xavier_uniform_(p)
                else:
                    nn.init.uniform_(p, -0.1, 0.1)
    return disp.eval(), pose.eval()


def fixture_inputs():
    g = torch.Generator().manual_seed(SEED + 1)
    frames = [torch.rand(1, 3, H, W, generator=g) * 2 - 1 for _ in range(3)]
    return frames[1], [frames[0], frames[2]]  # target = the middle frame


def outputs(disp, pose, tgt, refs):
    with torch.no_grad():
        disps = disp(tgt)
        masks, pose_vec = pose(tgt, refs)
    out = {f"disp{i + 1}": d for i, d in enumerate(disps)}
    out.update({f"mask{i + 1}": m for i, m in enumerate(masks)})
    out["pose"] = pose_vec
    return out


def save_npy(path, t):
    np.save(path, t.detach().cpu().numpy().astype(np.float32))


class Hostile:
    """Pickles as a call of os.system: what `torch.load` of old would have run."""

    def __reduce__(self):
        return (os.system, ("echo this checkpoint ran code",))


def make_fixture(out):
    os.makedirs(out, exist_ok=True)
    disp, pose = seeded_nets(WIDTH)
    torch.save({"epoch": 3, "state_dict": disp.state_dict()},
               os.path.join(out, "dispnet_model_best.pth.tar"))
    torch.save({"epoch": 3, "state_dict": pose.state_dict()},
               os.path.join(out, "exp_pose_model_best.pth.tar"))
    torch.save({"epoch": 3, "state_dict": pose.state_dict()},
               os.path.join(out, "exp_pose_legacy.pth.tar"), _use_new_zipfile_serialization=False)
    # Legacy format: the zip crate vo uses rejects torch's zip64 records in an archive without any
    # storage record ("Invalid Central Directory header"), which would hide the pickle check.
    torch.save({"epoch": 0, "state_dict": Hostile()}, os.path.join(out, "hostile_os_system.pth.tar"),
               _use_new_zipfile_serialization=False)
    tgt, refs = fixture_inputs()
    save_npy(os.path.join(out, "input_target.npy"), tgt)
    save_npy(os.path.join(out, "input_sources.npy"), torch.cat(refs, 0).unsqueeze(0))
    for name, t in outputs(disp, pose, tgt, refs).items():
        save_npy(os.path.join(out, f"expected_{name}.npy"), t)
    meta = {"width_mult": WIDTH, "min_channels": MIN_CHANNELS, "height": H, "width": W,
            "seed": SEED, "torch": torch.__version__,
            "dispnet_params": sum(p.numel() for p in disp.parameters()),
            "posenet_params": sum(p.numel() for p in pose.parameters()),
            "full_width_params": [sum(p.numel() for p in DispNetS(1.0).parameters()),
                                  sum(p.numel() for p in PoseExpNet(2, True, 1.0).parameters())]}
    with open(os.path.join(out, "fixture.json"), "w") as f:
        json.dump(meta, f, indent=1)
    print(json.dumps(meta))


def check_export(export_dir, fixture):
    meta = json.load(open(os.path.join(fixture, "fixture.json")))
    width = meta["width_mult"]
    disp, pose = DispNetS(width), PoseExpNet(2, True, width)
    for net, name in ((disp, "dispnet_model_best.pth.tar"), (pose, "exp_pose_model_best.pth.tar")):
        ck = torch.load(os.path.join(export_dir, name), map_location="cpu", weights_only=True)
        result = net.load_state_dict(ck["state_dict"], strict=True)
        print(f"{name}: torch.load(weights_only=True) + load_state_dict(strict=True): {result}")
    tgt, refs = fixture_inputs()
    worst = 0.0
    for name, t in outputs(disp.eval(), pose.eval(), tgt, refs).items():
        want = np.load(os.path.join(fixture, f"expected_{name}.npy"))
        err = float(np.abs(t.numpy() - want).max())
        worst = max(worst, err)
        print(f"{name}: max |exported - fixture| = {err:.3g}")
    print(f"worst {worst:.3g}")
    return 0 if worst < 1e-5 else 1


def main():
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    sub = ap.add_subparsers(dest="cmd", required=True)
    m = sub.add_parser("make-fixture")
    m.add_argument("out")
    c = sub.add_parser("check-export")
    c.add_argument("export_dir")
    # The committed fixture, found from this script's place, so the check runs from any folder.
    here = os.path.dirname(os.path.abspath(__file__))
    c.add_argument("--fixture", default=os.path.join(here, "..", "tests", "fixtures", "sfmlearner_tiny"))
    a = ap.parse_args()
    if a.cmd == "make-fixture":
        make_fixture(a.out)
        return 0
    return check_export(a.export_dir, a.fixture)


if __name__ == "__main__":
    sys.exit(main())
