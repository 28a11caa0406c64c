"""generate(seed): the features composed into one subject's maps."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import torch

from ..errors import SettingsError
from ..maps import DEFAULT_ROUGHNESS, Maps
from ..mesh import Template, load_template
from .canvas import Canvas, Layout
from .colour import chromophores_to_albedo, luminance
from . import makeup
from .hair import beard_mask, brow_hairs, hairline, lash_lines, stubble
from .lips import lip_distance, lip_lines, mouth_line
from .params import SubjectParams, sample_params
from .primitives import ASPECT, TDT, blob, gauss_blur, smoothstep
from .regions import regions
from .relief import anatomy, furrows, pores, wrinkles
from .spots import blemishes, spots
from .surface import height_to_normal

@dataclass
class Subject:
    """A generated subject: its maps, the intermediate fields, and its parameters."""

    maps: Maps
    height: torch.Tensor        # [N, N] UV length units
    melanin: torch.Tensor       # [N, N]
    blood: torch.Tensor         # [N, N]
    params: SubjectParams


def generate_subject(seed: int, resolution: int = 1024, template: Template | None = None,
                     variant: str = "demo") -> Maps:
    """The reflectance maps of procedural subject `seed` at `resolution` (deterministic)."""
    return generate(seed, resolution, template, variant=variant).maps



def generate(seed: int, resolution: int = 1024, template: Template | None = None,
             params: SubjectParams | None = None, variant: str = "demo") -> Subject:
    """Generate subject `seed` with its intermediate fields (see the package docstring).

    `params` overrides the sampled parameters (e.g. to vary one of them); its
    `.seed` keys the random streams. `variant` "broad" draws from the broader
    distribution (params.py); "demo" is the shipped prior's and the demo subject's.
    """
    n = int(resolution)
    if n < 16:
        raise SettingsError(f"resolution {resolution}: procedural maps need at least 16 texels. "
                            "Fix: pass 256 or more.")
    template = template or load_template()
    p = params or sample_params(seed, variant)
    L = Layout(np.asarray(template.landmark_uvs, np.float64))
    return compose(Canvas(n, L, p))


def _broad_specular(cv: Canvas, spec: torch.Tensor, look, reg, lips, a_scalp) -> torch.Tensor:
    """The broad variant's specular: the map's ratio to its median over the face raised to `spec_contrast`,
    scaled to `spec_level`; foundation mattes it, gloss lifts the lips, scalp hair dulls it."""
    face = cv.up((1 - reg["scalp"]) * (1 - reg["neck"]) * (1 - reg["ears"])) > 0.5
    med = float(spec[face].median()) if bool(face.any()) else float(spec.median())
    spec = look.spec_level * (spec / med) ** look.spec_contrast
    spec = spec * (1 - 0.6 * look.foundation) * (1 + look.lip_gloss * lips)
    if a_scalp is not None:
        spec = spec * (1 - 0.5 * a_scalp)
    return spec.clamp(0.02, 1.0)


def compose(cv: Canvas) -> Subject:
    """All features composed into the maps: colour, hair over skin, height -> normal, specular."""
    n, p, L = cv.n, cv.p, cv.L
    look = p.look  # the broad variant's extra axes; None for the demo distribution (every `if look` skipped)
    reg = regions(cv)
    lip_sdf_g = lip_distance(cv)
    lips_g = 1 - smoothstep(-0.002, 0.002, lip_sdf_g)
    lip_sdf = cv.up(lip_sdf_g)
    # vermilion border: sharp on the upper lip, softer on the lower one
    v_rows = 1.0 - (torch.arange(n, dtype=TDT)[:, None] + 0.5) / n
    edge = torch.where(v_rows > float(L.mouth_c[1]), 0.0012, 0.003)
    lips = 1 - ((lip_sdf + edge) / (2 * edge)).clamp(0, 1) ** 2 * (3 - 2 * ((lip_sdf + edge) / (2 * edge)).clamp(0, 1))
    lips_core = 1 - smoothstep(-0.014, 0.0, lip_sdf)

    # ---- regional modulation, combined at the geometry resolution (smooth), then upsampled once
    g = reg
    mel_mod = cv.up(1.0 + 0.12 * g["eyelid"] + 0.2 * g["under_eye"] * p.under_eye_darkness
                      + 0.15 * g["perioral"] * p.skin_tone + 0.08 * g["forehead"] + 0.1 * g["nose"]
                      + 0.06 * g["cheeks"] - 0.06 * g["neck"] + 0.05 * g["ears"])
    hb_mod = cv.up(1.0 + 2.2 * p.cheek_redness * g["flush"] + 1.8 * p.nose_redness * g["nose_tip"]
                     + 0.4 * g["nose"] + 0.8 * g["ears"] + 0.35 * g["chin"] + 0.2 * g["eyelid"]
                     + 0.3 * g["perioral"] - 0.35 * g["neck"] - 0.2 * g["forehead"] - 0.2 * g["scalp"])
    deoxy = cv.up(0.4 * p.under_eye_darkness * g["under_eye"] + 0.1 * g["eyelid"])
    yel_mod = cv.up(1 + 0.3 * g["forehead"] - 0.3 * g["cheeks"])
    spec_base = cv.up(0.27 + 0.16 * g["forehead_c"] + 0.05 * g["forehead"] + 0.17 * g["nose"]
                        + 0.04 * g["cheeks"] + 0.06 * g["chin"] - 0.05 * g["under_eye"] - 0.04 * g["eyelid"]
                        - 0.06 * g["neck"] - 0.05 * g["ears"] - 0.04 * g["scalp"])

    # ---- chromophores
    mel = p.melanin * mel_mod * torch.exp(0.06 * cv.noise("mel-low", 3, 3)
                                          + 0.12 * cv.noise("mel-mottle", 16, 6, gain=0.62)
                                          + 0.07 * cv.noise("mel-fine", 200, 2, gain=0.6, aniso=(1, ASPECT)))
    del mel_mod
    hb = 0.22 * p.blood * hb_mod * torch.exp(0.2 * cv.noise("hb-blotch", 10, 5, gain=0.6)
                                              + 0.12 * cv.noise("hb-fine", 90, 3, gain=0.6))
    del hb_mod
    yel = p.yellowness * (1 + 0.15 * cv.noise("yel", 5, 3)) * yel_mod
    gain, mole_h, mole_c, cap = spots(cv, reg, lips_g)
    mel *= 1 + gain
    hb += 0.6 * p.blood * cap
    del gain, cap
    if look is not None:
        blem_hb, blem_h = blemishes(cv, reg, lips_g, look.blemishes)
        hb += p.blood * blem_hb

    # lips: more blood, their own melanin, paler border and darker corners; lines show slightly
    line_h, line_c = lip_lines(cv)
    mouth = mouth_line(cv)
    lip_var = (1 + 0.06 * cv.noise("lip-var", 25, 4)) * (1 + 0.08 * line_c)
    corners = cv.up(torch.maximum(*(blob(cv.Ug, cv.Vg, mc, (0.04, 0.035)) for mc in L.mouth_corners)))
    # (the lip's thin epidermis shows its blood through dark skin too: more blood for darker tones)
    lip_hb = (0.25 * p.lip_blood * p.blood * (1 + 0.6 * p.skin_tone) * lip_var * (0.75 + 0.35 * lips_core)
              * (1 + 0.4 * mouth))
    lip_mel = p.melanin * p.lip_melanin * (1.2 - 0.35 * lips_core + 0.3 * corners) * lip_var
    hb = hb * (1 - lips) + lips * lip_hb
    mel = mel * (1 - lips) + lips * lip_mel
    del lip_hb, lip_mel, lip_var, corners
    diffuse = chromophores_to_albedo(mel, hb, yel, deoxy)
    del yel, deoxy
    if look is not None and look.foundation > 0:
        face = cv.up((1 - reg["scalp"]) * (1 - reg["neck"]) * (1 - lips_g) * (1 - reg["ears"]))
        diffuse = makeup.foundation(diffuse, look.foundation, face)
    if look is not None and look.blush > 0:
        diffuse = makeup.blush(diffuse, look.blush, cv.up(reg["flush"]))
    if look is not None and look.lipstick_amount > 0:
        diffuse = makeup.lipstick(diffuse, look.lipstick, look.lipstick_amount, lips)

    # ---- surface relief (its cavities show in the albedo too)
    pore_h, pore_cov = pores(cv, reg, lips_g)
    wr_h, wr_cov = wrinkles(cv)

    # ---- hair over skin
    hair = torch.tensor(p.hair_color, dtype=TDT).view(3, 1, 1)
    skin_lum = float(luminance(diffuse[:, ::8, ::8]).median())
    hair_lum = float(luminance(hair)[0, 0])
    if hair_lum > 0.55 * skin_lum:  # hair darker than the skin it grows on
        hair = hair * (0.55 * skin_lum / hair_lum)
    # unpigmented hairs: light grey, but kept within 2x the skin's luminance (a scan's albedo of thin
    # translucent hairs over dark skin stays dark)
    white = torch.tensor([0.40, 0.37, 0.32], dtype=TDT).view(3, 1, 1)
    white = white * min(1.0, 2.0 * skin_lum / float(luminance(white)[0, 0]))
    brow_cov, brow_grey, brow_dens = brow_hairs(cv)
    brow_dens = cv.up(brow_dens).clamp(0, 1)
    beard = beard_mask(cv)
    stub = stubble(cv, beard, lips_g)
    lash = lash_lines(cv)
    a_brow = 1 - torch.exp(-1.8 * brow_cov)
    a_grey = 1 - torch.exp(-1.8 * brow_grey)
    a_stub = 1 - torch.exp(-1.2 * stub)
    # pores show as slightly darker dots (on the nose, sebaceous filaments: darker still)
    diffuse *= ((1 - (0.08 + 0.12 * cv.up(reg["nose"])) * pore_cov) * (1 - 0.05 * wr_cov) * (1 - 0.25 * mouth)
                * (1 - 0.2 * brow_dens))
    if p.has_stubble:  # the shaved beard's grey-blue shadow
        shadow = 0.1 * p.stubble_density * cv.up(beard)
        diffuse = diffuse * (1 - shadow) + shadow * hair * torch.tensor([0.9, 1.0, 1.15]).view(3, 1, 1)
        del shadow
    for a, col in ((a_stub, hair), (0.9 * a_brow, hair), (0.6 * a_grey, white), (0.8 * lash, hair)):
        diffuse = diffuse * (1 - a) + col * a
    del lash
    if look is not None and look.hairline > 0:
        a_scalp = 1 - torch.exp(-1.8 * hairline(cv, look.hairline))
        diffuse = diffuse * (1 - 0.95 * a_scalp) + hair * (0.95 * a_scalp)

    # ---- height and normal
    h = furrows(cv, reg)
    h -= pore_h
    h += wr_h + mole_h + line_h * lips + 1.0e-4 * (brow_cov + brow_grey) + 6e-5 * stub
    del pore_h, wr_h, line_h, brow_cov, brow_grey
    # vermilion border ridge, lip fullness, philtrum columns, mid-frequency undulation
    h += 2e-4 * torch.exp(-(lip_sdf / 0.0025) ** 2) + 4e-4 * lips_core - 3e-4 * mouth
    h += cv.up(anatomy(cv), "bicubic")
    h += 5.0e-4 * cv.noise("undulation", 12, 3, gain=0.5)
    if look is not None:  # the normal detail's amplitude and scale
        h = h * look.relief + blem_h + look.detail_amp * cv.noise("broad-detail", look.detail_freq, 2, gain=0.5)
        if look.hairline > 0:
            h = h + 1.0e-4 * a_scalp
    normal = height_to_normal(h)

    # ---- specular: T-zone high, lips and brows low, pores and creases dark
    spec = spec_base * p.oiliness * torch.exp(0.07 * cv.noise("oil", 20, 5, gain=0.6)
                                              + 0.05 * cv.noise("spec-speck", 300, 2, gain=0.6))
    del spec_base
    spec *= (1 - 0.3 * pore_cov) * (1 - 0.4 * wr_cov) * (1 - 0.5 * a_brow) * (1 - 0.5 * a_grey)
    spec *= (1 - 0.35 * a_stub) * (1 - 0.3 * brow_dens) * (1 - 0.4 * mole_c)
    spec *= 1 - 0.45 * lips * (1 - 0.3 * line_c)
    cav = (h - gauss_blur(h, 0.002 * n)) / 2e-4               # furrows hold less oil
    spec = (spec * (1 + 0.15 * cav.clamp(-2, 1))).clamp(0.02, 1.0)
    if look is not None:
        spec = _broad_specular(cv, spec, look, reg, lips, a_scalp if look.hairline > 0 else None)

    maps = Maps(diffuse.clamp(0, 1).contiguous(), spec[None].contiguous(), normal.contiguous(),
                torch.full((1, n, n), DEFAULT_ROUGHNESS, dtype=TDT))
    return Subject(maps=maps, height=h, melanin=mel, blood=hb, params=p)
