"""OOD skin family "biophysical": concentrations of chromophores -> spectra -> a two-layer reflectance -> RGB.

Written for the fidelity benchmark's round 2 (issue 30) without core/skin/'s or benchmarks/ood_skin.py's code
or parameters, on other principles: the diffuse colour is not chosen as a colour at all. Each texel has

- an epidermis (thickness d_e, mm) holding melanin at volume fraction C_m, of which beta_m is eumelanin and
  the rest pheomelanin;
- a semi-infinite dermis holding blood at volume fraction C_h, of oxygen saturation gamma;

and the reflectance follows from the absorption spectra of those chromophores, per wavelength, at 16
wavelengths from 400 to 700 nm:

- eumelanin sigma_a = 6.6e10 lambda^-3.33 mm^-1, pheomelanin 2.9e14 lambda^-4.75 mm^-1, baseline (melanin-
  and blood-free) tissue 0.0244 + 8.53 exp(-(lambda - 154) / 66.2) mm^-1 (lambda in nm): Donner & Jensen 2006,
  "A spectral BSSRDF for shading human skin", EGSR, Sec. 3, after Jacques' melanosome fit (6.6e11 lambda^-3.33
  per cm; melanosome volume fractions of 1-3 % in fair, 11-16 % in medium and 18-43 % in dark skin: S. Jacques,
  "Skin optics", Oregon Medical Laser Center News, 1998);
- oxy- and deoxy-haemoglobin: molar extinction coefficients from S. Prahl's tabulation (omlc.org, "Optical
  absorption of hemoglobin", 1999, after Gratzer and Kollias), at 150 g/l and 64,500 g/mol:
  sigma_a = ln(10) eps 150 / 64500 per cm, below as _EPS_HBO2 / _EPS_HB;
- reduced scattering of skin mu_s' = 4.6 mm^-1 (lambda / 500 nm)^-1.421: Jacques 2013, "Optical properties
  of biological tissues: a review", Phys. Med. Biol. 58, Table 2 (skin's mean a' = 46 cm^-1, b = 1.421);
- the layers combined by Kubelka-Munk (Kubelka 1954, "New contributions to the optics of intensely light-
  scattering materials, part II"): a finite epidermis over an infinitely thick dermis, with K = 2 mu_a and
  S = 0.75 mu_s' (the diffusion-theory correspondence for isotropic diffuse light, e.g. Star, Marijnissen &
  van Gemert 1988);
- the spectrum integrated to CIE XYZ under D65 (CIE 15: 2004's D65 table at 20 nm) with the colour-matching
  functions of Wyman, Sloan & Shirley 2013, "Simple analytic approximations to the CIE XYZ color matching
  functions", JCGT 2(2) (the multi-lobe piecewise Gaussians), then to linear sRGB (IEC 61966-2-1), white-
  balanced so that a perfect reflector is (1, 1, 1).

Spatial maps are maps of concentrations, never of colours: freckles and lentigines are melanin, a blush,
the lips and the nose are blood, veins and dark circles are deoxygenated blood, the eyelids and lips have a
thin epidermis, brows are hair-fibre melanin.

Specular: the stratum corneum's Fresnel reflectance at index n_sc (1.40-1.48; F0 = ((n - 1) / (n + 1))^2,
the contract's F0 = 0.08 s) scaled by a dryness (a dry, rough corneum spreads the lobe, lowering the
co-located peak that a fixed-roughness model can show), blended towards a smooth sebum film where sebum
covers the skin; the film's coverage follows sebaceous gland density (highest on the forehead, nose and
chin, low on the cheeks, none on the lips' vermilion: Pochi & Strauss 1974, J. Invest. Dermatol. 62; the
relative densities below are ours), times the subject's oiliness.

Normals: a height field in millimetres, from physical features rather than noise scaled to a target angle:
the microrelief's polygonal furrow network (Voronoi cells 0.4-1.2 mm across, furrows of depth relief_um),
pores as pits at the glands (deeper where sebum is high), and wrinkles whose depth grows with `age`
(forehead lines, crow's feet, nasolabial folds, under-eye lines). The mean angle is what these make; it is
not set.

UV: the ICT template's layout (u right, v up; row 0 of a map is v near 1), placed by its 68 landmarks; the
template's face width (landmark 0 to 16) is taken as 140 mm, which sets the UV-to-millimetre scale.
Deterministic per seed: every random draw comes from one numpy stream per (seed, part).

`python -m dora_face.benchmarks.skin_biophysical --contact-sheet docs/images/ood_biophysical_sheet.jpg`
"""

from __future__ import annotations

import argparse
import hashlib
import math
from dataclasses import asdict, dataclass, replace
from pathlib import Path

import numpy as np

FAMILY = "biophysical"
WAVELENGTHS = np.arange(400.0, 701.0, 20.0)  # nm, 16 samples
FACE_WIDTH_MM = 140.0
ROUGHNESS = 0.4  # the contract's (lighting.json) roughness: the family's lobe changes only its scale

# CIE standard illuminant D65, relative spectral power at WAVELENGTHS (CIE 15:2004, Table T.1).
_D65 = np.array([82.75, 93.43, 104.86, 117.81, 115.92, 109.35, 104.79, 104.41, 100.00, 95.79, 90.01, 87.70,
                 83.70, 80.21, 78.28, 71.61])
# Molar extinction of HbO2 and Hb (cm^-1 / M) at WAVELENGTHS, Prahl 1999 (omlc.org/spectra/hemoglobin).
_EPS_HBO2 = np.array([266232, 480360, 102580, 44480, 26629.2, 20932.8, 24202.4, 53236, 32613.2, 50104, 3200,
                      942, 442, 319.6, 277.6, 290])
_EPS_HB = np.array([223296, 407560, 413280, 23388.8, 14550, 20862, 31589.6, 46592, 53788, 37020, 14677.2,
                    6509.6, 4345.2, 3226.56, 2407.52, 1794.28])
_XYZ_TO_SRGB = np.array([[3.2404542, -1.5371385, -0.4985314],
                         [-0.9692660, 1.8760108, 0.0415560],
                         [0.0556434, -0.2040259, 1.0572252]])


def _lobe(lam, mu, s1, s2):
    s = np.where(lam < mu, s1, s2)
    return np.exp(-0.5 * ((lam - mu) / s) ** 2)


def cie_cmf(lam: np.ndarray) -> np.ndarray:
    """[3, W] x-bar, y-bar, z-bar: Wyman, Sloan & Shirley 2013's multi-lobe fit (their Eq. 2)."""
    x = 1.056 * _lobe(lam, 599.8, 37.9, 31.0) + 0.362 * _lobe(lam, 442.0, 16.0, 26.7) - 0.065 * _lobe(lam, 501.1, 20.4, 26.2)
    y = 0.821 * _lobe(lam, 568.8, 46.9, 40.5) + 0.286 * _lobe(lam, 530.9, 16.3, 31.1)
    z = 1.217 * _lobe(lam, 437.0, 11.8, 36.0) + 0.681 * _lobe(lam, 459.0, 26.0, 13.8)
    return np.stack([x, y, z])


def _spectrum_to_rgb_matrix() -> np.ndarray:
    """[3, W]: a reflectance spectrum -> linear sRGB under D65, white-balanced (a flat 1 gives (1, 1, 1))."""
    w = cie_cmf(WAVELENGTHS) * _D65  # [3, W]
    w = w / w[1].sum()
    m = _XYZ_TO_SRGB @ w
    return m / m.sum(1, keepdims=True)


SPECTRUM_TO_RGB = _spectrum_to_rgb_matrix()


def absorption_spectra(lam: np.ndarray = WAVELENGTHS) -> dict:
    """mm^-1 at full concentration: eumelanin, pheomelanin, baseline tissue, oxy- and deoxy-haemoglobin (blood)."""
    blood = math.log(10) * 150.0 / 64500.0 / 10.0  # per mm, per (cm^-1 / M)
    return {"eu": 6.6e10 * lam ** -3.33, "pheo": 2.9e14 * lam ** -4.75,
            "base": 0.0244 + 8.53 * np.exp(-(lam - 154.0) / 66.2),
            "oxy": _EPS_HBO2 * blood, "deoxy": _EPS_HB * blood}


def reduced_scattering(lam: np.ndarray = WAVELENGTHS) -> np.ndarray:
    return 4.6 * (lam / 500.0) ** -1.421  # mm^-1, Jacques 2013


def km_two_layer(mua_e, mua_d, mus, d_e) -> np.ndarray:
    """Kubelka-Munk reflectance of a finite layer (absorption mua_e, thickness d_e mm) over a semi-infinite one
    (mua_d); mus the reduced scattering of both; arrays broadcast, the result in [0, 1)."""
    S = 0.75 * mus
    K1, K2 = 2.0 * mua_e, 2.0 * mua_d
    a2 = 1.0 + K2 / S
    r2 = a2 - np.sqrt(a2 * a2 - 1.0)  # R_infinity of the dermis
    a1 = 1.0 + K1 / S
    b1 = np.sqrt(a1 * a1 - 1.0)
    x = np.minimum(b1 * S * d_e, 40.0)
    sh, ch = np.sinh(x), np.cosh(x)
    den = a1 * sh + b1 * ch
    r1, t1 = sh / den, b1 / den
    return r1 + t1 * t1 * r2 / (1.0 - r1 * r2)


def reflectance_rgb(c_m, beta_m, c_h, gamma, d_e) -> np.ndarray:
    """Linear sRGB albedo [3, ...] of texels given their chromophore maps (all arrays of one shape).

    Evaluated per wavelength, so memory stays at a few arrays of the maps' size."""
    ab = absorption_spectra()
    mus = reduced_scattering()
    out = np.zeros((3,) + np.shape(c_m))
    for k in range(len(WAVELENGTHS)):
        mel = beta_m * ab["eu"][k] + (1.0 - beta_m) * ab["pheo"][k]
        mua_e = c_m * mel + (1.0 - c_m) * ab["base"][k]
        blood = gamma * ab["oxy"][k] + (1.0 - gamma) * ab["deoxy"][k]
        mua_d = c_h * blood + (1.0 - c_h) * ab["base"][k]
        r = km_two_layer(mua_e, mua_d, mus[k], d_e)
        out += SPECTRUM_TO_RGB[:, k].reshape((3,) + (1,) * r.ndim) * r
    return out


# ============================================================================ parameters


@dataclass
class BioParams:
    melanin: float       # epidermal melanin volume fraction C_m (0.01 very fair .. 0.42 very dark)
    eumelanin: float     # beta_m, eumelanin share of the melanin
    blood: float         # dermal blood volume fraction C_h
    oxygenation: float   # gamma, oxygen saturation of dermal blood
    epidermis_mm: float  # epidermal thickness on the cheeks
    blush: float         # extra blood on the cheeks (x C_h)
    freckles: int        # ephelides (melanin spots), on sun-exposed skin
    lentigines: int      # larger, darker melanin spots
    veins: int           # visible deoxygenated vessels (temples, under the eyes)
    dark_circles: float  # venous blood under the eyes (x C_h)
    n_corneum: float     # refractive index of the stratum corneum
    dryness: float       # 0 smooth .. 1 rough corneum (lowers the specular peak)
    oiliness: float      # sebum coverage scale (0 matte .. 1.6 oily)
    relief_um: float     # depth of the microrelief furrows (um)
    cell_mm: float       # microrelief cell size (mm)
    pore_um: float       # pore depth (um)
    age: float           # 0 .. 1: wrinkle depth
    brow_melanin: float  # hair-fibre melanin of the brows


def _rng(seed: int, part: str) -> np.random.Generator:
    h = int.from_bytes(hashlib.sha256(f"biophysical/{int(seed)}/{part}".encode()).digest()[:8], "little")
    return np.random.default_rng(h)


def sample_params(seed: int, **override) -> BioParams:
    """A subject's parameters, drawn from its seed; keyword overrides (e.g. melanin=0.3, oiliness=0) win."""
    r = _rng(seed, "params")
    tone = r.uniform(0, 1)
    mel = float(0.01 * math.exp(math.log(45.0) * tone))  # log-uniform 0.01 .. 0.45
    p = BioParams(
        melanin=mel,
        eumelanin=float(np.clip(0.55 + 0.4 * tone + r.normal(0, 0.08), 0.3, 0.98)),
        blood=float(r.uniform(0.008, 0.05)),
        oxygenation=float(r.uniform(0.6, 0.9)),
        epidermis_mm=float(r.uniform(0.06, 0.12)),
        blush=float(r.uniform(0.2, 1.5)),
        freckles=int(r.choice([0, 0, 80, 400, 1500]) * (1.0 if tone < 0.5 else 0.2)),
        lentigines=int(r.integers(0, 10)),
        veins=int(r.integers(0, 7)),
        dark_circles=float(r.uniform(0.3, 1.6)),
        n_corneum=float(r.uniform(1.40, 1.48)),
        dryness=float(r.uniform(0.0, 0.8)),
        oiliness=float(math.exp(r.uniform(math.log(0.05), math.log(1.6)))),
        relief_um=float(math.exp(r.uniform(math.log(3.0), math.log(60.0)))),
        cell_mm=float(r.uniform(0.4, 1.2)),
        pore_um=float(r.uniform(10, 80)),
        age=float(r.uniform(0, 1)),
        brow_melanin=float(r.uniform(0.25, 0.6)),
    )
    return replace(p, **override)


# ============================================================================ the face in UV


def uv_grid(n: int) -> tuple[np.ndarray, np.ndarray]:
    """(u, v) [n, n] at texel centres; row 0 is v near 1."""
    c = (np.arange(n) + 0.5) / n
    return np.broadcast_to(c[None, :], (n, n)), np.broadcast_to(1.0 - c[:, None], (n, n))


def _in_polygon(u, v, poly) -> np.ndarray:
    inside = np.zeros(u.shape, bool)
    q = np.roll(poly, -1, 0)
    for (x1, y1), (x2, y2) in zip(poly, q):
        crosses = (y1 > v) != (y2 > v)
        with np.errstate(divide="ignore", invalid="ignore"):
            xc = x1 + (v - y1) * (x2 - x1) / (y2 - y1)
        inside ^= crosses & (u < xc)
    return inside


def _seg_distance(u, v, pts) -> np.ndarray:
    d = np.full(u.shape, np.inf)
    for a, b in zip(pts[:-1], pts[1:]):
        ab = b - a
        t = np.clip(((u - a[0]) * ab[0] + (v - a[1]) * ab[1]) / max(float(ab @ ab), 1e-12), 0, 1)
        d = np.minimum(d, np.hypot(u - a[0] - t * ab[0], v - a[1] - t * ab[1]))
    return d


def _soft_polygon(u, v, poly, edge) -> np.ndarray:
    d = _seg_distance(u, v, np.vstack([poly, poly[:1]]))
    s = np.clip(np.where(_in_polygon(u, v, poly), d, -d) / edge, -10, 10)
    return 1.0 / (1.0 + np.exp(-4.0 * s))


def _ellipse(u, v, c, ru, rv) -> np.ndarray:
    return np.exp(-0.5 * (((u - c[0]) / ru) ** 2 + ((v - c[1]) / rv) ** 2))


@dataclass
class Regions:
    skin: np.ndarray
    lips: np.ndarray
    brows: np.ndarray
    eyelids: np.ndarray
    under_eye: np.ndarray
    cheeks: np.ndarray
    nose: np.ndarray
    forehead: np.ndarray
    chin: np.ndarray
    temples: np.ndarray
    glands: np.ndarray  # relative sebaceous gland density


def regions(landmarks: np.ndarray, n: int) -> Regions:
    L = np.asarray(landmarks, np.float64)
    u, v = uv_grid(n)
    brow_v = L[17:27, 1].max()
    skin = _soft_polygon(u, v, np.vstack([L[0:17], [[L[16, 0] + 0.01, 0.97], [L[0, 0] - 0.01, 0.97]]]), 0.02)
    outer = _soft_polygon(u, v, L[48:60], 0.004)
    mouth = _soft_polygon(u, v, L[60:68], 0.003)
    lips = np.clip(outer - mouth, 0, 1)
    brows = np.zeros((n, n))
    for ids in (slice(17, 22), slice(22, 27)):
        d = _seg_distance(u, v, L[ids] + [0, 0.004])
        brows = np.maximum(brows, np.exp(-0.5 * (d / 0.009) ** 4))
    eyelids = np.zeros((n, n))
    under = np.zeros((n, n))
    for ids in (slice(36, 42), slice(42, 48)):
        e = L[ids]
        c = e.mean(0)
        w = e[:, 0].max() - e[:, 0].min()
        eyelids = np.maximum(eyelids, _ellipse(u, v, c + [0, 0.016], 0.7 * w, 0.014) * (v > c[1]))
        under = np.maximum(under, _ellipse(u, v, c + [0, -0.024], 0.65 * w, 0.013))
    cheeks = np.maximum(_ellipse(u, v, 0.5 * (L[3] + L[31]) + [0.01, 0.03], 0.06, 0.055),
                        _ellipse(u, v, 0.5 * (L[13] + L[35]) + [-0.01, 0.03], 0.06, 0.055))
    nose = _soft_polygon(u, v, np.array([L[27] + [-0.018, 0.0], L[31] + [-0.03, -0.012], L[35] + [0.03, -0.012],
                                         L[27] + [0.018, 0.0]]), 0.02)
    forehead = skin * (1.0 / (1.0 + np.exp(-(v - brow_v - 0.025) / 0.01)))
    chin = _ellipse(u, v, L[8] + [0, 0.05], 0.07, 0.04)
    temples = np.maximum(_ellipse(u, v, [L[0, 0] + 0.03, brow_v + 0.01], 0.03, 0.05),
                         _ellipse(u, v, [L[16, 0] - 0.03, brow_v + 0.01], 0.03, 0.05))
    # relative sebaceous gland density (after Pochi & Strauss 1974's ranking: nose > forehead > chin > cheeks)
    glands = (0.25 + 0.85 * forehead + 1.1 * nose + 0.55 * chin + 0.15 * cheeks) * skin * (1 - lips) * \
        (1 - 0.7 * eyelids) * (1 - 0.8 * brows)
    return Regions(skin, lips, brows, eyelids, under, cheeks, nose, forehead, chin, temples, glands)


# ============================================================================ spatial parts


def band_noise(rng: np.random.Generator, n: int, lo: float, hi: float, aniso: float = 1.0) -> np.ndarray:
    """Unit-variance noise [n, n] whose spectrum is a smooth band from lo to hi cycles per UV unit (white noise
    filtered in Fourier space; `aniso` > 1 stretches features along u). Zero where the band is above Nyquist."""
    white = rng.standard_normal((n, n))
    fy = np.fft.fftfreq(n, 1.0 / n)[:, None]
    fx = np.fft.rfftfreq(n, 1.0 / n)[None, :]
    f = np.hypot(fx * aniso, fy)
    lf = np.log(np.maximum(f, 1e-9))
    w = np.exp(-0.5 * ((lf - 0.5 * (math.log(lo) + math.log(hi))) / max(0.5 * (math.log(hi) - math.log(lo)), 0.3)) ** 2)
    w[0, 0] = 0.0
    x = np.fft.irfft2(np.fft.rfft2(white) * w, s=(n, n))
    s = x.std()
    return x / s if s > 1e-12 else np.zeros((n, n))


def _blur(x: np.ndarray, sigma_texels: float) -> np.ndarray:
    from scipy.ndimage import gaussian_filter

    return gaussian_filter(x, max(sigma_texels, 0.35), mode="nearest")


def spots(rng: np.random.Generator, n: int, density: np.ndarray, count: int, radius_uv: tuple[float, float],
          amp: tuple[float, float]) -> np.ndarray:
    """Sum of round spots [n, n] (peak `amp`, radius in UV) at `count` places drawn with the given density."""
    out = np.zeros((n, n))
    if count <= 0 or density.sum() <= 0:
        return out
    p = density.reshape(-1) / density.sum()
    idx = rng.choice(p.size, size=count, p=p)
    radius = rng.uniform(*radius_uv, count)
    a = rng.uniform(*amp, count)
    edges = np.geomspace(radius_uv[0], radius_uv[1] * 1.0001, 5)
    for lo, hi in zip(edges[:-1], edges[1:]):
        sel = (radius >= lo) & (radius < hi)
        if not sel.any():
            continue
        sig = 0.5 * (lo + hi) * n
        img = np.zeros(n * n)
        np.add.at(img, idx[sel], a[sel])
        # a dot blurred to sigma has peak amp / (2 pi sigma^2): scale so that `amp` is the peak
        out += _blur(img.reshape(n, n), sig) * (2 * math.pi * max(sig, 0.35) ** 2)
    return out


def _vein_map(rng: np.random.Generator, n: int, reg: Regions, count: int) -> np.ndarray:
    """Thin meandering vessels (random walks) starting at the temples and under the eyes."""
    out = np.zeros((n, n))
    if count == 0:
        return out
    start_w = reg.temples + reg.under_eye
    p = start_w.reshape(-1) / start_w.sum()
    for k in range(count):
        i = rng.choice(p.size, p=p)
        y, x = divmod(i, n)
        pos = np.array([(x + 0.5) / n, 1 - (y + 0.5) / n])
        ang = rng.uniform(0, 2 * math.pi)
        pts = [pos]
        for _ in range(40):
            ang += rng.normal(0, 0.25)
            pos = pos + 0.0012 * np.array([math.cos(ang), math.sin(ang)])
            pts.append(pos)
        u, v = uv_grid(n)
        d = _seg_distance(u, v, np.array(pts))
        out = np.maximum(out, np.exp(-0.5 * (d / 0.0012) ** 2) * rng.uniform(0.5, 1.0))
    return out


def furrow_network(rng: np.random.Generator, n: int, cell_uv: float) -> np.ndarray:
    """The microrelief: depth in [0, 1] of a Voronoi furrow network (1 on a cell edge), cells cell_uv across."""
    from scipy.spatial import cKDTree

    count = int(min(4e5, 1.0 / cell_uv ** 2))
    pts = rng.random((count, 2))
    u, v = uv_grid(n)
    q = np.stack([u.reshape(-1), v.reshape(-1)], 1)
    d, _ = cKDTree(pts).query(q, k=2)
    edge = 0.5 * (d[:, 1] - d[:, 0])  # distance to the nearest cell boundary, about
    width = 0.12 * cell_uv
    return np.exp(-0.5 * (edge / width) ** 2).reshape(n, n)


def wrinkles(n: int, landmarks: np.ndarray, reg: Regions, rng: np.random.Generator) -> np.ndarray:
    """Depth profile [n, n] (0..1) of the expression lines."""
    L = np.asarray(landmarks, np.float64)
    u, v = uv_grid(n)
    out = np.zeros((n, n))
    brow_v = L[17:27, 1].max()
    for k in range(int(rng.integers(2, 6))):  # forehead lines
        v0 = brow_v + 0.035 + 0.022 * k + rng.normal(0, 0.003)
        line = v0 + 0.005 * np.sin(2 * math.pi * (u - 0.5) * rng.uniform(1.5, 3.5) + rng.uniform(0, 6))
        out = np.maximum(out, np.exp(-0.5 * ((v - line) / 0.0025) ** 2) * _ellipse(u, v, [0.5, v0], 0.12, 1.0)
                         * reg.forehead)
    for corner, side in ((36, -1), (45, 1)):  # crow's feet: short rays from the outer eye corners
        c = L[corner]
        for a in np.linspace(-0.6, 0.6, int(rng.integers(3, 6))):
            a = a + rng.normal(0, 0.08)
            d = np.array([side * math.cos(a), math.sin(a)])
            pts = np.array([c + 0.012 * d, c + 0.04 * d])
            out = np.maximum(out, np.exp(-0.5 * (_seg_distance(u, v, pts) / 0.002) ** 2))
    for wing, corner, s in ((31, 48, -1), (35, 54, 1)):  # nasolabial folds
        a = L[wing] + [s * 0.02, 0.006]
        b = L[corner] + [s * 0.02, -0.006]
        pts = np.array([a, 0.5 * (a + b) + [s * 0.012, 0], b])
        out = np.maximum(out, 1.6 * np.exp(-0.5 * (_seg_distance(u, v, pts) / 0.004) ** 2))
    for ids in (slice(36, 42), slice(42, 48)):  # under-eye lines
        e = L[ids]
        pts = np.stack([np.linspace(e[:, 0].min(), e[:, 0].max(), 6), e[:, 1].min() - 0.02 - 0.01 *
                        np.sin(np.linspace(0, math.pi, 6))], 1)
        out = np.maximum(out, 0.7 * np.exp(-0.5 * (_seg_distance(u, v, pts) / 0.0018) ** 2))
    return out


def height_to_normals(h_mm: np.ndarray, mm_per_uv: float) -> np.ndarray:
    """Tangent-space unit normals [3, n, n] of a height field in mm (v up, rows top-down)."""
    n = h_mm.shape[-1]
    step = mm_per_uv / n  # mm per texel
    dy_rows, dx = np.gradient(h_mm, step)
    dv = -dy_rows
    nrm = np.stack([-dx, -dv, np.ones_like(dx)])
    return nrm / np.linalg.norm(nrm, axis=0, keepdims=True)


# ============================================================================ the subject


def subject(seed: int, resolution: int = 1024, template=None, params: BioParams | None = None):
    """(Maps, BioParams) of subject `seed` at N x N."""
    import torch

    from ..core.maps import Maps
    from ..core.mesh import load_template

    template = template or load_template()
    p = params or sample_params(seed)
    n = int(resolution)
    L = template.landmark_uvs
    mm_per_uv = FACE_WIDTH_MM / float(np.linalg.norm(L[16] - L[0]))
    reg = regions(L, n)
    face = reg.skin * (1 - reg.lips)

    # ---- chromophore maps
    r = _rng(seed, "melanin")
    c_m = p.melanin * np.exp(0.08 * band_noise(r, n, 3, 12) + 0.05 * band_noise(r, n, 30, 120))
    sun = (reg.nose + 0.8 * reg.cheeks + 0.4 * reg.forehead + 0.05) * face
    c_m = c_m * (1 + 0.25 * sun)  # sun-exposed skin tans
    freck = spots(r, n, sun ** 2, p.freckles, (0.0006, 0.0022), (0.6, 2.0))
    lent = spots(r, n, face, p.lentigines, (0.002, 0.006), (1.5, 4.0))
    c_m = c_m * (1 + freck + lent) * (1 - 0.6 * reg.lips)
    beta = np.clip(p.eumelanin + 0.05 * band_noise(r, n, 4, 16) - 0.15 * np.minimum(freck, 1), 0.05, 1.0)
    c_m = np.clip(c_m, 0.002, 0.6)

    r = _rng(seed, "blood")
    c_h = p.blood * np.exp(0.2 * band_noise(r, n, 4, 20) + 0.08 * band_noise(r, n, 40, 160))
    c_h = c_h * (1 + p.blush * reg.cheeks + 0.6 * reg.nose + 3.0 * reg.lips + 0.5 * reg.eyelids
                 + p.dark_circles * reg.under_eye)
    veins = _vein_map(r, n, reg, p.veins)
    c_h = c_h * (1 + 2.0 * veins)
    gamma = np.clip(p.oxygenation - 0.25 * reg.under_eye * min(p.dark_circles, 1.0) - 0.45 * veins
                    + 0.05 * reg.lips, 0.2, 0.98)
    c_h = np.clip(c_h, 0.001, 0.3)

    d_e = p.epidermis_mm * (1 - 0.3 * reg.eyelids - 0.55 * reg.lips + 0.25 * reg.forehead)
    # hair-fibre melanin in the brows: a dense, eumelanin-rich layer
    brow_hair = reg.brows * np.clip(0.6 + 0.5 * band_noise(_rng(seed, "brows"), n, 60, 240, aniso=0.25), 0, 1)
    c_m = c_m * (1 - brow_hair) + p.brow_melanin * brow_hair
    beta = beta * (1 - brow_hair) + 0.95 * brow_hair
    d_e = d_e * (1 - brow_hair) + 0.3 * brow_hair
    diffuse = np.clip(reflectance_rgb(c_m, beta, c_h, gamma, d_e), 0.003, 0.95)

    # ---- specular
    r = _rng(seed, "specular")
    f0 = ((p.n_corneum - 1) / (p.n_corneum + 1)) ** 2
    s_corneum = f0 / 0.08 * (1 - 0.55 * p.dryness)
    s_film = ((1.48 - 1) / (1.48 + 1)) ** 2 / 0.08 * 1.8  # a smooth film: a taller co-located peak
    # coverage saturates smoothly (a film cannot cover more than the skin)
    cover = 1 - np.exp(-p.oiliness * reg.glands * np.exp(0.3 * band_noise(r, n, 4, 24)))
    moist = reg.lips * 0.6  # the vermilion has no glands, but is moist
    spec = s_corneum * (1 - cover) + s_film * cover
    spec = spec * (1 - moist) + (0.6 * s_film) * moist
    spec = spec * (1 + 0.1 * band_noise(r, n, 80, 300))
    spec = spec * (1 - 0.75 * brow_hair) + 0.08 * brow_hair
    spec = spec * reg.skin + 0.2 * (1 - reg.skin)
    spec = np.clip(spec, 0.05, 1.0)

    # ---- normals: heights in mm
    r = _rng(seed, "relief")
    cell_uv = p.cell_mm / mm_per_uv
    h = -p.relief_um * 1e-3 * furrow_network(r, n, cell_uv) * (1 - 0.7 * reg.lips) * (1 - 0.5 * reg.nose)
    pores = spots(r, n, reg.glands * face, int(9000 * float((reg.glands * face).mean()) * 4),
                  (0.00035, 0.0008), (0.5, 1.0))
    h -= p.pore_um * 1e-3 * np.minimum(pores, 1.5) * (0.4 + 0.6 * np.clip(reg.glands * p.oiliness, 0, 1.5))
    lip_lines = band_noise(r, n, 40, 200, aniso=4.0) * reg.lips
    h += 0.3 * p.relief_um * 1e-3 * lip_lines
    h -= p.age * 0.25 * wrinkles(n, L, reg, r) * (1 - reg.lips)  # up to 0.25 mm deep
    h = h * reg.skin
    normal = height_to_normals(h, mm_per_uv)

    t = lambda a: torch.as_tensor(np.ascontiguousarray(a), dtype=torch.float32)
    maps = Maps(t(diffuse), t(spec[None]), t(normal), torch.full((1, n, n), ROUGHNESS))
    return maps, p


def contact_sheet(path: Path, resolution: int = 192, seeds=None, template=None) -> Path:
    """Columns: subjects from fair to very dark and from matte to oily; rows: diffuse (sRGB), specular, normal."""
    from ..core.fileio import linear_to_srgb, write_image_8bit
    from ..core.mesh import load_template

    template = template or load_template()
    cols = []
    specs = [dict(melanin=0.012, oiliness=0.05, relief_um=3.0, freckles=800),
             dict(melanin=0.03, oiliness=0.3, relief_um=12.0),
             dict(melanin=0.07, oiliness=0.8, relief_um=25.0, age=0.8),
             dict(melanin=0.15, oiliness=1.2, relief_um=40.0),
             dict(melanin=0.26, oiliness=0.4, relief_um=8.0, veins=0),
             dict(melanin=0.40, oiliness=1.6, relief_um=60.0, age=0.6)]
    for k, ov in enumerate(specs):
        s = (seeds or [8000 + j for j in range(len(specs))])[k]
        m, _ = subject(s, resolution, template, sample_params(s, **ov))
        hwc = lambda x: x.numpy().transpose(1, 2, 0)
        cols.append(np.concatenate([hwc(linear_to_srgb(m.diffuse)), np.repeat(hwc(m.specular.clamp(0, 1)), 3, 2),
                                    hwc((m.normal + 1) / 2)], 0))
    write_image_8bit(path, np.concatenate(cols, 1), quality=85)
    return Path(path)


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description="The biophysical OOD skin family: a contact sheet or one subject's maps.")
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
        write_maps(a.out or Path(f"bio_{a.seed}"), maps)
        print(asdict(p))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
