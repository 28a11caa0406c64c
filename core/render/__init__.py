"""The differentiable texture-space renderer R of the paper (Sec. 5.1-5.2), a file a concern:

    pixels.py        PixelSet: the covered pixels of many views, stacked (from core.raster's G-buffers, once)
    model.py         the image formation model (Eq. light_model): flash + Disney BRDF + ambient SH, transfer
    texture.py       mip pyramids and precomputed trilinear lookups (texel index, weight)
    patches.py       MapRenderer (the full map) and PatchRenderer (the paper's patch rendering, affine UV map)
    fused.py         the model with a hand-written backward, in cache-sized blocks over threads, and its dispatch
    numba_kernel.py  the compiled CPU kernel behind the fused path's gradients (numba; optional)

Pipeline: G-buffers -> PixelSet -> mipmapped lookups -> the shading model -> encoded pixel values.

Array conventions
- A material map is a torch tensor `[8, H, W]`: diffuse c (3, linear), specular s (1), tangent-space normal
  t (3, need not be unit), roughness r (1); row 0 is the top of the map (v near 1), see core/maps.py.
- Texel-space coordinates: X = u * N, Y = (1 - v) * N at map resolution N; texel (i, j) covers
  [j, j+1) x [i, i+1).
- Pixel values are `[K, 3]` code values (after the transfer function) for the K pixels of a PixelSet, in
  its order.

The names below are the renderer's public face (`from ..core.render import PixelSet`, `render.shade(...)`).
The fused path's settings (FUSED, SHADE_KERNEL, SHADE_THREADS, SHADE_BLOCK_CPU) are state of render.fused:
set them there.
"""

from .fused import compiled_kernel, shade_fused, shade_sse, shading_geometry, squared_error
from .model import (MATERIAL_CHANNELS, SH_C0, SH_C1, SH_C2, SH_C3, SH_C4, Lights, decode, disney_brdf, encode, shade,
                    sh_basis, softplus_beta)
from .patches import MapRenderer, Patch, PatchRenderer
from .pixels import PixelSet, observed_texels
from .texture import MipSampler, footprint_reach, lod_of, mip_levels_possible, mip_table

__all__ = [
    "MATERIAL_CHANNELS", "SH_C0", "SH_C1", "SH_C2", "SH_C3", "SH_C4", "Lights", "MapRenderer", "MipSampler", "Patch",
    "PatchRenderer", "PixelSet", "compiled_kernel", "decode", "disney_brdf", "encode", "footprint_reach", "lod_of",
    "mip_levels_possible", "mip_table", "observed_texels", "shade", "shade_fused", "shade_sse", "sh_basis",
    "shading_geometry", "softplus_beta", "squared_error",
]
