"""`dora cameras import|frames` and `dora register`: the command-line front of core/registration."""

from __future__ import annotations

import argparse
import time
from pathlib import Path


def _cmd_import(args: argparse.Namespace) -> int:
    from .importers import import_cameras, write_capture_cameras

    t0 = time.perf_counter()
    res = import_cameras(args.src, args.images, drop_invalid=args.drop_invalid)
    write_capture_cameras(res, args.out, scale=args.scale)
    print(f"wrote {args.out / 'transforms.json'}: {len(res.cameras)} frames from {res.format} ({res.source})"
          f"{f', {len(res.dropped)} dropped' if res.dropped else ''} in {time.perf_counter() - t0:.1f} s")
    for d in res.dropped:
        print(f"  dropped {d}")
    return 0


def add_commands(sub) -> None:
    p = sub.add_parser("cameras", help="make a capture folder's frames and transforms.json",
                       description="Cameras for a capture folder: import them from other tools, or extract frames "
                                   "from a video.")
    csub = p.add_subparsers(dest="cameras_command", required=True, metavar="ACTION")
    q = csub.add_parser("import", help="import cameras from COLMAP, Metashape XML or nerfstudio/instant-ngp",
                        description="Import cameras into a capture folder (frames copied to OUT/image/, "
                                    "OUT/transforms.json). SRC: a COLMAP model folder (text or binary, e.g. "
                                    "sparse/0), a Metashape camera .xml, or a nerfstudio/instant-ngp transforms.json.")
    q.add_argument("src", type=Path)
    q.add_argument("out", type=Path, help="capture folder to write")
    q.add_argument("--images", type=Path, default=None, help="folder holding the (undistorted) frames")
    q.add_argument("--scale", type=float, default=1.0,
                   help="multiply camera positions (e.g. 100 for a model in metres; `dora register` can also "
                        "fix the scale from the face)")
    q.add_argument("--drop-invalid", action="store_true", help="leave out frames with NaN/invalid poses")
    q.set_defaults(func=_cmd_import)
