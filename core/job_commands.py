"""`dora synth` and `dora import-prior`: the command line over core.api's jobs (the one job contract). Apart from
the engines (core/synth.py, core/prior/import_prior.py), which core.api imports: a front end sits above it."""

from __future__ import annotations

import argparse
import time
from pathlib import Path

from . import api


def _cmd_synth(args: argparse.Namespace) -> int:
    from .synth import SynthConfig

    cfg = SynthConfig(seed=args.seed, views=args.views, width=args.width, height=args.height,
                      map_resolution=args.map_resolution, noise=args.noise,
                      write_lighting=not args.no_lighting, backdrop=args.backdrop, torso=args.torso)
    t0 = time.perf_counter()
    out = api.synth(api.SynthJobConfig(args.out, cfg, force=args.force)).out
    scene = " + backdrop" * cfg.backdrop + " + torso" * cfg.torso
    print(f"wrote {out} ({cfg.views} views {cfg.width}x{cfg.height}{scene}, {cfg.map_resolution}^2 maps) "
          f"in {time.perf_counter() - t0:.1f} s")
    return 0


def _cmd_import(args: argparse.Namespace) -> int:
    from .prior.checkpoint import read_metadata

    def progress(p: api.Progress) -> None:
        print(f"[{p.fraction * 100:3.0f} %] {p.message}", flush=True)

    out = api.import_prior(api.ImportPriorConfig(args.src, args.out, map_resolution=args.map_resolution,
                                                 window=args.window, normal_flip_y=args.normal_flip_y), progress).path
    info = read_metadata(out)
    c = info["config"]
    m = c.model
    print(f"wrote {out} ({out.stat().st_size / 1e6:.1f} MB): k-diffusion {m['type']}, channels {m['channels']}, "
          f"depths {m['depths']}, condition {c.cond} (L={c.pe_octaves}), maps {c.map_resolution}^2, window "
          f"{c.window}^2, {info['training'].get('parameters', 0):,} parameters")
    print(f"licence: {c.licence}")
    return 0


def add_commands(sub) -> None:
    _add_synth(sub)
    _add_import_prior(sub)


def _add_synth(sub) -> None:
    p = sub.add_parser("synth", help="write a synthetic capture with ground-truth maps",
                       description="Write a synthetic capture folder (docs/capture_format.md) with gt/ maps.")
    p.add_argument("out", type=Path, help="output capture folder")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--views", type=int, default=30)
    p.add_argument("--width", type=int, default=960)
    p.add_argument("--height", type=int, default=720)
    p.add_argument("--map-resolution", type=int, default=1024)
    p.add_argument("--noise", type=float, default=0.01, help="sensor noise std (linear, at full signal)")
    p.add_argument("--no-lighting", action="store_true", help="omit flash_intensity and sh from lighting.json")
    p.add_argument("--backdrop", action="store_true",
                   help="a textured wall around the scene (flash-lit), so SfM finds features; face pixels and masks "
                        "are unchanged")
    p.add_argument("--torso", action="store_true", help="a textured torso under the neck")
    p.add_argument("--force", action="store_true", help="overwrite a non-empty output folder")
    p.set_defaults(func=_cmd_synth)


def _add_import_prior(sub) -> None:
    p = sub.add_parser("import-prior", help="convert a downloaded WildCap prior (config.json + ckpt.pth) once",
                       description="Convert WildCap's published k-diffusion image_v1 prior into a self-describing "
                                   "safetensors checkpoint for --prior (docs/prior.md, 'Imported priors'). "
                                   "ckpt.pth is read with weights_only=True: nothing in it is executed.")
    p.add_argument("src", type=Path, help="the downloaded folder with config.json and ckpt.pth")
    p.add_argument("--out", type=Path, required=True, help="the checkpoint to write (.safetensors)")
    p.add_argument("--map-resolution", type=int, default=1024,
                   help="map resolution N the prior is for (WildCap: 4096 // uv_ds, uv_ds = 4: 1024)")
    p.add_argument("--window", type=int, default=None,
                   help="its native sampling window (default 3/4 of N: WildCap's 768^2 crop at 1K)")
    p.add_argument("--normal-flip-y", action="store_true",
                   help="the prior's tangent-space normal y points along -v (DirectX); default +v (OpenGL)")
    p.set_defaults(func=_cmd_import)
