"""The pixels a renderer shades: the covered pixels of many views stacked into one `PixelSet` (from the
G-buffers of core.raster, computed once: the geometry never changes), and which texels they observe.

Texel-space coordinates: X = u * N, Y = (1 - v) * N at map resolution N; texel (i, j) covers [j, j+1) x
[i, i+1); row 0 is the top of the map (v near 1), see core/maps.py.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import torch

@dataclass
class PixelSet:
    """The covered pixels of several views, stacked (K rows), as torch tensors.

    view int64 [K] which view; pix int64 [K] pixel index in that view; X, Y [K]
    texel-space coordinates at resolution 1 (i.e. u and 1 - v; multiply by N);
    rho [K] mip footprint at resolution 1 (texels per pixel = rho * N);
    normal, tangent [K, 3], sign [K], to_cam [K, 3] unit, inv_d2 [K] = 1/|x-o|^2;
    target [K, 3] or None: the frame's code values; mask [K] bool: pixels the loss uses.
    """

    view: torch.Tensor
    pix: torch.Tensor
    X: torch.Tensor
    Y: torch.Tensor
    rho: torch.Tensor
    normal: torch.Tensor
    tangent: torch.Tensor
    sign: torch.Tensor
    to_cam: torch.Tensor
    inv_d2: torch.Tensor
    target: torch.Tensor | None
    mask: torch.Tensor
    sizes: list[tuple[int, int]]  # (height, width) per view

    def __len__(self) -> int:
        return len(self.pix)

    def frame(self) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
        """The MikkTSpace frame (T, B = sign N x T, N), [K, 3] each; B is computed once (geometry is fixed)."""
        b = self.__dict__.get("_bitangent")
        if b is None:
            b = self.sign[:, None] * torch.cross(self.normal, self.tangent, dim=-1)
            self.__dict__["_bitangent"] = b
        return self.tangent, b, self.normal

    @staticmethod
    def from_gbuffers(gbuffers, images: list[np.ndarray] | None = None, masks: list[np.ndarray | None] | None = None,
                      device="cpu", dtype=torch.float32) -> "PixelSet":
        """Stack G-buffers; images ([H, W, 3] code values) give targets, masks restrict the loss."""
        cols: dict[str, list] = {k: [] for k in ("view", "pix", "uv", "rho", "normal", "tangent", "sign", "view_dir",
                                                 "dist", "target", "mask")}
        for i, gb in enumerate(gbuffers):
            k = len(gb)
            cols["view"].append(np.full(k, i, dtype=np.int64))
            cols["pix"].append(gb.pix)
            cols["uv"].append(gb.uv.astype(np.float64))
            rx = np.linalg.norm(gb.duv_dx.astype(np.float64), axis=1)
            ry = np.linalg.norm(gb.duv_dy.astype(np.float64), axis=1)
            cols["rho"].append(np.maximum(rx, ry))
            cols["normal"].append(gb.normal)
            cols["tangent"].append(gb.tangent)
            cols["sign"].append(gb.sign)
            cols["view_dir"].append(gb.view)
            cols["dist"].append(gb.dist.astype(np.float64))
            m = np.ones(k, dtype=bool)
            if masks is not None and masks[i] is not None:
                m &= masks[i].reshape(-1)[gb.pix]
            cols["mask"].append(m)
            if images is not None:
                cols["target"].append(images[i].reshape(-1, 3)[gb.pix])
        cat = {k: np.concatenate(v) for k, v in cols.items() if v}
        t = lambda a, dt=dtype: torch.as_tensor(np.ascontiguousarray(a), dtype=dt, device=device)
        uv = cat["uv"]
        return PixelSet(
            view=t(cat["view"], torch.int64), pix=t(cat["pix"], torch.int64),
            X=t(uv[:, 0], torch.float64), Y=t(1.0 - uv[:, 1], torch.float64), rho=t(cat["rho"], torch.float64),
            normal=t(cat["normal"]), tangent=t(cat["tangent"]), sign=t(cat["sign"]), to_cam=t(cat["view_dir"]),
            inv_d2=t(1.0 / cat["dist"] ** 2),
            target=t(cat["target"]) if "target" in cat else None, mask=t(cat["mask"], torch.bool),
            sizes=[(gb.height, gb.width) for gb in gbuffers],
        )

    def subset(self, idx: torch.Tensor) -> "PixelSet":
        pick = lambda a: None if a is None else a[idx]
        return PixelSet(view=self.view[idx], pix=self.pix[idx], X=self.X[idx], Y=self.Y[idx], rho=self.rho[idx],
                        normal=self.normal[idx], tangent=self.tangent[idx], sign=self.sign[idx],
                        to_cam=self.to_cam[idx], inv_d2=self.inv_d2[idx], target=pick(self.target),
                        mask=self.mask[idx], sizes=self.sizes)

    def to_images(self, values: torch.Tensor, background: float = 0.0) -> list[np.ndarray]:
        """Scatter [K, C] values back to per-view images [H, W, C] (numpy)."""
        v = values.detach().float().cpu().numpy()
        view = self.view.cpu().numpy()
        pix = self.pix.cpu().numpy()
        out = []
        for i, (h, w) in enumerate(self.sizes):
            img = np.full((h * w, v.shape[1]), background, dtype=np.float32)
            sel = view == i
            img[pix[sel]] = v[sel]
            out.append(img.reshape(h, w, -1))
        return out


def observed_texels(px: PixelSet, resolution: int) -> np.ndarray:
    """bool [N, N]: texels that some masked pixel of `px` samples (at its footprint centre). The one definition,
    used by the reconstruction's report and by `dora evaluate`'s map metrics, so the two cannot disagree."""
    m = px.mask
    X = (px.X[m] * resolution).long().clamp(0, resolution - 1)
    Y = (px.Y[m] * resolution).long().clamp(0, resolution - 1)
    out = torch.zeros(resolution * resolution, dtype=torch.bool)
    out[(Y * resolution + X).cpu()] = True
    return out.reshape(resolution, resolution).numpy()
