"""`dora cameras import|frames` and `dora register`: the command-line front of core/registration."""

from __future__ import annotations

import argparse
import time
from pathlib import Path

from .fit import FitSettings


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


def _cmd_frames(args: argparse.Namespace) -> int:
    from .video import extract_frames

    t0 = time.perf_counter()
    ch = extract_frames(args.video, args.out, args.count, blur_ratio=args.blur_ratio)
    print(f"wrote {len(ch.kept)} frames to {args.out / 'image'} from {ch.n_frames} video frames "
          f"({ch.blurred} blurred, {ch.duplicates} duplicates skipped"
          f"{f', {len(ch.dropped_segments)} segments without a usable frame' if ch.dropped_segments else ''}) "
          f"in {time.perf_counter() - t0:.1f} s")
    print("next: calibrate the frames (COLMAP or Metashape), then `dora cameras import MODEL " f"{args.out} --images "
          f"{args.out / 'image'}`")
    return 0


def _cmd_register(args: argparse.Namespace) -> int:
    from .register import RegisterConfig, check_capture_frames, register

    check_capture_frames(args.capture)
    cfg = RegisterConfig(capture=args.capture, landmarks=args.landmarks, ipd_mm=args.ipd, keep_scale=args.keep_scale,
                         masks=not args.no_masks, identity_weight=args.identity_weight, ict_dir=args.ict_dir)
    rep = register(cfg)
    t = rep["timings"]
    print(f"registered {args.capture / 'mesh.obj'}: {rep['frames'] - len(rep['frames_without_face'])}/{rep['frames']} "
          f"frames with a face, {rep['frames_used']} used (face within 45 deg), {rep['observations_used']} landmark "
          "observations, reprojection error median "
          f"{rep['residual_px']['median']:.2f} px (p90 {rep['residual_px']['p90']:.2f}); scale x{rep['scale_applied']:.4g} "
          f"{rep['scale_source']}; eye distance {rep['eye_distance_mm']:.1f} mm")
    print(f"timings: landmarks {t['landmarks_s']:.1f} s, fit {t['fit_s']:.1f} s, masks {t['masks_s']:.1f} s, "
          f"total {t['total_s']:.1f} s")
    return 0


def add_commands(sub) -> None:
    r = sub.add_parser("register", help="fit the ICT face template to a capture's frames (mesh.obj, mask/)",
                       description="Fit the ICT template to the frames given the cameras: MediaPipe landmarks, a "
                                   "robust multi-view identity fit, metric scale; writes mesh.obj (ICT topology "
                                   "and UVs), mask/, landmarks.json and registration.json into CAPTURE.")
    r.add_argument("capture", type=Path, help="capture folder with transforms.json and image/")
    r.add_argument("--landmarks", type=Path, default=None,
                   help="landmarks.json from another run or detector (default: detect with MediaPipe)")
    r.add_argument("--ipd", type=float, default=None, metavar="MM",
                   help="measured inter-pupillary distance in mm: sets the metric scale")
    r.add_argument("--keep-scale", action="store_true", help="the cameras are metric (cm): fit no scale")
    r.add_argument("--no-masks", action="store_true", help="write no mask/ (the reconstruction then uses every "
                                                          "pixel the mesh covers)")
    r.add_argument("--identity-weight", type=float, default=FitSettings.identity_weight,
                   help="regularisation of the identity coefficients (1: their Gaussian prior)")
    r.add_argument("--ict-dir", type=Path, default=None, help="ICT template folder (default: $DORA_ICT_DIR)")
    r.set_defaults(func=_cmd_register)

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
    v = csub.add_parser("frames", help="keep N sharp, distinct frames of a video",
                        description="Decode a video and write OUT/image/00000.png ...: N sharp frames spread over the "
                                    "sweep, blurred and duplicate frames dropped (needs PyAV, the capture extra).")
    v.add_argument("video", type=Path)
    v.add_argument("out", type=Path, help="capture folder to write the frames into")
    v.add_argument("--count", type=int, default=24, help="frames to keep (default 24)")
    v.add_argument("--blur-ratio", type=float, default=0.5,
                   help="frames sharper than this fraction of the video's median sharpness count as sharp")
    v.set_defaults(func=_cmd_frames)
