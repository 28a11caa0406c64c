"""A crop of two saved DPS samples, their plain mean, their consensus and the truth, with each one's error
(docs/images/consensus_dev501.jpg; docs/reconstruction.md, "The consensus of the samples").

    python scripts/consensus_picture.py runs/dev/dev501 runs/dev/rec_dev501_s0,runs/dev/rec_dev501_s1 \\
        docs/images/consensus_dev501.jpg [--crop 560,300,192]

RUNs are DPS stages saved by `dora reconstruct ... --refine 0 --fill-below 0 --posterior-samples 1` (see
scripts/replay_refine.py). Top row: diffuse (sRGB); bottom row: red = |diffuse error| x 20, green = normal error
(3 deg full). Prints each candidate's diffuse rms error and mean normal error over the crop."""
from __future__ import annotations

import argparse

import numpy as np
import torch
from PIL import Image

from dora_face.core import consistency as C
from dora_face.core.evaluate import normal_angle_map
from dora_face.core.fileio import linear_to_srgb
from dora_face.core.maps import maps_to_model, model_to_maps, read_maps


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("subject"); ap.add_argument("runs"); ap.add_argument("out")
    ap.add_argument("--crop", default="560,300,192", help="ROW,COL,SIZE in texels, rows from the top")
    a = ap.parse_args()
    y0, x0, s = (int(v) for v in a.crop.split(","))
    runs = a.runs.split(",")
    xs = [maps_to_model(read_maps(r)) for r in runs]
    n = xs[0].shape[-1]
    gt = read_maps(f"{a.subject}/gt", resolution=n)
    stack = torch.stack(xs)
    cands = {f"sample {k + 1}": x for k, x in enumerate(xs)}
    cands |= {"plain mean": stack.mean(0), "consensus": C.consensus_mean(stack), "truth": None}
    crop = lambda t: t[..., y0:y0 + s, x0:x0 + s]
    to8 = lambda t: (np.clip(t, 0, 1) * 255 + 0.5).astype(np.uint8)
    truth_srgb = linear_to_srgb(gt.diffuse)
    top, bottom = [], []
    for name, x in cands.items():
        m = gt if x is None else model_to_maps(x, 0.4)
        d = linear_to_srgb(m.diffuse)
        err, ang = crop(d - truth_srgb), crop(normal_angle_map(m.normal, gt.normal))
        top.append(to8(crop(d).permute(1, 2, 0).numpy()))
        bottom.append(to8(np.stack([err.abs().mean(0).numpy() * 20, ang.numpy() / 3, np.zeros((s, s))], -1)))
        if x is not None:
            print(f"{name}: diffuse rms error {float(err.square().mean().sqrt()):.4f}, "
                  f"normal error {float(ang.mean()):.2f} deg (over the crop)")
    img = np.concatenate([np.concatenate(top, 1), np.concatenate(bottom, 1)], 0)
    Image.fromarray(img).resize((img.shape[1] * 2, img.shape[0] * 2), Image.NEAREST).save(a.out, quality=88)
    print(f"wrote {a.out}")


if __name__ == "__main__":
    main()
