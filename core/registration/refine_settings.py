"""The refinement's settings (RefineSettings, with the measurements behind each default), its result and the
error that makes register.py keep the identity fit (BrightBackground). The method is refine.py's docstring."""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from .fit import RegistrationError


@dataclass
class RefineSettings:
    # contour matches found again on the current mesh, then Levenberg-Marquardt steps: each round's matches only
    # reach as far as the mesh has moved, and from the fit (4.5-5.5 mm off on the tuning identities) it takes
    # about 8 to settle: 2 / 5 / 8 / 12 rounds gave 1.54 / 1.19 / 1.16 / 1.16 mm mean on the tuning identities
    # (docs/capture.md; a 1 px spread and a 3x prior, which the spread below replaced), about 2.5 s a round for
    # 20 views 960x720
    rounds: int = 8
    foreground_threshold: float = 0.05  # code value (brightest channel) above which a pixel is the subject
    # how the frame's outline is found: "threshold" (a dark background: the crossing of foreground_threshold),
    # "gradient" (the nearest strong bright-to-dark step: a lit backdrop), "auto" (gradient where the background
    # around the face is brighter than foreground_threshold)
    edge: str = "auto"
    edge_contrast: float = 0.03  # gradient: the least step (code value, inside minus outside) taken as an edge
    edge_peak_fraction: float = 0.5  # gradient: and at least this fraction of the profile's strongest step
    raster_width: int = 480  # the coverage test rasterizes at this width (or the frame's, when smaller): coarser
    # than about 1/2 of a 320 px frame it lets inner contours pass as outline (p90 1.6 px at the truth, 0.6 at 1/1)
    search_px: float = 20.0  # an outline point looks this far (full-resolution pixels) for the frame's edge
    # the spread of an outline point's distance, at the surface: in the image, this times the focal length over the
    # point's depth (1.6 px at 960x720 and 40 cm, 0.7 px at 400x300). A fixed pixel spread weighted the outline by
    # the frame's size squared against the identity prior: 1 px was right at 400x300 (10 views), and a third of
    # that weight was best at 960x720 (20 views: the points lie about a pixel apart and their errors run along the
    # outline). 0.6 mm suits both: 1.15 mm mean on the tuning identities at 960x720 (1 px: 1.35; 0.4 / 0.9 mm:
    # 1.16 / 1.20), 1.51 mm on the test's 400x300 sweep (1 px: 1.49). docs/capture.md
    silhouette_sigma_cm: float = 0.06
    # ... for the steps found in front of a lit backdrop (edge "gradient"), which the wall's own texture makes
    # noisier: on the test's backdrop sweep 0.6 / 0.9 / 1.2 / 1.8 mm gave 3.48 / 2.77 / 2.14 / 2.17 mm mean
    gradient_sigma_cm: float = 0.12
    huber: float = 2.0  # photo-consistency's, in units of its sigma
    huber_px: float = 2.0  # the outline's: points farther than this from the frame's edge are down-weighted
    landmark_weight: float = 0.05  # multiplies the identity fit's landmark terms
    identity_weight: float = 10.0  # the Gaussian prior on the identity coefficients (fit.py's weight)
    # the offset field beyond the identity model: off by default, since against outlines it did not help (3 held-out
    # identities, docs/capture.md: 1.37 mm mean vertex error with it, 1.26 without; the same held-out PSNR)
    offsets: bool = False
    offset_spacing_cm: float = 1.2  # control points of the offset field, about this far apart
    offset_sigma_cm: float = 0.25  # prior spread of a control point's offset
    max_offset_cm: float = 0.6  # offsets beyond this are penalised steeply
    smooth_sigma_cm: float = 0.05  # spread of the offset difference along a mesh edge
    tangent_sigma_cm: float = 0.05  # prior spread of a control offset along the surface (sliding is invisible)
    steps_per_round: int = 2  # Levenberg-Marquardt steps with the matches of a round
    fit_pose: bool = True  # refine the similarity too
    # photo-consistency: each visible vertex is swept along its normal and placed where normalised patches of nearby
    # views agree best (a plane sweep); its residual is the distance to that place, with a spread of photo_sigma_cm.
    # On the tuning identities (seeds 10-13, 960x720, 20 views) it took the mean from 1.15 to 0.97 mm, p95 2.80 to
    # 2.35, the front 0.82 to 0.65 (spread 0.5 / 0.7 / 1.0 / 1.4 / 2.0 mm: 1.11 / 1.06 / 0.97 / 1.04 / 1.10 mm mean),
    # at about 2-3 s a round more (2 threads). Without it the refinement rests on the outline alone
    photo: bool = True
    photo_range_cm: float = 0.24  # the sweep, +- along the normal (9 steps)
    photo_stride: int = 2  # every n-th vertex is swept
    photo_sigma_cm: float = 0.1
    photo_min_ncc: float = 0.6  # the best mean NCC must reach this, and stand out of the sweep's mean by 0.1
    border_rings: int = 3  # contour edges this close (in edges) to an open boundary are not used
    min_points: int = 200  # fewer outline points than this in all views: the images show no usable outline


class BrightBackground(RegistrationError):
    """The face's outline cannot be found in the frames (a bright background with `edge="threshold"`, or too few
    outline points): register.py keeps the identity fit."""


@dataclass
class RefineResult:
    vertices: np.ndarray  # [V, 3] world
    weights: np.ndarray  # [K] identity coefficients
    offsets_cm: np.ndarray  # [V, 3] the offset field in the template frame
    rotation: np.ndarray
    translation: np.ndarray
    scale: float
    silhouette_px: dict = field(default_factory=dict)  # |residual| median / p90 before and after
    points: list = field(default_factory=list)  # outline points matched per round
    timings: dict = field(default_factory=dict)
