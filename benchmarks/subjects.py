"""The benchmark's subjects: capture folders (docs/capture_format.md) whose skin comes from benchmarks/ood_skin.py.

Geometry, cameras, lighting, masks and writing are core/synth.py's (a random
ICT identity, a handheld phone sweep, the co-located flash plus a dim SH
ambient); only the texture source differs, and the noise is Gaussian of std
`noise` on the code values before 8-bit quantization (the issue's setup:
20 fitting views + held-out ones, 640x480, sigma 0.01, lighting.json complete).
transforms.json's "dora_synthetic" block records the noise, so
core.evaluate.known_noise_sigma knows it.

renderer="cycles": the same subject is then re-rendered by Blender Cycles
(the bpy module, in a child process) with the true maps on the add-on's
material, the flash as the add-on's point light, and an HDRI world (one of
Blender's studio lights, dimmed) instead of the SH ambient; lighting.json
keeps the flash and omits `sh`, so the reconstruction must estimate the
ambient, which the contract's SH can only approximate.

Seeds: BENCH_SEEDS are the fixed benchmark subjects, never to be tuned on;
DEV_SEEDS are for tuning.

Round 2 (issue 30): the subjects of the other skin families (benchmarks/families.py: biophysical, measured)
are made by families.make_family_capture, and every subject keeps its noise-free frames in gt/clean/ (the
model's frames re-rendered from the truth without noise; the Cycles frames before the noise was added), the
reference of the held-out PSNR against noise-free frames. The "bio-sss" subject is a biophysical one
re-rendered by Cycles with subsurface scattering (SSS_CYCLES).
"""

from __future__ import annotations

import json
import os
import shutil
import subprocess
import sys
import tempfile
from pathlib import Path

import numpy as np

from ..core.errors import SettingsError
from ..core.fileio import read_json, write_json

# name -> (seed, tone, normal detail in deg, renderer)
BENCH_SUBJECTS = {
    "ood-light": (9101, 0.06, 1.2, "model"),
    "ood-medium": (9102, 0.50, 3.5, "model"),
    "ood-dark": (9103, 0.95, 0.7, "model"),
    "ood-cycles": (9104, 0.30, 2.0, "cycles"),
}
BENCH_SEEDS = tuple(v[0] for v in BENCH_SUBJECTS.values())
DEV_SEEDS = tuple(range(500, 510))  # tone and detail drawn from the seed

CYCLES_WORLD = {"hdri": "interior", "strength": 0.12, "rotation": 1.1, "samples": 64}
# Skin's mean free paths, about 1 / 0.4 / 0.2 mm in red / green / blue (the order of Jensen et al. 2001's
# measured skin, "A practical model for subsurface light transport"), in the capture's cm.
SSS_CYCLES = {"weight": 1.0, "radius": [1.0, 0.4, 0.2], "scale": 0.1}


def make_ood_capture(out: str | Path, seed: int, tone: float | None = None, normal_deg: float | None = None,
                     views: int = 24, width: int = 640, height: int = 480, map_resolution: int = 1024,
                     noise: float = 0.01, renderer: str = "model", force: bool = False, template=None,
                     cycles_samples: int | None = None) -> Path:
    """Write an OOD subject's capture folder (with gt/ maps and gt/ood_params.json); returns its path."""
    from dataclasses import asdict

    from ..core.synth import SynthConfig, make_synthetic_capture
    from .ood_skin import ood_subject, sample_params

    if renderer not in ("model", "cycles"):
        raise SettingsError(f"make_ood_capture: renderer must be 'model' or 'cycles' (got {renderer!r}).")
    if seed in BENCH_SEEDS and seed in DEV_SEEDS:  # pragma: no cover - a guard on the tables above
        raise AssertionError("a seed is both a benchmark and a dev seed")
    params = sample_params(seed, tone, normal_deg)
    out = Path(out)
    cfg = SynthConfig(seed=seed, views=views, width=width, height=height, map_resolution=map_resolution,
                      noise=noise, noise_model="gaussian")
    texture = lambda tpl, n, s: ood_subject(s, n, tpl, params=params)[0]
    meta = {"texture": "benchmarks/ood_skin.py", "renderer": renderer}
    make_synthetic_capture(out, cfg, template=template, force=force, texture=texture, extra=meta)
    write_json(out / "gt" / "ood_params.json", asdict(params))
    if renderer == "cycles":
        rerender_with_cycles(out, noise, seed, samples=cycles_samples or CYCLES_WORLD["samples"])
    else:
        from .families import write_clean_frames

        write_clean_frames(out)
    return out


def rerender_with_cycles(capture: Path, noise: float, seed: int, samples: int = 64,
                         subsurface: dict | None = None) -> None:
    """Replace the frames of a written synthetic capture by Cycles renders (HDRI ambient; with `subsurface`,
    translucent skin: cycles_render.py) and drop `sh` from lighting.json; gt/clean/ gets the renders before
    the noise. A `.incomplete` marker stays in the folder until the end (ensure_subject redoes such a
    folder)."""
    from ..core.fileio import linear_to_srgb, read_exr, write_image_8bit, write_png

    capture = Path(capture)
    marker = capture / ".incomplete"
    marker.write_text("Cycles re-render in progress\n")
    tj = read_json(capture / "transforms.json")
    with tempfile.TemporaryDirectory(prefix="dora_cycles_") as tmp:
        tmp = Path(tmp)
        for sub in ("exr", "user", "tmp"):
            (tmp / sub).mkdir()
        args = {"capture": str(capture), "maps": str(capture / "gt"), "out": str(tmp / "exr"), "samples": samples,
                **{k: CYCLES_WORLD[k] for k in ("hdri", "strength", "rotation")}, "subsurface": subsurface}
        env = dict(os.environ)
        env.update(BLENDER_USER_RESOURCES=str(tmp / "user"), TMPDIR=str(tmp / "tmp"))
        proc = subprocess.run([sys.executable, "-m", "dora_face.benchmarks.cycles_render", json.dumps(args)],
                              env=env, capture_output=True, text=True)
        if proc.returncode != 0:
            raise RuntimeError(f"the Cycles child failed (exit {proc.returncode}):\n{proc.stdout[-3000:]}\n"
                               f"{proc.stderr[-3000:]}")
        rng = np.random.default_rng([seed, 77])
        clean = capture / "gt" / "clean"
        shutil.rmtree(clean, ignore_errors=True)
        clean.mkdir()
        for fr in tj["frames"]:
            lin = read_exr(tmp / "exr" / (Path(fr["file_path"]).stem + ".exr"))[..., :3]
            code = linear_to_srgb(np.clip(lin, 0, 1))
            write_png(clean / (Path(fr["file_path"]).stem + ".png"), code, bits=16)
            code = np.clip(code + noise * rng.standard_normal(code.shape), 0, 1)
            write_image_8bit(capture / fr["file_path"], code)
    lt = read_json(capture / "lighting.json")
    write_json(capture / "gt" / "lighting.json", lt | {"ambient_truth": {"cycles_world": CYCLES_WORLD}})
    lt.pop("sh", None)
    write_json(capture / "lighting.json", lt)
    tj["dora_synthetic"]["cycles"] = CYCLES_WORLD | {"samples": samples, "max_bounces": 0,
                                                     "note": "Cycles' sampling noise adds to `noise`"} | \
        ({"subsurface": subsurface} if subsurface else {})
    write_json(capture / "transforms.json", tj)
    from ..core.synth import contact_sheet
    from ..core.capture import load_capture

    cap = load_capture(capture, require_ict=False)
    contact_sheet([cap.load_image(i) for i in range(len(cap))], capture / "contact_sheet.png")
    marker.unlink()


def demo_capture(out: Path, map_resolution: int = 1024, views: int = 24, force: bool = True) -> Path:
    """The in-distribution row: the subject `dora demo` makes (seed 0, 960x720, procedural skin)."""
    from ..core.synth import SynthConfig, make_synthetic_capture

    return make_synthetic_capture(out, SynthConfig(seed=0, views=views, width=960, height=720,
                                                   map_resolution=map_resolution), force=force)


def _family_names() -> tuple:
    from .families import SSS_SUBJECT, bench_subjects

    return tuple(k for k in bench_subjects() if k not in BENCH_SUBJECTS) + tuple(SSS_SUBJECT)


SUBJECT_NAMES = ("demo",) + tuple(BENCH_SUBJECTS)  # round 1: `dora bench fidelity`'s default set
FAMILY_SUBJECT_NAMES = _family_names()  # round 2's other families and the SSS subject
ALL_SUBJECT_NAMES = SUBJECT_NAMES + FAMILY_SUBJECT_NAMES


def make_sss_capture(out: Path, map_resolution: int, views: int, samples: int | None = None) -> Path:
    """The biophysical SSS subject: its model capture, then every frame re-rendered by Cycles with
    subsurface scattering (SSS_CYCLES) and the HDRI ambient."""
    from .families import SSS_SUBJECT, make_family_capture

    family, seed, ov = SSS_SUBJECT["bio-sss"]
    make_family_capture(out, family, seed, ov, views=views, map_resolution=map_resolution, force=True, clean=False)
    meta = read_json(out / "transforms.json")
    meta["dora_synthetic"]["renderer"] = "cycles"
    write_json(out / "transforms.json", meta)
    rerender_with_cycles(out, 0.01, seed, samples=samples or CYCLES_WORLD["samples"], subsurface=SSS_CYCLES)
    return out


def ensure_subject(name: str, work: Path, map_resolution: int, views: int) -> Path:
    """The subject's capture under work/, made once per (resolution, views) and reused. A model-rendered one
    cached before gt/clean existed gets its noise-free frames now (a Cycles one cannot: it has none)."""
    if name not in ALL_SUBJECT_NAMES:
        raise SettingsError(f"unknown subject {name!r}; choose from {', '.join(ALL_SUBJECT_NAMES)}.")
    d = Path(work) / "subjects" / f"{name}_{map_resolution}_{views}"
    if (d / "transforms.json").is_file() and not (d / ".incomplete").exists():
        cycles = name == "bio-sss" or BENCH_SUBJECTS.get(name, (0, 0, 0, "model"))[3] == "cycles"
        if not cycles and not (d / "gt" / "clean").is_dir():
            from .families import write_clean_frames

            write_clean_frames(d)
        return d
    if d.exists():
        shutil.rmtree(d)
    if name == "demo":
        from .families import write_clean_frames

        demo_capture(d, map_resolution, views)
        write_clean_frames(d)
        return d
    if name == "bio-sss":
        return make_sss_capture(d, map_resolution, views)
    if name in FAMILY_SUBJECT_NAMES:
        from .families import ensure_family_subject

        return ensure_family_subject(name, work, map_resolution, views)
    seed, tone, deg, renderer = BENCH_SUBJECTS[name]
    return make_ood_capture(d, seed, tone=tone, normal_deg=deg, views=views, map_resolution=map_resolution,
                            renderer=renderer, force=True)
