"""`dora cameras import|frames|calibrate`, `dora register` and `dora capture`: the command-line front of
core/registration."""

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
    print(f"next: `dora cameras calibrate {args.out}` (from the face), or calibrate the frames with COLMAP or "
          f"Metashape, then `dora cameras import MODEL {args.out} --images {args.out / 'image'}`")
    return 0


def _cmd_calibrate(args: argparse.Namespace) -> int:
    from .. import api
    from .calibrate import CalibrateConfig

    with _StageBars() as bars:
        rep = api.cameras(CalibrateConfig(capture=args.capture, landmarks=args.landmarks, focal=args.focal,
                                          method=args.method, camera_model=args.camera_model, force=args.force,
                                          ict_dir=args.ict_dir, sfm_threads=args.threads),
                          bars.progress, log=bars.write).report
    t = rep["timings"]
    how = "by SfM" if rep["method"] == "sfm" else f"from the face landmarks ({rep['sfm']})"
    print(f"wrote {args.capture / 'transforms.json'}: {rep['frames_posed']}/{rep['frames']} frames posed {how}, "
          f"focal {rep['focal_px']:.1f} px{' (given)' if rep['focal_fixed'] else ''}, reprojection error median "
          f"{rep['residual_px']['median']:.2f} px (p90 {rep['residual_px']['p90']:.2f})")
    print("timings: " + ", ".join(f"{k[:-2].replace('_', ' ')} {v:.1f} s" for k, v in t.items() if v or k == "total_s"))
    if rep["method"] == "sfm":
        print(f"next: `dora register {args.capture}` (SfM has no scale: it is fixed from the face, or pass --ipd MM)")
    else:
        print(f"next: `dora register {args.capture} --keep-scale` (the cameras are in the template's centimetres)")
    return 0


def _cmd_capture(args: argparse.Namespace) -> int:
    from .. import api
    from .pipeline import CaptureConfig

    cfg = CaptureConfig(video=args.video, out=args.out, count=args.count, force=args.force, flash=args.flash,
                        focal=args.focal, ipd_mm=args.ipd, ict_dir=args.ict_dir)
    with _StageBars() as bars:
        rep = api.capture(cfg, bars.progress, log=bars.write).report
    t = rep["timings"]
    how = "by SfM" if rep["cameras"] == "sfm" else "from the face landmarks"
    print(f"wrote {args.out}: {rep['frames_kept']} frames of {rep['video_frames']}, {rep['frames_posed']} posed {how} "
          f"(focal {rep['focal_px']:.1f} px, reprojection error median {rep['calibration_residual_px']:.2f} px; "
          f"{rep['sfm']}), {rep['frames_registered']} used for the mesh, scale {rep['scale']}; flash {rep['flash']}")
    print(f"timings: frames {t['frames_s']:.1f} s, cameras {t['cameras_s']:.1f} s, register {t['register_s']:.1f} s, "
          f"total {t['total_s']:.1f} s")
    print(f"next: dora reconstruct {args.out} --out MAPS")
    return 0


class _StageBars:
    """One tqdm bar per stage (a stage without a count shows as a line)."""

    def __init__(self):
        self.stage, self.bar = None, None

    def update(self, stage: str, i: int, n: int) -> None:
        from tqdm import tqdm

        if stage != self.stage:
            self.close()
            self.stage = stage
            if not n:
                tqdm.write(f"{stage} ...")
        if n and self.bar is None:
            self.bar = tqdm(total=n, desc=stage, dynamic_ncols=True, leave=False)
        if self.bar is not None:
            if self.bar.total != n and n:
                self.bar.reset(total=n)
            self.bar.n = i
            self.bar.refresh()

    def progress(self, p) -> None:
        """A job's progress (core.api's contract: a core.results.Progress) as the bars."""
        self.update(p.stage, p.step, p.total)

    def write(self, msg: str) -> None:
        from tqdm import tqdm

        tqdm.write(msg)

    def close(self) -> None:
        if self.bar is not None:
            self.bar.close()
            self.bar = None

    def __enter__(self):
        return self

    def __exit__(self, *a):
        self.close()


def _cmd_register(args: argparse.Namespace) -> int:
    from .. import api
    from .register import RegisterConfig, check_capture_frames

    check_capture_frames(args.capture)
    cfg = RegisterConfig(capture=args.capture, landmarks=args.landmarks, ipd_mm=args.ipd, keep_scale=args.keep_scale,
                         masks=not args.no_masks, refine=not args.no_refine, identity_weight=args.identity_weight,
                         ict_dir=args.ict_dir)
    with _StageBars() as bars:
        rep = api.register(cfg, bars.progress, log=bars.write).report
    t = rep["timings"]
    print(f"registered {args.capture / 'mesh.obj'}: {rep['frames'] - len(rep['frames_without_face'])}/{rep['frames']} "
          f"frames with a face, {rep['frames_used']} used (face within 45 deg), {rep['observations_used']} landmark "
          "observations, reprojection error median "
          f"{rep['residual_px']['median']:.2f} px (p90 {rep['residual_px']['p90']:.2f}); scale x{rep['scale_applied']:.4g} "
          f"{rep['scale_source']}; eye distance {rep['eye_distance_mm']:.1f} mm")
    if rep["refine"] is not None:
        o = rep["refine"]["outline_px"]
        photo = " and photo-consistency" if rep["refine"]["settings"]["photo"] else ""
        print(f"refined against the frames' outlines{photo}: outline error median {o['before_median']:.2f} -> "
              f"{o['after_median']:.2f} px (p90 {o['before_p90']:.2f} -> {o['after_p90']:.2f})"
              + (f", largest offset {rep['refine']['max_offset_mm']:.1f} mm" if rep["refine"]["settings"]["offsets"]
                 else ""))
    print(f"timings: landmarks {t['landmarks_s']:.1f} s, fit {t['fit_s']:.1f} s, refine {t.get('refine_s', 0):.1f} s, "
          f"masks {t['masks_s']:.1f} s, total {t['total_s']:.1f} s")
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
    r.add_argument("--no-refine", action="store_true", help="keep the identity fit: no refinement against the "
                                                           "frames' outlines and photo-consistency")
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
    k = csub.add_parser("calibrate", help="cameras for the frames: SfM (pycolmap), or from the face landmarks",
                        description="Pose the frames in CAPTURE/image/ with one shared pinhole camera (principal "
                                    "point at the image centre). SfM (pycolmap: SIFT, matching, incremental mapping) "
                                    "when it registers at least half the frames; otherwise from the face landmarks "
                                    "(MediaPipe, a robust bundle adjustment of poses, focal length and the face's "
                                    "identity, in the template's centimetres). Writes CAPTURE/transforms.json and "
                                    "calibration.json; frames left out are named.")
    k.add_argument("capture", type=Path, help="capture folder with the frames in image/")
    k.add_argument("--landmarks", type=Path, default=None, help="landmarks.json from another run or detector")
    k.add_argument("--focal", type=float, default=None, metavar="PX",
                   help="the focal length in pixels, when known (EXIF, a calibration): kept fixed by the landmark "
                        "path (SfM fits its own, which measured closer)")
    k.add_argument("--method", choices=("auto", "landmarks", "sfm"), default="auto",
                   help="sfm: structure from motion (pycolmap; needs texture around the face); landmarks: from the "
                        "face; auto (default): SfM, and the landmarks when SfM registers under half the frames")
    k.add_argument("--camera-model", choices=("SIMPLE_PINHOLE", "SIMPLE_RADIAL"), default="SIMPLE_PINHOLE",
                   help="SfM's shared camera: SIMPLE_PINHOLE (default; frames already undistorted, as phone video "
                        "is) or SIMPLE_RADIAL (fits k1, then undistorts the frames; the originals go to "
                        "image_distorted/)")
    k.add_argument("--force", action="store_true", help="replace a transforms.json written by another tool")
    k.add_argument("--threads", type=int, default=-1,
                   help="SfM's feature extraction threads (default -1: all cores; 1: a run repeats to the bit, "
                        "matching and mapping always run on one)")
    k.add_argument("--ict-dir", type=Path, default=None, help="ICT template folder (default: $DORA_ICT_DIR)")
    k.set_defaults(func=_cmd_calibrate)

    c = sub.add_parser("capture", help="a phone video to a capture folder: frames, cameras, mesh, masks",
                       description="From a phone video to a capture folder in one go: keep N sharp frames, pose "
                                   "them (SfM with pycolmap when it registers half of them, else from the face "
                                   "landmarks), register the ICT template (mesh.obj, mask/), "
                                   "write lighting.json (the flash estimated by `dora reconstruct` unless --flash). "
                                   "Built in a staging folder; OUT appears only when every stage passed.")
    c.add_argument("video", type=Path)
    c.add_argument("out", type=Path, help="capture folder to create")
    c.add_argument("--count", type=int, default=24, help="frames to keep (default 24)")
    c.add_argument("--flash", type=float, default=None, help="known flash intensity (lighting.json's "
                                                            "flash_intensity); default: estimated from the frames")
    c.add_argument("--focal", type=float, default=None, metavar="PX", help="the focal length in pixels, when known")
    c.add_argument("--ipd", type=float, default=None, metavar="MM",
                   help="measured inter-pupillary distance in mm: sets the metric scale")
    c.add_argument("--force", action="store_true", help="replace a non-empty OUT (its files are deleted)")
    c.add_argument("--ict-dir", type=Path, default=None, help="ICT template folder (default: $DORA_ICT_DIR)")
    c.set_defaults(func=_cmd_capture)
