"""Procedural datasets: scan folders of generated subjects for training, contact sheets and close-ups for the
docs, and the `dora make-dataset` command. The generator itself is core/skin (it ships: the demo subject uses
it); this module does not.
"""

from __future__ import annotations

import argparse
import math
import shutil
from pathlib import Path

import numpy as np
import torch
import torch.nn.functional as F

from ..core.errors import SettingsError
from ..core.fileio import linear_to_srgb, write_image_8bit, write_json
from ..core.maps import Maps, write_maps
from ..core.mesh import Template, load_template
from ..core.skin import VARIANTS, SubjectParams, generate, generate_subject, height_to_normal, sample_params

# recorded in params.json and dataset.json: which generator made the maps
GENERATOR = generate.__module__.rpartition(".")[0]

__all__ = ["write_dataset", "make_dataset", "contact_sheet", "closeups", "write_doc_images", "add_commands",
           # the generator's entry points, so that one import serves dataset scripts
           "SubjectParams", "sample_params", "generate", "generate_subject", "height_to_normal"]

# ============================================================================ datasets and pictures


def write_dataset(out_dir: str | Path, n: int, resolution: int = 1024, seed: int = 0, force: bool = False,
                  template: Template | None = None, progress: bool = True, variant: str = "demo",
                  on_subject=None) -> list[Path]:
    """Write `n` subjects as scan folders `out_dir/subject_000/` .. and `out_dir/dataset.json`; returns the folders.
    on_subject(k, n) before subject k (core.api.make_dataset's progress); raising from it (Cancelled) stops the
    run there, leaving the subjects before k whole.

    Each folder holds the contract's 16-bit PNG maps (diffuse_albedo, specular_albedo,
    normal, roughness) and params.json (the sampled parameters); subject k uses
    seed `seed + k`. A subject is written into a hidden temporary folder and
    renamed when complete, so an interrupted run leaves only whole subjects
    (dataset readers skip dot-folders). Refuses a non-empty `out_dir` unless
    `force`, which replaces the subject_* folders and dataset.json there.
    """
    out = Path(out_dir)
    if isinstance(n, bool) or not isinstance(n, (int, np.integer)) or n < 1:
        raise SettingsError(f"--procedural {n!r}: the number of subjects must be a positive integer. "
                            "Fix: pass N >= 1.")
    if isinstance(resolution, bool) or not isinstance(resolution, (int, np.integer)) or not 16 <= resolution <= 8192:
        raise SettingsError(f"--resolution {resolution!r}: must be an integer from 16 to 8192. "
                            "Fix: pass e.g. --resolution 1024 (the default).")
    if variant not in VARIANTS:
        raise SettingsError(f"--variant {variant!r}: choose one of {', '.join(VARIANTS)} (demo: the shipped "
                            "prior's distribution; broad: wider specular, relief, tones, hair, blemishes, makeup).")
    if out.exists() and not out.is_dir():
        raise SettingsError(f"{out}: exists and is not a folder. Fix: choose another output folder.")
    if out.is_dir() and any(out.iterdir()):
        if not force:
            raise SettingsError(f"{out}: the folder is not empty. Fix: choose a new or empty folder, "
                                "or pass --force to replace the subjects in it.")
        for old in out.iterdir():  # only what this function writes
            if old.is_dir() and (old.name.startswith("subject_") or old.name.startswith(".subject_")):
                shutil.rmtree(old)
        (out / "dataset.json").unlink(missing_ok=True)
    from tqdm import tqdm

    template = template or load_template()
    out.mkdir(parents=True, exist_ok=True)
    width = max(3, len(str(n - 1)))
    folders = []
    for k in tqdm(range(n), desc="procedural subjects", unit="subject", disable=not progress):
        if on_subject is not None:
            on_subject(k, n)
        folder = out / f"subject_{k:0{width}d}"
        tmp = out / f".{folder.name}.tmp"
        if tmp.exists():
            shutil.rmtree(tmp)
        subj = generate(seed + k, resolution, template, variant=variant)
        write_maps(tmp, subj.maps, exr=False)
        extra = {"variant": variant} if variant != "demo" else {}  # demo files as before the variants existed
        write_json(tmp / "params.json", {"generator": GENERATOR, "resolution": resolution, **extra,
                                         **subj.params.to_json()})
        tmp.rename(folder)
        folders.append(folder)
    write_json(out / "dataset.json", {"generator": GENERATOR, "kind": "procedural", "variant": variant, "subjects": n,
                                      "resolution": resolution, "first_seed": seed,
                                      "template": str(template.folder.name)})
    return folders


# `dora eval-prior` calls it by this name
make_dataset = write_dataset


def _preview_tiles(maps: Maps, size: int) -> np.ndarray:
    """[size, 3*size, 3] float: diffuse (sRGB), specular (grey, x1.6), normal ((n+1)/2), side by side."""
    def down(t):
        return F.interpolate(t[None], size=(size, size), mode="area")[0] if t.shape[-1] != size else t
    d = linear_to_srgb(down(maps.diffuse).clamp(0, 1))
    s = (down(maps.specular) * 1.6).clamp(0, 1).expand(3, -1, -1)
    nr = F.normalize(down(maps.normal), dim=0) * 0.5 + 0.5
    return torch.cat([d, s, nr], 2).permute(1, 2, 0).numpy()


def contact_sheet(subjects: list[Maps], path: str | Path, tile: int = 256, columns: int = 2,
                  gap: int = 6) -> Path:
    """Write a grid PNG: one cell per subject with its diffuse (sRGB), specular and normal side by side."""
    if not subjects:
        raise SettingsError("contact_sheet: no subjects given. Fix: pass at least one Maps.")
    cells = [_preview_tiles(m, tile) for m in subjects]
    rows = int(math.ceil(len(cells) / columns))
    h, w = tile, 3 * tile
    sheet = np.ones((rows * (h + gap) + gap, columns * (w + gap) + gap, 3), np.float32)
    for k, c in enumerate(cells):
        i, j = divmod(k, columns)
        y, x = gap + i * (h + gap), gap + j * (w + gap)
        sheet[y:y + h, x:x + w] = c
    write_image_8bit(path, sheet)
    return Path(path)


# close-up windows: (name, landmark index or UV, offset) in UV; windows are square, `size` texels at 1:1
_CLOSEUP_SPOTS = (("forehead", 27, (0.0, 0.16)), ("nose", 30, (0.0, -0.01)), ("lips", 62, (0.0, -0.02)),
                  ("eyebrow", 19, (0.02, -0.01)), ("cheek", 2, (0.14, 0.02)), ("chin", 8, (0.0, 0.07)))


def closeups(subjects: list[Maps], path: str | Path, size: int = 128, template: Template | None = None,
             gap: int = 4) -> Path:
    """Write a PNG of 1:1 crops (diffuse, specular, normal) at forehead, nose, lips, eyebrow, cheek, chin.

    One row per subject and map kind; the columns are the six spots.
    """
    template = template or load_template()
    lm = np.asarray(template.landmark_uvs)
    rows = []
    for m in subjects:
        n = m.resolution
        kinds = [linear_to_srgb(m.diffuse.clamp(0, 1)), (m.specular * 1.6).clamp(0, 1).expand(3, -1, -1),
                 m.normal * 0.5 + 0.5]
        for img in kinds:
            crops = []
            for _name, idx, off in _CLOSEUP_SPOTS:
                u, v = lm[idx] + off
                j = int(np.clip(round(u * n - size / 2), 0, n - size))
                i = int(np.clip(round((1 - v) * n - size / 2), 0, n - size))
                crops.append(img[:, i:i + size, j:j + size].permute(1, 2, 0).numpy())
                crops.append(np.ones((size, gap, 3), np.float32))
            rows.append(np.concatenate(crops[:-1], 1))
            rows.append(np.ones((gap, rows[-1].shape[1], 3), np.float32))
        rows.append(np.ones((2 * gap, rows[-1].shape[1], 3), np.float32))
    write_image_8bit(path, np.concatenate(rows[:-2], 0))
    return Path(path)


def write_doc_images(folder: str | Path, resolution: int = 1024, seeds=range(16),
                     closeup_seeds=None, template: Template | None = None) -> list[Path]:
    """The pictures of docs/procedural_skin.md: a 16-subject contact sheet and 1:1 close-ups.

    `closeup_seeds` defaults to four varied subjects among `seeds` (lightest,
    darkest, one with stubble, the oldest).
    """
    template = template or load_template()
    folder = Path(folder)
    subjects = {s: generate(s, resolution, template) for s in seeds}
    sheet = contact_sheet([v.maps for v in subjects.values()], folder / "procedural_contact_sheet.png",
                          tile=224, columns=2)
    if closeup_seeds is None:
        ps = {s: v.params for s, v in subjects.items()}
        pick = [min(ps, key=lambda s: ps[s].skin_tone), max(ps, key=lambda s: ps[s].skin_tone),
                next((s for s in ps if ps[s].has_stubble), None), max(ps, key=lambda s: ps[s].age)]
        closeup_seeds = list(dict.fromkeys(s for s in pick if s is not None))
    close = closeups([subjects[s].maps if s in subjects else generate(s, resolution, template).maps
                      for s in closeup_seeds], folder / "procedural_closeups.png", size=128, template=template)
    return [sheet, close]


# ============================================================================ CLI


def _cmd_make_dataset(args: argparse.Namespace) -> int:
    if args.procedural is None:
        raise SettingsError("make-dataset: only procedural datasets can be made so far. "
                            "Fix: pass --procedural N (the number of subjects).")
    if args.out is None:
        raise SettingsError("make-dataset: no output folder given. Fix: dora make-dataset --procedural N OUT.")
    if not 16 <= args.resolution <= 8192:
        raise SettingsError(f"--resolution {args.resolution}: must be from 16 to 8192. "
                            "Fix: pass e.g. --resolution 1024 (the default).")
    if args.procedural < 1:
        raise SettingsError(f"--procedural {args.procedural}: the number of subjects must be at least 1. "
                            "Fix: pass N >= 1.")
    if args.contact_sheet is not None and Path(args.contact_sheet).suffix.lower() not in (".png", ".jpg", ".jpeg"):
        raise SettingsError(f"--contact-sheet {args.contact_sheet}: the sheet is an image. "
                            "Fix: give a file name ending in .png or .jpg.")
    folders = write_dataset(args.out, args.procedural, resolution=args.resolution, seed=args.seed, force=args.force,
                            variant=args.variant)
    print(f"wrote {len(folders)} subjects at {args.resolution}x{args.resolution} to {args.out}")
    if args.contact_sheet is not None:
        from ..core.maps import read_maps

        k = min(16, len(folders))
        contact_sheet([read_maps(f) for f in folders[:k]], args.contact_sheet, columns=2 if k > 1 else 1)
        print(f"contact sheet of {k} subjects: {args.contact_sheet}")
    return 0


def add_commands(sub) -> None:
    """`dora make-dataset --procedural N OUT [--resolution R] [--seed S] [--force] [--contact-sheet PNG]
    [--variant demo|broad]`."""
    p = sub.add_parser("make-dataset", help="write a scan dataset folder (procedural subjects) for train-prior",
                       description="Write N procedural Light-Stage-like subjects as scan folders "
                                   "(diffuse_albedo.png, specular_albedo.png, normal.png, roughness.png, params.json).")
    p.add_argument("out", nargs="?", type=Path, metavar="OUT", help="output folder (new or empty)")
    p.add_argument("--procedural", type=int, metavar="N", help="number of procedural subjects to generate")
    p.add_argument("--resolution", type=int, default=1024, metavar="R", help="map size in texels (default 1024)")
    p.add_argument("--seed", type=int, default=0, metavar="S", help="seed of the first subject (default 0)")
    p.add_argument("--force", action="store_true", help="overwrite subjects in a non-empty OUT")
    p.add_argument("--contact-sheet", type=Path, metavar="PNG", help="also write a contact sheet of the first 16")
    p.add_argument("--variant", choices=VARIANTS, default="demo",
                   help="demo: the shipped prior's distribution (default); broad: wider specular level and "
                        "contrast, normal detail amplitude and scale, all tones, hair, blemishes, makeup")
    p.set_defaults(func=_cmd_make_dataset)
