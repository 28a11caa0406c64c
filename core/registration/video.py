"""Video to frames: keep N sharp, distinct frames spread over a sweep (PyAV, the `capture` extra).

Two decoding passes keep memory flat at 4K: the first measures every frame on a small grey copy
(sharpness = variance of the Laplacian; a thumbnail for duplicates), the second writes the chosen ones.
Choice: the timeline is cut into N equal segments; in each, the sharpest frame that is neither blurred
(sharpness below `blur_ratio` x the video's median) nor a duplicate of the previously kept frame (mean
absolute thumbnail difference below `duplicate_threshold`) is kept. A segment without such a frame is
left out and reported, so a shaky part of the sweep gives fewer frames instead of bad ones.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from ..errors import CaptureError, SettingsError
from ..fileio import write_image_8bit, write_json

ANALYSIS_WIDTH = 320
THUMB = 32
AV_HELP = "reading videos needs PyAV: pip install 'dora-face[capture]' (or pip install av)."


@dataclass
class FrameChoice:
    kept: list[int]  # source frame indices
    sharpness: np.ndarray  # [n_frames]
    dropped_segments: list[int] = field(default_factory=list)
    n_frames: int = 0
    blurred: int = 0
    duplicates: int = 0


def _open(path: Path):
    try:
        import av
    except ModuleNotFoundError:
        raise SettingsError(AV_HELP) from None
    if not path.is_file():
        raise CaptureError(path, "the video file does not exist.", "pass the path of the video (mp4, mov, mkv).")
    try:
        c = av.open(str(path))
        if not c.streams.video:
            raise CaptureError(path, "the file has no video stream.", "pass a video file.")
        return c
    except CaptureError:
        raise
    except Exception as e:
        raise CaptureError(path, f"cannot decode the video ({type(e).__name__}: {str(e)[:80]}).",
                           "re-encode it as H.264 MP4 (e.g. ffmpeg -i in.mov -c:v libx264 out.mp4).") from None


def _frames(path: Path):
    """Decoded frames as uint8 [H, W, 3] RGB, upright (the stream's rotation metadata applied)."""
    with _open(path) as c:
        s = c.streams.video[0]
        s.thread_type = "AUTO"
        for fr in c.decode(s):
            img = fr.to_ndarray(format="rgb24")
            rot = int(getattr(fr, "rotation", 0) or 0) % 360  # phones store portrait video as rotated landscape
            if rot:
                img = np.rot90(img, k=rot // 90)
            yield img


def _grey_small(img: np.ndarray) -> np.ndarray:
    g = img.astype(np.float32).mean(2) / 255.0
    step = max(1, img.shape[1] // ANALYSIS_WIDTH)
    h, w = (g.shape[0] // step) * step, (g.shape[1] // step) * step
    return g[:h, :w].reshape(h // step, step, w // step, step).mean((1, 3))


def sharpness(grey: np.ndarray) -> float:
    """Variance of the 4-neighbour Laplacian: blur removes the high frequencies it measures."""
    lap = (grey[1:-1, :-2] + grey[1:-1, 2:] + grey[:-2, 1:-1] + grey[2:, 1:-1] - 4 * grey[1:-1, 1:-1])
    return float(lap.var())


def _thumb(grey: np.ndarray) -> np.ndarray:
    h, w = grey.shape
    ys = (np.arange(THUMB) + 0.5) * h / THUMB
    xs = (np.arange(THUMB) + 0.5) * w / THUMB
    return grey[ys.astype(int)][:, xs.astype(int)]


def choose_frames(path: str | Path, count: int, blur_ratio: float = 0.5,
                  duplicate_threshold: float = 0.01) -> FrameChoice:
    if count < 1:
        raise SettingsError("frames: --count must be at least 1.")
    path = Path(path)
    sharp, thumbs = [], []
    for img in _frames(path):
        g = _grey_small(img)
        sharp.append(sharpness(g))
        thumbs.append(_thumb(g))
    n = len(sharp)
    if n == 0:
        raise CaptureError(path, "the video has no decodable frames.", "re-encode it as H.264 MP4.")
    sharp = np.asarray(sharp)
    blurred = sharp < blur_ratio * np.median(sharp)
    edges = np.linspace(0, n, min(count, n) + 1).round().astype(int)
    kept, dropped, dups = [], [], 0
    for k in range(len(edges) - 1):
        cand = [i for i in range(edges[k], edges[k + 1]) if not blurred[i]]
        cand.sort(key=lambda i: -sharp[i])
        pick = None
        for i in cand:
            if kept and np.abs(thumbs[i] - thumbs[kept[-1]]).mean() < duplicate_threshold:
                dups += 1
                continue
            pick = i
            break
        if pick is None:
            dropped.append(k)
        else:
            kept.append(pick)
    return FrameChoice(kept=kept, sharpness=sharp, dropped_segments=dropped, n_frames=n,
                       blurred=int(blurred.sum()), duplicates=dups)


def extract_frames(video: str | Path, out: str | Path, count: int = 24, progress=None, **kw) -> FrameChoice:
    """Write out/image/00000.png ... (the kept frames, in order) and out/frames.json (where they came from).

    progress(i, n): after each decoded frame of the writing pass (the callback may raise to stop)."""
    video, out = Path(video), Path(out)
    choice = choose_frames(video, count, **kw)
    want = {src: k for k, src in enumerate(choice.kept)}
    names = []
    for i, img in enumerate(_frames(video)):
        if progress is not None:
            progress(i + 1, choice.n_frames)
        if i in want:
            name = f"image/{want[i]:05d}.png"
            write_image_8bit(out / name, img.astype(np.float32) / 255.0)
            names.append(name)
    write_json(out / "frames.json", {"video": str(video), "source_frames": choice.kept, "frames": names,
                                     "video_frames": choice.n_frames, "blurred": choice.blurred,
                                     "dropped_segments": choice.dropped_segments,
                                     "sharpness": [round(float(choice.sharpness[i]), 6) for i in choice.kept]})
    return choice
