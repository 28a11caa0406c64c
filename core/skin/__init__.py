"""Procedural Light-Stage-like facial reflectance maps (the demo prior's training data and the demo subject).

Real Light Stage scans cannot ship, so the demo prior is trained on, and the
synthetic captures use as ground truth, skin made here: `generate_subject(seed)`
returns `Maps` in the ICT UV layout, placed with the template's 68 Multi-PIE
landmarks.

The model, in one paragraph: per texel, a skin chromophore state (melanin
optical density `mel`, blood `hb`, a yellow "carotene/pheomelanin" term `yel`,
a venous tint) goes through an empirical absorption model, fitted to measured
skin albedos from very light to very dark, to the linear diffuse albedo; hairs
(brows, stubble, lashes) are composited over it. A height field
(pores, a furrow network, wrinkles and folds whose depth grows with age, lip
lines, moles, hair) gives the tangent-space normal, and the specular albedo is a
regional T-zone map modulated by pores, cavities and oil blotches.

Conventions
- Everything is a function of (u, v), never of texel indices: feature sizes,
  landmark placement and the random lattices and dot positions are defined in UV
  units, and a map of N x N texels samples them at the texel centres
  (`maps.uv_grid`: row 0 is the top row, v near 1). Detail finer than a texel is
  band-limited (noise octaves fade out before Nyquist; dots and strokes are
  blurred to at least ~0.6 texel), so a subject at 256 looks like its 4K map
  downsampled.
- Maps as in `core.maps`: diffuse [3, N, N] linear albedo in [0, 1]; specular
  [1, N, N] in [0, 1] (F0 = 0.08 s); normal [3, N, N] unit tangent-space
  (MikkTSpace, OpenGL: +X = increasing u, +Y = increasing v); roughness 0.4.
- The height field `h` is in UV length units; the normal is
  normalize(-dh/du, -dh/dv, 1): on the +u side of a bump the normal leans to +u
  (away from the bump), on the +u side of a pore (a pit) to -u.
- Randomness: every feature draws from its own numpy stream keyed by
  (seed, name), so adding a feature does not change the others, and nothing
  depends on the resolution.

Layout: one module per feature, each a function of the subject's `Canvas`
(canvas.py: resolution, landmark layout, parameters, keyed noise): params
(sampled parameters; the demo and broad variants), colour (chromophores -> albedo), regions (soft masks from
the landmarks), lips, hair (brows, stubble, lashes), spots (freckles, moles,
capillaries), relief (pores, furrows, wrinkles, anatomy), surface (height ->
normal), makeup (broad variant); generator.compose() puts them together. primitives.py holds the
building blocks (noise, dots, strokes, curves).

This package ships in the extension (core/synth.py makes the demo subject's
true maps with it); writing datasets, contact sheets and the make-dataset
command live in training/procedural.py, outside the zip.
"""

from .colour import chromophores_to_albedo
from .generator import Subject, generate, generate_subject
from .params import VARIANTS, Look, SubjectParams, sample_params
from .primitives import fbm, lattice_noise, splat, strokes, voronoi_edges
from .surface import height_to_normal

__all__ = ["VARIANTS", "Look", "SubjectParams", "Subject", "sample_params", "generate", "generate_subject", "height_to_normal",
           "chromophores_to_albedo", "lattice_noise", "fbm", "voronoi_edges", "splat", "strokes"]
