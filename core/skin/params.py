"""A subject's sampled parameters (tone, age, hair, freckles, ...), deterministic per seed."""

from __future__ import annotations

import math
from dataclasses import asdict, dataclass

import numpy as np

from .primitives import feature_rng


@dataclass
class SubjectParams:
    """The sampled parameters of one subject (written to params.json)."""

    seed: int
    skin_tone: float          # 0 = very light .. 1 = very dark (melanin optical density mapped from it)
    melanin: float            # epidermal melanin optical density (empirical units)
    yellowness: float         # olive/yellow undertone
    blood: float              # baseline dermal blood (relative)
    age: float                # years; drives wrinkle depth, pore size, spots
    masculinity: float        # 0..1: brow thickness, pores, oiliness, beard
    has_stubble: bool
    stubble_density: float
    freckles: float           # 0 = none
    n_moles: int
    cheek_redness: float
    nose_redness: float
    under_eye_darkness: float
    oiliness: float           # specular scale
    pore_strength: float
    brow_density: float
    brow_thickness: float
    hair_color: list          # linear RGB albedo of brow/beard hair
    lip_blood: float
    lip_melanin: float        # lip melanin relative to skin
    wrinkles: float           # 0..1, from age

    def to_json(self) -> dict:
        return asdict(self)


def sample_params(seed: int) -> SubjectParams:
    """Draw a subject's parameters (deterministic for a seed)."""
    r = feature_rng(seed, "params")
    tone = float(r.random() ** 1.25)  # a little more weight on light and medium tones
    mel = 0.1 * (math.exp(tone * math.log(201.0)) - 1.0)
    male = r.random() < 0.5
    masc = float(r.uniform(0.6, 1.0) if male else r.uniform(0.0, 0.4))
    age = float(r.uniform(18, 75))
    wr = float(np.clip((age - 22) / 50, 0, 1) ** 1.2)
    freckle_p = 0.5 if tone < 0.3 else (0.2 if tone < 0.55 else 0.06)
    freckles = float(r.uniform(0.25, 1.0)) if r.random() < freckle_p else 0.0
    has_stubble = bool(male and r.random() < 0.6)
    # hair: darker skin -> darker hair; light skin -> anything from black to blond/red
    hr = r.random()
    if tone > 0.5 or hr < 0.35:
        hair = np.array([0.025, 0.020, 0.017]) * r.uniform(0.7, 1.4)
    elif hr < 0.7:
        hair = np.array([0.10, 0.060, 0.035]) * r.uniform(0.6, 1.3)
    elif hr < 0.88:
        hair = np.array([0.30, 0.21, 0.12]) * r.uniform(0.7, 1.1)
    else:
        hair = np.array([0.26, 0.09, 0.035]) * r.uniform(0.8, 1.2)
    return SubjectParams(
        seed=int(seed), skin_tone=tone, melanin=mel,
        yellowness=float(r.uniform(0.0, 0.35) * (1.0 - 0.5 * tone)),
        blood=float(r.uniform(0.7, 1.35) * (1 + 0.15 * masc)),
        age=age, masculinity=masc, has_stubble=has_stubble,
        stubble_density=float(r.uniform(0.5, 1.0)) if has_stubble else 0.0,
        freckles=freckles, n_moles=int(r.poisson(3.0)),
        cheek_redness=float(r.uniform(0.0, 1.0) ** 1.5),
        nose_redness=float(r.uniform(0.1, 1.0)),
        under_eye_darkness=float(r.uniform(0.2, 1.0)),
        oiliness=float(r.uniform(0.75, 1.25) * (1 + 0.1 * masc)),
        pore_strength=float(r.uniform(0.7, 1.3) * (1 + 0.25 * masc) * (1 + 0.3 * wr)),
        brow_density=float(r.uniform(0.6, 1.0)),
        brow_thickness=float(r.uniform(0.75, 1.05) * (1 + 0.25 * masc)),
        hair_color=[float(x) for x in hair],
        lip_blood=float(r.uniform(2.0, 3.5)),
        lip_melanin=float(r.uniform(0.5, 0.9)),
        wrinkles=wr,
    )
