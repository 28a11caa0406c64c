"""The landmark layout of the ICT UV tile and the per-subject canvas every feature draws on."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import torch
import torch.nn.functional as F

from ..maps import uv_grid
from .params import SubjectParams
from .primitives import GEOMETRY_RES, fbm, feature_rng


@dataclass
class Layout:
    """Landmark-derived curves and points of the template's UV layout (numpy, UV units)."""

    lm: np.ndarray

    def __post_init__(self):
        lm = self.lm
        self.jaw = lm[0:17]
        self.brows = (lm[17:22], lm[22:27][::-1])          # each ordered tail -> head (towards the nose)
        self.eyes = (lm[36:42], lm[42:48])
        self.eye_c = (lm[36:42].mean(0), lm[42:48].mean(0))
        self.outer_corner = (lm[36], lm[45])
        self.nose_tip = lm[30]
        self.alae = (lm[31], lm[35])
        self.mouth_outer = lm[48:60]
        self.mouth_c = 0.5 * (lm[62] + lm[66])
        self.mouth_corners = (lm[48], lm[54])
        self.upper_lip = lm[48:55]                           # outer contour, corner to corner over the top
        self.lower_lip = np.concatenate([lm[54:60], lm[48:49]])
        self.inner_mid = 0.5 * (lm[60:65] + np.concatenate([lm[60:61], lm[67:63:-1]]))
        self.brow_v = float(lm[17:27, 1].mean())
        self.center_u = float(lm[27:31, 0].mean())

    def jaw_v(self, u: np.ndarray) -> np.ndarray:
        """v of the lower face border per u: the jaw from landmark 4 to 12, continued to the tile's sides below
        the ears (the upper jaw landmarks run up in front of the ears, not across the neck)."""
        j = self.jaw[4:13]
        lo = 0.5 * (self.jaw[3, 1] + self.jaw[4, 1]) - 0.05
        pts = np.concatenate([[[0.0, lo - 0.02], [self.jaw[3, 0] - 0.05, lo]], j,
                              [[self.jaw[13, 0] + 0.05, lo], [1.0, lo - 0.02]]])
        return np.interp(u, pts[:, 0], pts[:, 1])


# ============================================================================ the generator



class Canvas:
    """One subject being drawn: resolution, layout, parameters, and the helpers every feature uses."""

    def __init__(self, n: int, layout: Layout, p: SubjectParams):
        self.n, self.L, self.p, self.seed = n, layout, p, p.seed
        self.ng = min(n, GEOMETRY_RES)
        uv = uv_grid(self.ng)
        self.Ug, self.Vg = uv[0], uv[1]

    def rng(self, name: str) -> np.random.Generator:
        return feature_rng(self.seed, name)

    def up(self, x: torch.Tensor, mode: str = "bilinear") -> torch.Tensor:
        """Geometry-resolution field [ng, ng] -> [n, n]."""
        if x.shape[-1] == self.n:
            return x
        return F.interpolate(x[None, None], size=(self.n, self.n), mode=mode, align_corners=False)[0, 0]

    def noise(self, name, f0, octaves, gain=0.5, aniso=(1.0, 1.0), res=None):
        return fbm(res or self.n, self.seed, name, f0, octaves, gain, aniso=aniso, coarse_res=self.ng)

    def jaw_row(self) -> torch.Tensor:
        """[1, ng] the jaw line's v per geometry column."""
        return torch.from_numpy(self.L.jaw_v(self.Ug[0].numpy().astype(np.float64)).astype(np.float32))[None, :]

