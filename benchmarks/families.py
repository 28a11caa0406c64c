"""The OOD benchmark's skin families (issue 30, round 2): a registry, their subjects, and their captures.

Three families, each written on its own principles and sources, none sharing code or parameters with the
prior's training generator (core/skin/) or with each other:

- "colorimetric": benchmarks/ood_skin.py (CIELAB base colour and offsets, features, band-limited height
  fields scaled to a target angle);
- "biophysical": benchmarks/skin_biophysical.py (melanin and haemoglobin -> absorption spectra -> two-layer
  Kubelka-Munk -> CIE XYZ -> sRGB; a physical height field);
- "measured": benchmarks/skin_measured.py (per-region tables after Weyrich et al. 2006, per-band texture).

Seeds: each family has DEV seeds (choose defaults on these) and BENCH subjects (report on these, never tune
on them); the two sets are disjoint within and across families. The bench subjects are chosen to span
specular levels from matte to oily and normal detail from almost none to strong.

Leave one family out (docs/reconstruction.md, "The OOD benchmark, round 2"): a default may be chosen on the
dev subjects of two families and is then reported on the bench subjects of the third, each family in turn
(`protocol()`).

Captures are core/synth.py's (a random ICT identity, a phone sweep, the co-located flash and a dim SH
ambient, masks, the writer) with the family's maps as the truth and Gaussian noise of sigma `noise` on the
code values. Beside the truth maps, gt/clean/ holds every frame re-rendered from the true maps under the
true lighting WITHOUT noise (16-bit PNG), the reference for the held-out PSNR against noise-free frames;
the reconstruction never reads gt/.
"""

from __future__ import annotations

import shutil
from dataclasses import asdict, dataclass, field
from pathlib import Path

import numpy as np

from ..core.errors import SettingsError


@dataclass(frozen=True)
class Family:
    name: str
    module: str                     # the generator, benchmarks/<module>.py
    principle: str
    dev_seeds: tuple
    bench: dict = field(default_factory=dict)  # subject name -> (seed, parameter overrides)

    def generator(self):
        import importlib

        return importlib.import_module(f"{__package__}.{self.module}")

    def params(self, seed: int, overrides: dict | None = None):
        g = self.generator()
        ov = dict(overrides or {})
        if self.module == "ood_skin":
            return g.sample_params(seed, ov.pop("tone", None), ov.pop("normal_deg", None))
        return g.sample_params(seed, **ov)

    def maps(self, seed: int, resolution: int, template=None, overrides: dict | None = None):
        """(Maps, params) of one subject."""
        g = self.generator()
        p = self.params(seed, overrides)
        if self.module == "ood_skin":
            return g.ood_subject(seed, resolution, template, params=p)
        return g.subject(seed, resolution, template, params=p)


FAMILIES = {
    "colorimetric": Family(
        "colorimetric", "ood_skin", "CIELAB base colour + feature offsets; height fields scaled to a target angle",
        dev_seeds=tuple(range(500, 510)),
        bench={"ood-light": (9101, {"tone": 0.06, "normal_deg": 1.2}),
               "ood-medium": (9102, {"tone": 0.50, "normal_deg": 3.5}),
               "ood-dark": (9103, {"tone": 0.95, "normal_deg": 0.7})}),
    "biophysical": Family(
        "biophysical", "skin_biophysical",
        "melanin/haemoglobin fractions -> spectra -> two-layer Kubelka-Munk -> XYZ -> sRGB; physical relief",
        dev_seeds=tuple(range(600, 610)),
        bench={
            # fair, matte, almost no normal detail
            "bio-fair": (9201, {"melanin": 0.014, "oiliness": 0.06, "dryness": 0.7, "relief_um": 2.5,
                                "pore_um": 8.0, "age": 0.05, "freckles": 600}),
            # medium, oily, strong relief and wrinkles
            "bio-medium": (9202, {"melanin": 0.09, "oiliness": 1.4, "dryness": 0.1, "relief_um": 50.0,
                                  "pore_um": 70.0, "age": 0.85}),
            # very dark, moderately shiny, moderate relief
            "bio-dark": (9203, {"melanin": 0.38, "oiliness": 0.6, "dryness": 0.3, "relief_um": 15.0,
                                "pore_um": 35.0, "age": 0.4}),
        }),
    "measured": Family(
        "measured", "skin_measured",
        "per-region specular/colour tables after Weyrich et al. 2006 and the ITA scale; per-band texture",
        dev_seeds=tuple(range(700, 710)),
        bench={
            # light, oily T-zone, faint detail
            "meas-light": (9301, {"ita_deg": 50.0, "b_star": 14.0, "spec_level": 0.28, "oil": 1.5,
                                  "detail_um": 2.0}),
            # tan, matte, strong detail, beard shadow
            "meas-tan": (9302, {"ita_deg": 15.0, "b_star": 20.0, "spec_level": 0.1, "oil": 1.0,
                                "detail_um": 35.0, "beard": 0.7}),
            # dark, medium shine, medium detail
            "meas-dark": (9303, {"ita_deg": -40.0, "b_star": 16.0, "spec_level": 0.2, "oil": 1.3,
                                 "detail_um": 10.0, "beard": 0.0}),
        }),
}

# The subject rendered by Cycles with subsurface scattering (reported apart, with the truth's own chi^2 as
# its floor): a biophysical subject, since that family models the light inside the skin.
SSS_SUBJECT = {"bio-sss": ("biophysical", 9204, {"melanin": 0.05, "oiliness": 0.5, "relief_um": 12.0,
                                                  "age": 0.3})}


def bench_subjects() -> dict:
    """name -> (family, seed, overrides) of every bench subject of every family (the SSS one apart)."""
    return {name: (f.name, seed, ov) for f in FAMILIES.values() for name, (seed, ov) in f.bench.items()}


def dev_subjects(family: str) -> dict:
    return {f"{family}-dev{s}": (family, s, {}) for s in FAMILIES[family].dev_seeds}


def protocol() -> list[dict]:
    """Leave one family out: for each family, the families whose dev subjects may choose, and what is reported."""
    names = list(FAMILIES)
    return [{"report": held, "report_subjects": list(FAMILIES[held].bench),
             "choose_on": [f for f in names if f != held],
             "dev_seeds": {f: list(FAMILIES[f].dev_seeds) for f in names if f != held}} for held in names]


def _check_seed_tables() -> None:
    seen: dict = {}
    for f in FAMILIES.values():
        for s in list(f.dev_seeds) + [v[0] for v in f.bench.values()]:
            if s in seen:
                raise AssertionError(f"seed {s} is used twice ({seen[s]} and {f.name})")
            seen[s] = f.name
    for _, s, _ in SSS_SUBJECT.values():
        if s in seen:
            raise AssertionError(f"the SSS subject's seed {s} is used twice")


_check_seed_tables()


def find_subject(name: str) -> tuple[str, int, dict]:
    table = bench_subjects() | SSS_SUBJECT
    if name in table:
        return table[name]
    for fam in FAMILIES:
        if name.startswith(fam + "-dev"):
            try:
                seed = int(name[len(fam) + 4:])
            except ValueError:
                break
            if seed in FAMILIES[fam].dev_seeds:
                return fam, seed, {}
    known = ", ".join(list(table) + [f"{f}-dev<seed>" for f in FAMILIES])
    raise SettingsError(f"unknown OOD subject {name!r}; choose from {known}.")


# ============================================================================ captures


def make_family_capture(out: str | Path, family: str, seed: int, overrides: dict | None = None, views: int = 24,
                        width: int = 640, height: int = 480, map_resolution: int = 1024, noise: float = 0.01,
                        force: bool = False, template=None, clean: bool = True) -> Path:
    """Write a subject's capture folder: frames with Gaussian noise, gt/ maps, gt/ood_params.json and (clean)
    gt/clean/<frame>.png, the noise-free frames. Returns its path."""
    from ..core.fileio import write_json
    from ..core.synth import SynthConfig, make_synthetic_capture

    if family not in FAMILIES:
        raise SettingsError(f"unknown skin family {family!r}; choose from {', '.join(FAMILIES)}.")
    fam = FAMILIES[family]
    out = Path(out)
    cfg = SynthConfig(seed=seed, views=views, width=width, height=height, map_resolution=map_resolution,
                      noise=noise, noise_model="gaussian")
    params = fam.params(seed, overrides)
    texture = lambda tpl, n, s: fam.maps(s, n, tpl, overrides)[0]
    meta = {"texture": f"benchmarks/{fam.module}.py", "family": family, "renderer": "model"}
    make_synthetic_capture(out, cfg, template=template, force=force, texture=texture, extra=meta)
    write_json(out / "gt" / "ood_params.json", {"family": family, "seed": seed, **asdict(params)})
    if clean:
        write_clean_frames(out)
    return out


def write_clean_frames(capture: str | Path) -> list[Path]:
    """gt/clean/<stem>.png (16-bit): every frame re-rendered from gt/ under gt/lighting.json, without noise."""
    from ..core.capture import Lighting, load_capture
    from ..core.fileio import read_json, write_png
    from ..core.maps import read_maps
    from ..core.reconstruct import render_views

    cap = load_capture(capture, require_ict=False)
    gt = read_maps(cap.gt_dir)
    lt = Lighting.from_json(read_json(cap.gt_dir / "lighting.json"))
    d = cap.gt_dir / "clean"
    if d.exists():
        shutil.rmtree(d)
    d.mkdir()
    paths = []
    idx = list(range(len(cap)))
    for k in range(0, len(idx), 6):  # a few views at a time: a 1K map's lookups for 24 views are large
        chunk = idx[k:k + 6]
        for i, img in zip(chunk, render_views(gt, cap, chunk, lt)):
            p = d / (cap.frames[i].image_path.stem + ".png")
            write_png(p, np.clip(img, 0, 1), bits=16)
            paths.append(p)
    return paths


def clean_frame(capture, index: int) -> np.ndarray | None:
    """The noise-free frame [H, W, 3] of a capture (gt/clean), or None when the capture has none."""
    from ..core.fileio import read_image

    if capture.gt_dir is None:
        return None
    p = capture.gt_dir / "clean" / (capture.frames[index].image_path.stem + ".png")
    return read_image(p)[..., :3].astype(np.float64) if p.is_file() else None


def ensure_family_subject(name: str, work: Path, map_resolution: int = 1024, views: int = 24) -> Path:
    """The subject's capture under work/subjects/, made once per (resolution, views) and reused."""
    family, seed, ov = find_subject(name)
    d = Path(work) / "subjects" / f"{name}_{map_resolution}_{views}"
    if (d / "transforms.json").is_file() and (d / "gt" / "clean").is_dir():
        return d
    if d.exists():
        shutil.rmtree(d)
    return make_family_capture(d, family, seed, ov, views=views, map_resolution=map_resolution, force=True)


def main(argv=None) -> int:
    import argparse

    ap = argparse.ArgumentParser(description="Make an OOD family subject's capture (with noise-free frames).")
    ap.add_argument("subject", help="a bench subject (e.g. bio-fair, meas-tan) or <family>-dev<seed>")
    ap.add_argument("--work", type=Path, default=Path("runs/fidelity"))
    ap.add_argument("--map-resolution", type=int, default=1024)
    ap.add_argument("--views", type=int, default=24, help="frames in all (training + held out)")
    a = ap.parse_args(argv)
    print(ensure_family_subject(a.subject, a.work, a.map_resolution, a.views))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
