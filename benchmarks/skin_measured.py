"""OOD skin family "measured": per-region tables after published measurements of facial skin, per-band texture.

Written for the fidelity benchmark's round 2 (issue 30) without core/skin/'s, benchmarks/ood_skin.py's or
benchmarks/skin_biophysical.py's code or parameters. Its principle: a face is ten regions, each with its own
measured-looking statistics, and the texture is statistical (energy per frequency band and orientation), not
a set of features:

- **Regions** as in Weyrich et al. 2006, "Analysis of human faces using a measurement-based skin reflectance
  model" (SIGGRAPH; Sec. 5 and their per-region figures): forehead, eyebrows, eyelids, under-eye, nose,
  cheeks, upper lip ("mustache"), lips, chin, jaw ("beard"). Here they are a soft partition of unity: each
  region has anchor points taken from the ICT template's 68 landmarks in its UV layout, and a texel's weight
  for a region falls off with its distance to the region's nearest anchor (a soft Voronoi partition), so
  that the weights sum to one everywhere.
- **Specular**: Weyrich et al. fit a Torrance-Sparrow lobe (scale rho_s, Beckmann roughness m) per region
  over 149 subjects. The trends used here are theirs: the forehead and the nose are the most specular and
  the least rough (oily), the cheeks and the chin lower, the under-eye, eyelids and upper lip between, the
  brows and the jaw (hair) lowest; lips high when moist. The numbers in _REGIONS are our approximations of
  those trends, not values read from the paper. The contract's lobe is GGX at one roughness (lighting.json),
  so a region's (rho_s, m) becomes a specular albedo with the same co-located peak: the Beckmann D at normal
  incidence is 1 / (pi m^2), so s scales as rho_s / m^2 (normalised to the cheeks). Between subjects, the
  level and an oil factor (forehead and nose only) vary, as their per-subject scatter does.
- **Diffuse**: each subject's cheek colour is a point on the individual typology angle scale (ITA =
  atan((L* - 50) / b*), Chardon, Cretois & Hourseau 1991; classes from very light > 55 deg to dark < -30 deg
  as in Del Bino et al. 2006, "Relationship between skin response to ultraviolet exposure and skin color
  type", Pigment Cell Res. 19), with a* per region (cheeks, nose and lips redder, under-eye darker and
  bluer, forehead yellower) and converted once per region to linear sRGB by this module's own CIELAB code.
  The texture is multi-band (an octave pyramid in the spirit of Heeger & Bergen 1995, whose histogram-
  matched pyramid synthesis Weyrich et al. used to edit their albedo maps): per band, a per-region energy
  of log-albedo and of redness.
- **Normals**: the same per-band, per-region synthesis for a height field in micrometres, oriented per
  region (forehead horizontal, the upper lip vertical, the rest isotropic), scaled by the subject's detail
  amplitude; the mean angle is what it makes, not a target.

Deterministic per seed (one numpy stream per (seed, part)).

`python -m dora_face.benchmarks.skin_measured --contact-sheet docs/images/ood_measured_sheet.jpg`
"""

from __future__ import annotations

import argparse
import hashlib
import math
from dataclasses import asdict, dataclass, replace
from pathlib import Path

import numpy as np

FAMILY = "measured"
ROUGHNESS = 0.4
FACE_WIDTH_MM = 140.0
BANDS = (6.0, 24.0, 96.0, 300.0)  # band centres, cycles per UV unit (about 23, 5.8, 1.5 and 0.47 mm)

# region: (rho_s relative to the cheeks, Beckmann m, a* offset, L* offset, b* offset,
#          albedo band energies (4 bands), height band energies (4 bands), orientation, reach)
# reach: the region's weight in the partition (a multiplicatively weighted Voronoi: distances / reach).
# Specular trends after Weyrich et al. 2006 (see the module docstring); the numbers are ours.
_REGIONS = {
    "forehead":   (1.30, 0.36, -1.0, -1.0, 1.5, (1.0, 0.8, 0.4, 0.15), (0.4, 1.0, 0.6, 0.6), "horizontal", 1.0),
    "eyebrows":   (0.45, 0.50, 0.0, -25.0, -2.0, (0.5, 1.0, 1.2, 0.6), (0.2, 0.4, 1.0, 1.6), "horizontal", 0.3),
    "eyelids":    (0.80, 0.42, 2.0, -3.0, -1.0, (0.3, 0.5, 0.4, 0.15), (0.2, 0.5, 0.8, 0.7), "horizontal", 0.6),
    "under_eye":  (0.90, 0.38, 1.0, -5.0, -3.0, (0.6, 0.7, 0.4, 0.15), (0.3, 0.9, 0.9, 0.6), "horizontal", 0.8),
    "nose":       (1.45, 0.34, 4.0, 0.0, 0.0, (0.6, 1.0, 0.9, 0.4), (0.2, 0.5, 1.0, 1.8), "isotropic", 0.9),
    "cheeks":     (1.00, 0.40, 5.0, 0.5, 0.0, (1.2, 1.2, 0.7, 0.25), (0.3, 0.6, 1.0, 1.3), "isotropic", 1.2),
    "upper_lip":  (0.90, 0.40, 2.0, -1.5, 0.5, (0.5, 0.8, 0.6, 0.25), (0.2, 0.6, 0.8, 0.9), "vertical", 0.8),
    "lips":       (1.20, 0.35, 16.0, -8.0, 2.0, (0.4, 0.6, 0.5, 0.15), (0.1, 0.4, 1.2, 0.8), "vertical", 0.45),
    "chin":       (1.05, 0.37, 2.0, -1.0, 0.5, (0.8, 1.0, 0.6, 0.2), (0.4, 1.0, 1.1, 1.0), "isotropic", 1.0),
    "jaw":        (0.75, 0.42, 1.0, -2.0, 0.0, (0.7, 0.9, 0.6, 0.3), (0.3, 0.6, 0.8, 1.0), "isotropic", 1.2),
}
REGION_NAMES = tuple(_REGIONS)


@dataclass
class MeasuredParams:
    ita_deg: float         # individual typology angle of the cheek (62 very light .. -50 dark)
    b_star: float          # cheek b* (L* follows: L* = 50 + b* tan(ITA))
    redness: float         # scale of the regions' a* offsets
    blotch: float          # scale of the albedo band energies
    spec_level: float      # specular albedo of the cheeks
    oil: float             # extra specular scale on the forehead and the nose (1 = none)
    spec_texture: float    # per-band log-specular spread
    detail_um: float       # height amplitude of the normal detail (um)
    beard: float           # 0 .. 1: beard shadow on the jaw and upper lip


def _rng(seed: int, part: str) -> np.random.Generator:
    h = int.from_bytes(hashlib.sha256(f"measured:{int(seed)}:{part}".encode()).digest()[8:16], "big")
    return np.random.default_rng(h)


def sample_params(seed: int, **override) -> MeasuredParams:
    r = _rng(seed, "subject")
    p = MeasuredParams(
        ita_deg=float(r.uniform(-50, 62)), b_star=float(r.uniform(11, 24)), redness=float(r.uniform(0.5, 1.6)), blotch=float(r.uniform(0.5, 1.5)),
        spec_level=float(math.exp(r.uniform(math.log(0.1), math.log(0.3)))),
        oil=float(r.uniform(1.0, 1.5)), spec_texture=float(r.uniform(0.05, 0.2)),
        detail_um=float(math.exp(r.uniform(math.log(2.0), math.log(40.0)))),
        beard=float(r.uniform(0.3, 1.0)) if r.random() < 0.35 else 0.0)
    return replace(p, **override)


# ============================================================================ colour (this module's own)

_D65_WHITE = (0.95047, 1.0, 1.08883)
_M = np.array([[3.2404542, -1.5371385, -0.4985314], [-0.9692660, 1.8760108, 0.0415560],
               [0.0556434, -0.2040259, 1.0572252]])


def cielab_to_linear_srgb(L: float, a: float, b: float) -> np.ndarray:
    """One CIELAB (D65) colour -> linear sRGB [3] (CIE 15:2004's inverse, IEC 61966-2-1's matrix)."""
    fy = (L + 16.0) / 116.0
    f = np.array([fy + a / 500.0, fy, fy - b / 200.0])
    t = np.where(f > 6 / 29, f ** 3, 3 * (6 / 29) ** 2 * (f - 4 / 29))
    return _M @ (t * np.array(_D65_WHITE))


def lightness(p: "MeasuredParams") -> float:
    """The cheek's L* on its ITA ray (ITA = atan((L* - 50) / b*))."""
    return float(np.clip(50.0 + p.b_star * math.tan(math.radians(p.ita_deg)), 15.0, 85.0))


# ============================================================================ regions


def _dense(pts, closed: bool = False, step: float = 0.003) -> np.ndarray:
    """Points every `step` (UV) along the polyline through pts."""
    pts = np.asarray(pts, np.float64)
    if closed:
        pts = np.vstack([pts, pts[:1]])
    out = [pts[:1]]
    for a, b in zip(pts[:-1], pts[1:]):
        k = max(int(np.ceil(np.linalg.norm(b - a) / step)), 1)
        out.append(a + (b - a) * (np.arange(1, k + 1) / k)[:, None])
    return np.vstack(out)


def _anchors(L: np.ndarray) -> dict:
    """Anchor points (UV) of each region, from the 68 landmarks."""
    brow_top = L[17:27, 1].max()
    eye_l, eye_r = L[36:42].mean(0), L[42:48].mean(0)
    xs = np.linspace(0.3, 0.7, 5)
    return {
        "forehead": np.stack([xs, np.full(5, brow_top + 0.07)], 1).tolist() + [[0.5, brow_top + 0.13]],
        "eyebrows": np.vstack([_dense(L[17:22] + [0, 0.004]), _dense(L[22:27] + [0, 0.004])]),
        "eyelids": [eye_l + [0, 0.016], eye_r + [0, 0.016]],
        "under_eye": [eye_l - [0, 0.026], eye_r - [0, 0.026]],
        "nose": [L[28], L[29], L[30], L[31] + [0.01, 0.01], L[35] - [0.01, -0.01]],
        "cheeks": [0.5 * (L[2] + L[31]) + [0.0, 0.04], 0.5 * (L[14] + L[35]) + [0.0, 0.04], L[1] + [0.06, 0],
                   L[15] - [0.06, 0]],
        "upper_lip": [0.5 * (L[33] + L[51]), 0.5 * (L[32] + L[50]), 0.5 * (L[34] + L[52])],
        "lips": np.vstack([_dense(L[48:60], closed=True), _dense(0.5 * (L[48:60][[0, 1, 2, 3, 4, 5, 6, 7, 8, 9, 10, 11]]
                                                                        + L[[60, 61, 62, 63, 64, 64, 64, 65, 66, 67,
                                                                             60, 60]]), closed=True)]),
        "chin": [L[8] + [0, 0.04], L[7] + [0.01, 0.045], L[9] + [-0.01, 0.045]],
        "jaw": [L[4] + [0.03, 0.01], L[12] - [0.03, -0.01], L[5] + [0.04, 0.02], L[11] + [-0.04, 0.02],
                L[6] + [0.03, 0.04], L[10] + [-0.03, 0.04]],
    }


def region_weights(landmarks: np.ndarray, n: int, softness: float = 0.015) -> np.ndarray:
    """[10, n, n] soft partition of unity over REGION_NAMES (order), from distances to their anchors."""
    from scipy.spatial import cKDTree

    c = (np.arange(n) + 0.5) / n
    q = np.stack(np.broadcast_arrays(c[None, :], 1.0 - c[:, None]), -1).reshape(-1, 2)
    anchors = _anchors(np.asarray(landmarks, np.float64))
    d = np.stack([cKDTree(np.asarray(anchors[k], np.float64)).query(q)[0] / _REGIONS[k][8] for k in REGION_NAMES])
    w = np.exp(-(d - d.min(0, keepdims=True)) / softness)  # a softmin of the distances
    return (w / w.sum(0, keepdims=True)).reshape(len(REGION_NAMES), n, n)


def face_support(landmarks: np.ndarray, n: int) -> np.ndarray:
    """[n, n] in [0, 1]: the face (within the jaw line and the forehead), softly; the rest is neck and ears."""
    from scipy.ndimage import gaussian_filter

    L = np.asarray(landmarks, np.float64)
    poly = np.vstack([L[0:17], [[L[16, 0], 0.96], [L[0, 0], 0.96]]])
    c = (np.arange(n) + 0.5) / n
    u, v = np.meshgrid(c, 1.0 - c)
    inside = np.zeros((n, n), bool)
    for (x1, y1), (x2, y2) in zip(poly, np.roll(poly, -1, 0)):
        with np.errstate(divide="ignore", invalid="ignore"):
            inside ^= ((y1 > v) != (y2 > v)) & (u < x1 + (v - y1) * (x2 - x1) / (y2 - y1))
    return gaussian_filter(inside.astype(np.float64), 0.01 * n)


# ============================================================================ per-band synthesis


def band(rng: np.random.Generator, n: int, centre: float, orientation: str = "isotropic") -> np.ndarray:
    """Unit-variance noise [n, n] of one octave around `centre` cycles per UV unit (a Gaussian annulus in
    log frequency, half an octave wide), optionally oriented: "horizontal" (ridges along u: energy at
    vertical frequencies) or "vertical"; zeros when the band lies above the map's Nyquist."""
    if centre > 0.45 * n:
        return np.zeros((n, n))
    fy = np.fft.fftfreq(n, 1.0 / n)[:, None]
    fx = np.fft.rfftfreq(n, 1.0 / n)[None, :]
    f = np.hypot(fx, fy)
    with np.errstate(divide="ignore"):
        g = np.exp(-0.5 * (np.log2(np.maximum(f, 1e-6) / centre) / 0.5) ** 2)
    if orientation != "isotropic":
        ang = np.arctan2(np.abs(fy), np.abs(fx))  # 0: along u, pi/2: along v
        along = np.cos(ang) ** 2 if orientation == "vertical" else np.sin(ang) ** 2
        g = g * along ** 4
    g[0, 0] = 0.0
    x = np.fft.irfft2(np.fft.rfft2(rng.standard_normal((n, n))) * g, s=(n, n))
    s = x.std()
    return x / s if s > 1e-12 else np.zeros((n, n))


def synthesize(rng: np.random.Generator, weights: np.ndarray, energies: np.ndarray, orient: list[str]) -> np.ndarray:
    """sum over bands b and orientations o of band_b,o * sqrt(sum_k w_k energy_k,b) for the regions of o."""
    n = weights.shape[-1]
    out = np.zeros((n, n))
    for o in sorted(set(orient)):
        sel = [k for k, ok in enumerate(orient) if ok == o]
        for b, centre in enumerate(BANDS):
            e = np.tensordot(energies[sel, b], weights[sel], axes=1)
            if float(e.max()) <= 0:
                continue
            out += band(rng, n, centre, o) * np.sqrt(np.maximum(e, 0))
    return out


# ============================================================================ the subject


def subject(seed: int, resolution: int = 1024, template=None, params: MeasuredParams | None = None):
    """(Maps, MeasuredParams) of subject `seed` at N x N."""
    import torch

    from ..core.maps import Maps
    from ..core.mesh import load_template

    template = template or load_template()
    p = params or sample_params(seed)
    n = int(resolution)
    L = template.landmark_uvs
    w = region_weights(L, n)
    face = face_support(L, n)
    tab = [_REGIONS[k] for k in REGION_NAMES]
    orient = [t[7] for t in tab]
    idx = {k: i for i, k in enumerate(REGION_NAMES)}

    # ---- diffuse: per-region CIELAB means, then log-albedo and redness texture per band
    b0, L0 = p.b_star, lightness(p)
    dark = float(np.clip((50 - L0) / 25, 0, 1))  # dark skin: smaller L* offsets (they are relative)
    region_rgb = []
    for t in tab:
        Lr = L0 + t[3] * (1 - 0.5 * dark)
        a = 8.0 + 3.0 * (1 - dark) + p.redness * t[2]
        region_rgb.append(np.clip(cielab_to_linear_srgb(Lr, a, b0 + t[4]), 0.002, 1.0))
    region_rgb = np.array(region_rgb)  # [10, 3]
    hair = np.array([0.02, 0.014, 0.01])
    beard_w = p.beard * (w[idx["jaw"]] + w[idx["upper_lip"]] + 0.6 * w[idx["chin"]])
    diffuse = np.tensordot(region_rgb.T, w, axes=1)  # [3, n, n]
    r = _rng(seed, "albedo")
    e_alb = np.array([t[5] for t in tab]) * p.blotch
    lum = synthesize(r, w, e_alb * 0.0025, orient)  # log-albedo, per band variance 0.0025 x energy
    red = synthesize(r, w, e_alb * 0.001, orient)
    # a skewed histogram: dark marks are more common than bright ones (log-albedo's lower tail)
    lum = lum - 0.6 * np.maximum(-lum - 0.08, 0)
    diffuse = diffuse * np.exp(lum)[None] * np.exp(np.stack([red, -0.4 * red, -0.6 * red]))
    diffuse = diffuse * (1 - 0.35 * beard_w) + hair[:, None, None] * 0.35 * beard_w
    diffuse = diffuse * face + diffuse * (1 - face) * 0.92
    diffuse = np.clip(diffuse, 0.003, 0.95)

    # ---- specular: rho_s / m^2 per region, normalised to the cheeks
    cheek_peak = _REGIONS["cheeks"][0] / _REGIONS["cheeks"][1] ** 2
    rel = np.array([t[0] / t[1] ** 2 / cheek_peak for t in tab])
    rel[idx["forehead"]] *= p.oil
    rel[idx["nose"]] *= p.oil
    jitter = np.exp(_rng(seed, "region_jitter").normal(0, 0.08, len(tab)))  # per-subject scatter per region
    spec = p.spec_level * np.tensordot(rel * jitter, w, axes=1)
    r = _rng(seed, "specular")
    spec = spec * np.exp(synthesize(r, w, np.ones((len(tab), len(BANDS))) * (p.spec_texture ** 2 / 4), orient))
    spec = spec * (1 - 0.6 * beard_w)
    spec = spec * face + 0.12 * (1 - face)
    spec = np.clip(spec, 0.03, 0.95)

    # ---- normals: a height field in um, per band and region
    r = _rng(seed, "height")
    e_h = np.array([t[6] for t in tab])
    h_um = p.detail_um * synthesize(r, w, e_h, orient) * face
    mm_per_uv = FACE_WIDTH_MM / float(np.linalg.norm(L[16] - L[0]))
    step_um = mm_per_uv * 1000.0 / n
    gy, gx = np.gradient(h_um, step_um)
    nrm = np.stack([-gx, gy, np.ones((n, n))])  # rows run down (v decreases): dh/dv = -gy
    nrm /= np.linalg.norm(nrm, axis=0, keepdims=True)

    t_ = lambda x: torch.as_tensor(np.ascontiguousarray(x), dtype=torch.float32)
    return Maps(t_(diffuse), t_(spec[None]), t_(nrm), torch.full((1, n, n), ROUGHNESS)), p


def contact_sheet(path: Path, resolution: int = 192, template=None) -> Path:
    """Columns from very light to dark, matte to oily, faint to strong detail; rows: diffuse (sRGB),
    specular, normal."""
    from ..core.fileio import linear_to_srgb, write_image_8bit
    from ..core.mesh import load_template

    template = template or load_template()
    specs = [dict(ita_deg=60, b_star=12, spec_level=0.1, oil=1.0, detail_um=2.0),
             dict(ita_deg=45, b_star=15, spec_level=0.16, oil=1.2, detail_um=6.0),
             dict(ita_deg=30, b_star=18, spec_level=0.22, oil=1.4, detail_um=12.0, beard=0.8),
             dict(ita_deg=12, b_star=20, spec_level=0.26, oil=1.5, detail_um=25.0),
             dict(ita_deg=-20, b_star=18, spec_level=0.2, oil=1.1, detail_um=8.0),
             dict(ita_deg=-50, b_star=16, spec_level=0.3, oil=1.5, detail_um=40.0)]
    cols = []
    for k, ov in enumerate(specs):
        m, _ = subject(8100 + k, resolution, template, sample_params(8100 + k, **ov))
        hwc = lambda x: x.numpy().transpose(1, 2, 0)
        cols.append(np.concatenate([hwc(linear_to_srgb(m.diffuse)), np.repeat(hwc(m.specular.clamp(0, 1)), 3, 2),
                                    hwc((m.normal + 1) / 2)], 0))
    write_image_8bit(path, np.concatenate(cols, 1), quality=85)
    return Path(path)


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description="The measured OOD skin family: a contact sheet or one subject's maps.")
    ap.add_argument("--contact-sheet", type=Path, default=None)
    ap.add_argument("--resolution", type=int, default=192)
    ap.add_argument("--seed", type=int, default=None, help="write this subject's maps into --out")
    ap.add_argument("--out", type=Path, default=None)
    a = ap.parse_args(argv)
    if a.contact_sheet:
        print(contact_sheet(a.contact_sheet, a.resolution))
    if a.seed is not None:
        from ..core.maps import write_maps

        maps, p = subject(a.seed, a.resolution)
        write_maps(a.out or Path(f"measured_{a.seed}"), maps)
        print(asdict(p))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
