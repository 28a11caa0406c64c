"""2D face landmarks per frame, from MediaPipe Face Mesh (the optional `capture` extra).

`mediapipe==0.10.14` ships its detector and landmark models inside the wheel and runs offline on CPU;
later versions ship no models. Its legacy `solutions.face_mesh` API with `refine_landmarks=True` gives
478 landmarks (468 of the face mesh + 10 iris points) in normalised image coordinates, x / w and y / h
with (0, 0) the top-left image corner, i.e. our pixel convention (pixel centres at +0.5) after scaling.

A capture's landmarks are cached in `<capture>/landmarks.json`:
    {"detector": "mediapipe-0.10.14-face_mesh", "frames": {"image/00000.png": [[x, y], ... 478] or null}}
with pixel coordinates; null marks a frame without a face.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

from ..errors import DoraError, SettingsError
from ..fileio import read_json, write_json

N_LANDMARKS = 478
DETECTOR_ID = "mediapipe-0.10.14-face_mesh"
INSTALL_HELP = ("face landmarks need MediaPipe 0.10.14 (it ships its models; later versions do not): "
                "pip install 'dora-face[capture]' (or pip install mediapipe==0.10.14 on Python 3.11), "
                "or pass --landmarks FILE with landmarks from another detector.")


def _face_mesh():
    try:
        import mediapipe as mp
    except ModuleNotFoundError:
        raise SettingsError(INSTALL_HELP) from None
    return mp.solutions.face_mesh.FaceMesh(static_image_mode=True, max_num_faces=1, refine_landmarks=True,
                                           min_detection_confidence=0.3)


class Detector:
    """One MediaPipe Face Mesh, reused over frames (building it costs about 0.1 s)."""

    def __init__(self):
        self._fm = _face_mesh()

    def __call__(self, image: np.ndarray) -> np.ndarray | None:
        """float [H, W, 3] code values in [0, 1] (or uint8) -> float64 [478, 2] pixels, or None without a face."""
        img = np.asarray(image)
        if img.dtype != np.uint8:
            img = (np.clip(img, 0, 1) * 255 + 0.5).astype(np.uint8)
        h, w = img.shape[:2]
        res = self._fm.process(np.ascontiguousarray(img[..., :3]))
        if not res.multi_face_landmarks:
            return None
        lm = res.multi_face_landmarks[0].landmark
        return np.array([[p.x * w, p.y * h] for p in lm], dtype=np.float64)

    def close(self):
        self._fm.close()

    def __enter__(self):
        return self

    def __exit__(self, *a):
        self.close()


def detect_capture(capture, cache: bool = True, progress=None) -> dict[str, np.ndarray | None]:
    """Landmarks of every frame of a `core.capture.Capture`, keyed by file_path; cached in landmarks.json."""
    path = Path(capture.folder) / "landmarks.json"
    if cache and path.is_file():
        got = read_landmarks(path)
        if all(f.file_path in got for f in capture.frames):
            return got
    out: dict[str, np.ndarray | None] = {}
    with Detector() as det:
        for i, fr in enumerate(capture.frames):
            out[fr.file_path] = det(capture.load_image(i))
            if progress is not None:
                progress(i + 1, len(capture.frames))
    if cache:
        write_landmarks(path, out)
    return out


def write_landmarks(path: str | Path, lms: dict[str, np.ndarray | None], detector: str = DETECTOR_ID) -> None:
    write_json(path, {"detector": detector,
                      "frames": {k: (None if v is None else np.round(v, 3).tolist()) for k, v in lms.items()}})


def read_landmarks(path: str | Path) -> dict[str, np.ndarray | None]:
    path = Path(path)
    try:
        data = read_json(path)
        frames = data["frames"]
        out = {}
        for k, v in frames.items():
            a = None if v is None else np.asarray(v, dtype=np.float64)
            if a is not None and (a.ndim != 2 or a.shape[1] != 2 or a.shape[0] < 468):
                raise ValueError(f"frame {k}: expected [478, 2] pixel coordinates, got shape {list(a.shape)}")
            out[k] = a
        return out
    except DoraError:
        raise
    except Exception as e:
        raise SettingsError(f"{path}: not a landmarks file ({e}). Fix: write {{\"frames\": {{\"image/00000.png\": "
                            "[[x, y], ...478 MediaPipe landmarks in pixels] or null}}}}, or delete it to detect again.") from None
