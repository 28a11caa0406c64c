"""Make the comparison pictures in docs/images from reconstruction folders.

    python scripts/make_figures.py maps OUT.png CAPTURE DIR[:LABEL] ... [--crop ROW COL SIZE]
        one row per folder (truth first): diffuse (sRGB), specular, normal, each full and a 1:1 crop

    python scripts/make_figures.py seams OUT.png DIR_A DIR_B --labels A B [--crop ROW COL SIZE]
        crops around a patch corner (diffuse, specular, normal), side by side, patch-window borders marked

    python scripts/make_figures.py sweep OUT.jpg CAPTURE [--frames 6]
        the filming guide's picture: frames along the sweep, and the path of the phone around the head seen from
        above (yaw) and from the front (yaw against height), from the capture's transforms.json

    python scripts/make_figures.py row OUT.jpg IMAGE[:LABEL] ...
        pictures side by side, each labelled (the README's picture: batch.py renders of the truth and the result)

    python scripts/make_figures.py normal-error OUT.png CAPTURE DIR[:LABEL] ... [--max-deg 3]
        one row per folder (a flat map first): the normal's angle error to the truth, as is and both blurred at
        16 texels (the low-frequency tilt), black 0 to white --max-deg, unobserved texels blue
"""

from __future__ import annotations

import argparse
from pathlib import Path

import numpy as np
from PIL import Image, ImageDraw

from dora_face.core.evaluate import normal_angle_map, patch_borders
from dora_face.core.fileio import linear_to_srgb, read_json
from dora_face.core.maps import read_maps


def _tiles(folder: Path, crop: tuple[int, int, int], tile: int) -> list[np.ndarray]:
    m = read_maps(folder)
    hwc = lambda t: t.numpy().transpose(1, 2, 0)
    imgs = [hwc(linear_to_srgb(m.diffuse)), np.repeat(hwc(m.specular), 3, 2), hwc((m.normal + 1) / 2)]
    r, c, s = crop
    out = []
    for a in imgs:
        out.append(_fit(a, tile))
        out.append(_fit(a[r:r + s, c:c + s], tile, nearest=True))
    return out


def _fit(a: np.ndarray, tile: int, nearest: bool = False) -> np.ndarray:
    im = Image.fromarray((np.clip(a, 0, 1) * 255 + 0.5).astype(np.uint8))
    im = im.resize((tile, tile), Image.NEAREST if nearest else Image.LANCZOS)
    return np.asarray(im)


def _label(img: np.ndarray, text: str) -> np.ndarray:
    im = Image.fromarray(img)
    d = ImageDraw.Draw(im)
    d.rectangle([0, 0, 8 + 7 * len(text), 16], fill=(0, 0, 0))
    d.text((4, 2), text, fill=(255, 255, 255))
    return np.asarray(im)


def _entry(d: str) -> tuple[Path, str]:
    """DIR[:LABEL] -> (folder, label; the folder's name when no label is given)."""
    folder, _, label = d.partition(":")
    return Path(folder), label or Path(folder).name


def maps_figure(out: Path, capture: Path, dirs: list[str], crop, tile: int = 256) -> None:
    rows = []
    entries = [(capture / "gt", "truth")] + [_entry(d) for d in dirs]
    for folder, label in entries:
        t = _tiles(folder, crop, tile)
        t[0] = _label(t[0], label)
        rows.append(np.concatenate(t, 1))
    Image.fromarray(np.concatenate(rows, 0)).save(out)


def seams_figure(out: Path, dirs: list[Path], labels: list[str], crop, tile: int = 320) -> None:
    """One column per folder, one row per map (diffuse sRGB, specular, normal), patch-window borders dotted."""
    cols = []
    for folder, label in zip(dirs, labels):
        m = read_maps(folder)
        rep = read_json(folder / "report.json") if (folder / "report.json").is_file() else {}
        hwc = lambda t: t.numpy().transpose(1, 2, 0)
        imgs = [hwc(linear_to_srgb(m.diffuse)), np.repeat(hwc(m.specular), 3, 2), hwc((m.normal + 1) / 2)]
        r, c, s = crop
        scale = tile / s
        rows = []
        for a in imgs:
            img = _fit(a[r:r + s, c:c + s], tile, nearest=True).copy()
            for b in patch_borders(m.resolution, rep):
                for lo, axis in ((r, 0), (c, 1)):
                    if lo <= b < lo + s:
                        k = int((b - lo) * scale)
                        if axis == 0:
                            img[k, ::6] = (255, 255, 0)
                        else:
                            img[::6, k] = (255, 255, 0)
            rows.append(img)
        rows[0] = _label(rows[0], label)
        cols.append(np.concatenate(rows, 0))
    Image.fromarray(np.concatenate(cols, 1)).save(out)


def normal_error_figure(out: Path, capture: Path, dirs: list[str], max_deg: float = 3.0, tile: int = 384) -> None:
    import torch

    from dora_face.core.consistency import gaussian_blur

    gt = read_maps(capture / "gt")
    entries = [(None, "flat map")] + [_entry(d) for d in dirs]
    angle = lambda a, b: normal_angle_map(a, b).numpy()
    rows = []
    for folder, label in entries:
        m = read_maps(folder, resolution=gt.resolution) if folder else None
        n = m.normal if m else torch.zeros_like(gt.normal).index_fill_(0, torch.tensor([2]), 1.0)
        seen = None
        if folder and (folder / "confidence.png").is_file():
            seen = np.asarray(Image.open(folder / "confidence.png").resize(
                (gt.resolution, gt.resolution))).astype(np.float32) > 0
        tiles = []
        for e in (angle(n, gt.normal), angle(gaussian_blur(n, 16), gaussian_blur(gt.normal, 16))):
            rgb = np.repeat(np.clip(e / max_deg, 0, 1)[..., None], 3, 2)
            if seen is not None:
                rgb[~seen] = (0.1, 0.2, 0.5)
            tiles.append(_fit(rgb, tile))
        tiles[0] = _label(tiles[0], f"{label}: as is")
        tiles[1] = _label(tiles[1], "blurred 16 texels")
        rows.append(np.concatenate(tiles, 1))
    Image.fromarray(np.concatenate(rows, 0)).save(out)


def sweep_figure(out: Path, capture: Path, n_frames: int = 6, tile: int = 200) -> None:
    """Frames along the sweep (top row) and the phone's path: from above, and yaw against height (bottom row)."""
    import math

    meta = read_json(capture / "transforms.json")
    frames = meta["frames"]
    picks = [frames[round(i * (len(frames) - 1) / max(n_frames - 1, 1))] for i in range(n_frames)]
    top = []
    for fr in picks:
        im = Image.open(capture / fr["file_path"]).convert("RGB")
        w, h = im.size
        side = min(w, h)
        im = im.crop(((w - side) // 2, (h - side) // 2, (w + side) // 2, (h + side) // 2)).resize((tile, tile))
        top.append(np.asarray(im))
    strip = np.concatenate(top, 1)
    c2w = np.array([f["transform_matrix"] for f in frames], dtype=np.float64)
    pos = c2w[:, :3, 3]
    # the point the cameras look at: least squares to their optical axes (-z in the Blender/NeRF convention)
    axes = -c2w[:, :3, 2] / np.linalg.norm(c2w[:, :3, 2], axis=1, keepdims=True)
    proj = np.eye(3)[None] - axes[:, :, None] * axes[:, None, :]
    centre = np.linalg.solve(proj.sum(0), np.einsum("nij,nj->i", proj, pos))
    rel = pos - centre
    yaw = np.degrees(np.arctan2(rel[:, 0], rel[:, 2]))
    dist = np.linalg.norm(rel, axis=1)
    pitch = np.degrees(np.arcsin(np.clip(rel[:, 1] / dist, -1, 1)))
    width, height = strip.shape[1], 260
    panel = Image.new("RGB", (width, height), (250, 250, 250))
    d = ImageDraw.Draw(panel)
    # left: from above; the head a circle, the phone's positions on the arc, arrows toward the face
    cx, cy, r = width // 4, height // 2 + 10, 95
    d.ellipse([cx - 22, cy - 26, cx + 22, cy + 26], outline=(60, 60, 60), width=2)
    d.polygon([(cx - 6, cy + 25), (cx + 6, cy + 25), (cx, cy + 36)], fill=(60, 60, 60))  # the nose: the face's front
    pts = []
    for k in range(len(frames)):
        a = math.radians(yaw[k])
        px, py = cx + r * math.sin(a), cy + r * math.cos(a)
        pts.append((px, py))
        d.line([px, py, px + 0.18 * (cx - px), py + 0.18 * (cy - py)], fill=(200, 90, 40), width=2)
    d.line(pts, fill=(200, 90, 40), width=1)
    for k in (0, len(frames) - 1):
        d.ellipse([pts[k][0] - 4, pts[k][1] - 4, pts[k][0] + 4, pts[k][1] + 4], fill=(200, 90, 40))
    d.text((pts[0][0] - 20, pts[0][1] + 8), "start", fill=(0, 0, 0))
    d.text((pts[-1][0] - 10, pts[-1][1] + 8), "end", fill=(0, 0, 0))
    d.text((8, 6), f"from above: ear to ear, {yaw.min():.0f} to {yaw.max():.0f} deg, "
                   f"{dist.min():.0f}-{dist.max():.0f} cm", fill=(0, 0, 0))
    # right: yaw against height, the slow S of a handheld sweep
    x0, x1, y0, y1 = width // 2 + 40, width - 30, 40, height - 40
    d.rectangle([x0, y0, x1, y1], outline=(160, 160, 160))
    d.line([x0, (y0 + y1) / 2, x1, (y0 + y1) / 2], fill=(210, 210, 210))
    span = max(abs(pitch).max(), 10.0)
    sx = lambda v: x0 + (v - yaw.min()) / max(yaw.max() - yaw.min(), 1) * (x1 - x0)
    sy = lambda v: (y0 + y1) / 2 - v / span * (y1 - y0) / 2
    d.line([(sx(a), sy(b)) for a, b in zip(yaw, pitch)], fill=(40, 90, 200), width=2)
    for a, b in zip(yaw, pitch):
        d.ellipse([sx(a) - 3, sy(b) - 3, sx(a) + 3, sy(b) + 3], fill=(40, 90, 200))
    d.text((x0, 14), f"seen from the front: side to side against height ({pitch.min():+.0f} to {pitch.max():+.0f} deg), "
                     f"{len(frames)} frames", fill=(0, 0, 0))
    d.text((x0, y1 + 6), "one ear", fill=(0, 0, 0))
    d.text((x1 - 70, y1 + 6), "the other ear", fill=(0, 0, 0))
    Image.fromarray(np.concatenate([strip, np.asarray(panel)], 0)).save(out, quality=85)


def row_figure(out: Path, images: list[str]) -> None:
    tiles = []
    for entry in images:
        path, label = _entry(entry)
        tiles.append(_label(np.asarray(Image.open(path).convert("RGB")), label if ":" in entry else ""))
    h = min(t.shape[0] for t in tiles)
    tiles = [t[:h] for t in tiles]
    Image.fromarray(np.concatenate(tiles, 1)).save(out, quality=90)


def main() -> None:
    ap = argparse.ArgumentParser()
    sub = ap.add_subparsers(dest="what", required=True)
    a = sub.add_parser("maps")
    a.add_argument("out", type=Path)
    a.add_argument("capture", type=Path)
    a.add_argument("dirs", nargs="+")
    a.add_argument("--crop", type=int, nargs=3, default=(300, 380, 128))
    b = sub.add_parser("seams")
    b.add_argument("out", type=Path)
    b.add_argument("dirs", type=Path, nargs="+")
    b.add_argument("--labels", nargs="+", required=True)
    b.add_argument("--crop", type=int, nargs=3, default=(160, 160, 192))
    c = sub.add_parser("normal-error")
    c.add_argument("out", type=Path)
    c.add_argument("capture", type=Path)
    c.add_argument("dirs", nargs="+")
    c.add_argument("--max-deg", type=float, default=3.0)
    e = sub.add_parser("sweep")
    e.add_argument("out", type=Path)
    e.add_argument("capture", type=Path)
    e.add_argument("--frames", type=int, default=6)
    g = sub.add_parser("row")
    g.add_argument("out", type=Path)
    g.add_argument("images", nargs="+")
    args = ap.parse_args()
    if args.what == "row":
        row_figure(args.out, args.images)
    elif args.what == "sweep":
        sweep_figure(args.out, args.capture, args.frames)
    elif args.what == "normal-error":
        normal_error_figure(args.out, args.capture, args.dirs, args.max_deg)
    elif args.what == "maps":
        maps_figure(args.out, args.capture, args.dirs, tuple(args.crop))
    else:
        seams_figure(args.out, args.dirs, args.labels, tuple(args.crop))


if __name__ == "__main__":
    main()
