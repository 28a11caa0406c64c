"""The training curve as a PNG, drawn with Pillow: `python -m dora_face.training.plots NAME.loss.csv OUT.png`.

Reads the loss log that `dora train-prior` writes (step, loss, val_loss, ...)
and draws the training loss (thin, grey: mean over each log interval), its
running mean (black) and the validation loss (red dots: EMA weights, a fixed
batch with fixed sigmas and noise) on a log-scaled y axis over steps.
"""

from __future__ import annotations

import argparse
import csv
import math
from pathlib import Path

import numpy as np

from ..core.fileio import write_image_8bit


def read_log(path: str | Path) -> dict[str, np.ndarray]:
    """The loss log by step. A resumed run logs again the steps after its last checkpoint: the later rows win."""
    with open(path, newline="") as f:
        by_step = {int(float(r["step"])): r for r in csv.DictReader(f)}
    rows = [by_step[k] for k in sorted(by_step)]
    step = np.array([float(r["step"]) for r in rows])
    loss = np.array([float(r["loss"]) for r in rows])
    vs = np.array([float(r["step"]) for r in rows if r.get("val_loss")])
    vl = np.array([float(r["val_loss"]) for r in rows if r.get("val_loss")])
    el = np.array([float(r.get("elapsed_s") or "nan") for r in rows])
    return {"step": step, "loss": loss, "val_step": vs, "val_loss": vl, "elapsed_s": el}


def plot_loss(path: str | Path, out: str | Path, width: int = 720, height: int = 360, title: str = "") -> Path:
    from PIL import Image, ImageDraw

    log = read_log(path)
    step, loss = log["step"], log["loss"]
    k = max(1, len(loss) // 50)
    smooth = np.convolve(loss, np.ones(k) / k, mode="valid")
    s_step = step[k - 1:]
    ys = np.concatenate([loss, log["val_loss"]])
    lo, hi = math.log10(max(ys.min(), 1e-6)), math.log10(ys.max())
    lo, hi = lo - 0.05 * (hi - lo + 1e-9), hi + 0.05 * (hi - lo + 1e-9)
    ml, mr, mt, mb = 64, 16, 28, 40
    im = Image.new("RGB", (width, height), "white")
    d = ImageDraw.Draw(im)
    x0, x1 = step.min(), max(step.max(), step.min() + 1)

    def px(s, y):
        return (ml + (s - x0) / (x1 - x0) * (width - ml - mr),
                mt + (hi - math.log10(max(y, 1e-6))) / (hi - lo) * (height - mt - mb))

    d.rectangle([ml, mt, width - mr, height - mb], outline=(0, 0, 0))
    for e in range(math.floor(lo), math.ceil(hi) + 1):
        for m in ((1, 2, 5) if hi - lo > 1.5 else (1, 1.5, 2, 3, 4, 5, 6, 7, 8, 9)):
            y = m * 10.0**e
            if lo <= math.log10(y) <= hi:
                _, yy = px(x0, y)
                d.line([ml, yy, width - mr, yy], fill=(225, 225, 225))
                d.text((4, yy - 6), f"{y:g}", fill=(0, 0, 0))
    for t in np.linspace(x0, x1, 6):
        xx, _ = px(t, 10**lo)
        d.text((xx - 12, height - mb + 6), f"{int(t)}", fill=(0, 0, 0))
    d.text((width // 2 - 20, height - 18), "step", fill=(0, 0, 0))
    d.line([px(s, y) for s, y in zip(step, loss)], fill=(170, 170, 170), width=1)
    if len(smooth) > 1:
        d.line([px(s, y) for s, y in zip(s_step, smooth)], fill=(0, 0, 0), width=2)
    for s, y in zip(log["val_step"], log["val_loss"]):
        xx, yy = px(s, y)
        d.ellipse([xx - 3, yy - 3, xx + 3, yy + 3], fill=(200, 30, 30))
    d.text((ml, 8), title or "EDM loss: training (grey, black = running mean), validation (red, EMA)", fill=(0, 0, 0))
    write_image_8bit(out, np.asarray(im).astype(np.float64) / 255)
    return Path(out)


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(prog="python -m dora_face.training.plots", description=__doc__,
                                formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("log", type=Path)
    p.add_argument("out", type=Path)
    p.add_argument("--title", default="")
    args = p.parse_args(argv)
    plot_loss(args.log, args.out, title=args.title)
    print(args.out)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
