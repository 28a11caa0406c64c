"""Headless batch: capture folder -> maps -> a .blend with the relightable face -> a preview render.

    blender -b --python batch.py -- --capture DIR --out DIR [--hdri FILE|NAME] [--render preview.png] [options]
    python batch.py --capture DIR --out DIR ...          (the same with the bpy module)

Steps: import the capture (face mesh + cameras), reconstruct with the core
(core.api.reconstruct on a worker thread; this main thread drains its progress
queue, as the add-on does headless), build the Principled BSDF material, set up
the HDRI world, save the .blend, render the preview (Cycles, CPU) and, with
--turntable, a sheet of four HDRI rotations. With --maps DIR the reconstruction
is skipped and the material is built from existing maps.

Exit codes: 0 done; 2 bad input (one line on stderr: "dora batch: <reason>");
130 cancelled (Ctrl-C); 1 an internal error (with its traceback).
"""

from __future__ import annotations

import argparse
import importlib.util
import math
import sys
import time
import traceback
from pathlib import Path

ROOT = Path(__file__).resolve().parent


def _package():
    """This checkout/extension as a package (relative imports inside it need one)."""
    if __package__:
        return sys.modules[__package__]
    for name in ("dora_face", "dora_face_batch"):
        mod = sys.modules.get(name)
        if mod is not None and Path(mod.__file__).resolve().parent == ROOT:
            return mod
        if name == "dora_face":
            try:
                spec = importlib.util.find_spec(name)
            except (ImportError, ValueError):
                spec = None
            if spec is not None and spec.origin and Path(spec.origin).resolve().parent == ROOT:
                return importlib.import_module(name)
            if spec is not None:  # another dora_face is installed: load ours under a private name
                continue
        spec = importlib.util.spec_from_file_location(name, ROOT / "__init__.py", submodule_search_locations=[str(ROOT)])
        mod = importlib.util.module_from_spec(spec)
        sys.modules[name] = mod
        spec.loader.exec_module(mod)
        return mod
    raise ImportError("cannot import the DoRA package")


BATCH_OWN = ("capture", "out", "force", "blend")  # fields the batch sets itself (see build_parser)


def _settings():
    return importlib.import_module(_package().__name__ + ".core.settings")


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(prog="batch.py", description=__doc__.splitlines()[0])
    p.add_argument("--capture", required=True, type=Path, help="capture folder (docs/capture_format.md)")
    p.add_argument("--out", required=True, type=Path, help="output folder for the maps, the .blend and renders")
    p.add_argument("--maps", type=Path, help="skip the reconstruction: build the material from these maps")
    p.add_argument("--blend", type=Path, help="the .blend to save (default: OUT/face.blend)")
    p.add_argument("--hdri", default="forest", help="an HDRI file, or a Blender studio HDRI name (default forest)")
    p.add_argument("--hdri-strength", type=float, default=1.0)
    p.add_argument("--hdri-rotation", type=float, default=0.0, help="degrees about the capture's up axis")
    p.add_argument("--render", type=Path, help="write a Cycles preview PNG of frame --frame")
    p.add_argument("--turntable", type=Path, help="write a 2x2 sheet under four HDRI rotations")
    p.add_argument("--frame", type=int, default=0, help="the capture frame whose camera renders the preview")
    p.add_argument("--samples", type=int, default=32, help="Cycles samples, denoised (default 32, as the add-on's "
                   "previews: dora_addon/builders/renders.py)")
    p.add_argument("--percentage", type=int, default=50, help="render size in percent of the frame size")
    p.add_argument("--force", action="store_true", help="replace the results in a non-empty --out")
    # The reconstruction options, generated from core/settings.py's ReconstructConfig (as `dora reconstruct`).
    # capture/out/force are the batch's own options above; --blend names the .blend here, so the overlap
    # blending keeps its default.
    g = p.add_argument_group("reconstruction (as `dora reconstruct`)")
    _settings().add_config_arguments(g, exclude=BATCH_OWN)
    return p


def script_args(argv: list[str]) -> list[str]:
    """The script's own arguments: after "--" under Blender (`blender -b --python batch.py -- ...`)."""
    if "--" in argv:
        return argv[argv.index("--") + 1:]
    return argv[1:]


def _say(msg: str) -> None:
    print(f"dora batch: {msg}", flush=True)


def run(args: argparse.Namespace) -> dict:
    """The batch work; raises DoraError on bad input. Returns what it wrote."""
    pkg = _package()
    import bpy

    core_api = importlib.import_module(pkg.__name__ + ".core.api")
    capture_mod = importlib.import_module(pkg.__name__ + ".core.capture")
    errors = importlib.import_module(pkg.__name__ + ".core.errors")
    jobs = importlib.import_module(pkg.__name__ + ".dora_addon.jobs")
    b = pkg.__name__ + ".dora_addon.builders."
    cameras, importer, materials, renders, worlds = (importlib.import_module(b + m) for m in
                                                     ("cameras", "importer", "materials", "renders", "worlds"))

    out = args.out.resolve()
    blend = (args.blend or out / "face.blend").resolve()
    if blend.exists() and not args.force:
        raise errors.SettingsError(f"{blend} exists; pass --force to replace it, or choose another --blend.")
    hdri = Path(args.hdri)
    if not hdri.suffix:  # a studio HDRI name
        hdri = worlds.studio_hdri(args.hdri)
    elif not hdri.is_file():
        raise errors.SettingsError(f"{hdri}: HDRI file not found. Fix: pass an .exr/.hdr file or a studio name "
                                   "(forest, city, courtyard, interior, night, studio, sunrise, sunset).")

    t0 = time.perf_counter()
    capture = capture_mod.load_capture(args.capture, require_ict=args.method == "dps",
                                       ict_dir=args.ict_dir)
    if not 0 <= args.frame < len(capture.frames):
        raise errors.SettingsError(f"--frame {args.frame}: the capture has {len(capture.frames)} frames.")
    bpy.ops.wm.read_factory_settings(use_empty=True)
    imported = importer.import_capture(bpy.context, capture)
    _say(f"imported {imported.face.name} and {len(imported.cameras)} cameras")

    if args.maps is not None:
        maps_dir = args.maps.resolve()
        importlib.import_module(pkg.__name__ + ".core.outdir").recover(maps_dir)  # never a half-published folder
        lighting = {}
    else:
        settings = _settings()
        cfg = settings.config_from_args(args, settings.cli_fields(exclude=BATCH_OWN), capture=args.capture, out=out,
                                        force=args.force)
        last = [0.0]

        def show(job, p):
            now = time.perf_counter()
            if p.stage == "done":  # main() says "done in" once, for the whole batch
                _say(f"maps reconstructed ({p.elapsed:.0f} s)")
            elif p.stage != "sample" or now - last[0] > 2.0 or p.step == p.total:
                last[0] = now
                eta = f", ETA {p.eta:.0f} s" if getattr(p, "eta", None) else ""
                if p.total:
                    _say(f"{p.stage} {p.step}/{p.total}{eta}: {p.message}")
                else:
                    _say(p.message or p.stage)

        def work(progress, cancel):
            return core_api.reconstruct(cfg, progress=progress, cancel=cancel)

        job = jobs.start(jobs.Job("Reconstruct", work, on_progress=show), interactive=False)
        try:
            state = job.wait()
        except KeyboardInterrupt:
            job.cancel()
            state = job.wait(timeout=120)
        if state == "cancelled":
            raise errors.Cancelled(job.message)
        if state == "failed":
            if job.traceback:
                raise RuntimeError(f"{job.message}\n{job.traceback}")
            raise errors.DoraError(job.message)
        maps_dir = job.result.out_dir
        lighting = job.result.lighting or {}

    rough = float(lighting.get("roughness", _settings().DEFAULT_ROUGHNESS))
    mat = materials.build_material(imported.face, maps_dir, roughness=rough)
    worlds.setup_world(bpy.context.scene, hdri, args.hdri_strength, math.radians(args.hdri_rotation), up=imported.up)
    cam = imported.cameras[args.frame]
    cameras.use_camera(bpy.context.scene, cam, args.percentage)
    renders.apply_preview_settings(bpy.context.scene, args.samples)  # the .blend renders as the previews do
    written = {"maps": str(maps_dir), "material": mat.name}
    blend.parent.mkdir(parents=True, exist_ok=True)
    bpy.context.preferences.filepaths.save_version = 0  # no .blend1 next to the result
    # Blender writes "<file>@" and renames it, so an interrupted save leaves the old file intact.
    bpy.ops.wm.save_as_mainfile(filepath=str(blend), check_existing=False, relative_remap=True)
    if worlds.keep_hdri_paths_absolute():  # the maps stay relative to the .blend, the HDRI does not
        bpy.ops.wm.save_mainfile(check_existing=False)
    written["blend"] = str(blend)
    _say(f"saved {blend}")
    if args.render is not None:
        renders.render_still(bpy.context.scene, cam, args.render.resolve(), percentage=args.percentage,
                           samples=args.samples)
        written["render"] = str(args.render.resolve())
        _say(f"rendered {args.render}")
    if args.turntable is not None:
        renders.render_turntable(bpy.context.scene, cam, args.turntable.resolve(), percentage=args.percentage,
                               samples=args.samples)
        written["turntable"] = str(args.turntable.resolve())
        _say(f"rendered {args.turntable}")
    written["seconds"] = round(time.perf_counter() - t0, 1)
    return written


def main(argv: list[str] | None = None) -> int:
    args = build_parser().parse_args(script_args(sys.argv if argv is None else argv))
    pkg = _package()
    errors = importlib.import_module(pkg.__name__ + ".core.errors")
    try:
        written = run(args)
    except errors.Cancelled as e:
        print(f"dora batch: cancelled{': ' + str(e) if str(e) else ''}", file=sys.stderr, flush=True)
        return 130
    except KeyboardInterrupt:
        print("dora batch: cancelled by Ctrl-C", file=sys.stderr, flush=True)
        return 130
    except errors.DoraError as e:
        print(f"dora batch: {' '.join(str(e).split())}", file=sys.stderr, flush=True)
        return 2
    except Exception:
        traceback.print_exc()
        return 1
    _say(f"done in {written['seconds']} s: " + ", ".join(f"{k}={v}" for k, v in written.items() if k != "seconds"))
    return 0


if __name__ == "__main__":
    code = main()
    sys.stdout.flush()
    sys.stderr.flush()
    sys.exit(code)
