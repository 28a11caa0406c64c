"""A subject's sampled parameters (tone, age, hair, freckles, ...), deterministic per seed.

Two variants: "demo", the distribution the shipped demo prior was trained on
and the demo subject is drawn from (unchanged), and "broad" (issue 9.3, for the
next prior): the demo's parameters redrawn over wider ranges, plus a `Look`
with the axes the demo does not vary (specular level and contrast, normal
detail amplitude and scale, hairline, blemishes, makeup). The broad draws come
from their own random stream, so a demo subject never changes.
"""

from __future__ import annotations

import math
from dataclasses import asdict, dataclass, field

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
    look: Look | None = field(default=None)  # the broad variant's extra axes; None: the demo distribution

    def to_json(self) -> dict:
        d = asdict(self)
        if d["look"] is None:  # demo subjects' params.json as before the broad variant existed
            del d["look"]
        return d


VARIANTS = ("demo", "broad")


@dataclass
class Look:
    """What the broad variant varies beyond the demo's parameters (all applied in generator.compose)."""

    spec_level: float         # the face's median specular albedo after the regional map (about 0.15 .. 0.9)
    spec_contrast: float      # exponent on the specular map's ratio to its median (0.5 flat .. 2.5 contrasty)
    relief: float             # multiplies the height field: the normal detail's amplitude
    detail_freq: float        # cycles per UV unit of an extra band of bumps: the normal detail's scale
    detail_amp: float         # its height amplitude (UV length units)
    hairline: float           # how far scalp hair reaches down the forehead (0: none)
    blemishes: int            # red papules and spots
    foundation: float         # 0..1: evens out the colour variation and mattes the specular
    blush: float              # 0..1: pink tint over the cheeks' flush region
    lipstick: list            # linear RGB
    lipstick_amount: float    # 0: none
    lip_gloss: float          # specular gain on the lips (0: none)


def sample_params(seed: int, variant: str = "demo") -> SubjectParams:
    """Draw a subject's parameters (deterministic for a seed and variant)."""
    if variant not in VARIANTS:
        raise ValueError(f"unknown procedural variant {variant!r}; choose one of {', '.join(VARIANTS)}")
    if variant == "broad":
        return _sample_broad(seed)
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


def _hair_colour(r: np.random.Generator, tone: float) -> list:
    """Any natural hair colour (black, browns, blond, red, grey), weakly tied to the skin tone."""
    k = r.random()
    if k < 0.35 or tone > 0.7 and k < 0.8:
        c = np.array([0.025, 0.020, 0.017]) * r.uniform(0.6, 1.6)
    elif k < 0.62:
        c = np.array([0.10, 0.060, 0.035]) * r.uniform(0.5, 1.4)
    elif k < 0.8:
        c = np.array([0.32, 0.22, 0.12]) * r.uniform(0.6, 1.2)
    elif k < 0.92:
        c = np.array([0.26, 0.09, 0.035]) * r.uniform(0.7, 1.3)
    else:
        c = np.array([0.30, 0.29, 0.28]) * r.uniform(0.6, 1.2)
    return [float(x) for x in c]


def _sample_broad(seed: int) -> SubjectParams:
    """The broad variant: tones uniform over the whole range, wider hair, blemish, specular and relief ranges,
    and makeup on some subjects. Its own stream ("params-broad"): nothing here moves a demo subject."""
    r = feature_rng(seed, "params-broad")
    tone = float(r.uniform(0.0, 1.0))
    mel = 0.1 * (math.exp(tone * math.log(201.0)) - 1.0)
    male = r.random() < 0.5
    masc = float(r.uniform(0.55, 1.0) if male else r.uniform(0.0, 0.45))
    age = float(r.uniform(16, 85))
    wr = float(np.clip((age - 22) / 50, 0, 1) ** 1.2)
    has_stubble = bool(male and r.random() < 0.75)
    makeup = r.random() < (0.55 if not male else 0.1)
    look = Look(
        spec_level=float(np.exp(r.uniform(np.log(0.15), np.log(0.9)))),
        spec_contrast=float(np.exp(r.uniform(np.log(0.5), np.log(2.5)))),
        relief=float(np.exp(r.uniform(np.log(0.5), np.log(3.0)))),
        detail_freq=float(np.exp(r.uniform(np.log(40.0), np.log(400.0)))),
        detail_amp=float(r.uniform(0.0, 1.0) ** 2 * 4e-5),
        hairline=float(r.uniform(0.0, 1.0)) if r.random() < 0.6 else 0.0,
        blemishes=int(r.poisson(r.choice([0.0, 3.0, 15.0, 40.0]))),
        foundation=float(r.uniform(0.2, 0.9)) if makeup else 0.0,
        blush=float(r.uniform(0.0, 0.8)) if makeup and r.random() < 0.6 else 0.0,
        lipstick=[float(x) for x in r.uniform([0.15, 0.01, 0.02], [0.7, 0.25, 0.3])],
        lipstick_amount=float(r.uniform(0.3, 0.95)) if makeup and r.random() < 0.7 else 0.0,
        lip_gloss=float(r.uniform(0.5, 3.0)) if r.random() < 0.3 else 0.0,
    )
    return SubjectParams(
        seed=int(seed), skin_tone=tone, melanin=mel,
        yellowness=float(r.uniform(0.0, 0.5) * (1.0 - 0.4 * tone)),
        blood=float(r.uniform(0.5, 1.6) * (1 + 0.15 * masc)),
        age=age, masculinity=masc, has_stubble=has_stubble,
        stubble_density=float(r.uniform(0.3, 1.6)) if has_stubble else 0.0,
        freckles=float(r.uniform(0.2, 1.3)) if r.random() < (0.6 if tone < 0.35 else 0.15) else 0.0,
        n_moles=int(r.poisson(r.choice([1.0, 4.0, 10.0]))),
        cheek_redness=float(r.uniform(0.0, 1.0) ** 1.2 * 1.3),
        nose_redness=float(r.uniform(0.0, 1.3)),
        under_eye_darkness=float(r.uniform(0.0, 1.4)),
        oiliness=1.0,  # the specular level is the Look's (spec_level)
        pore_strength=float(r.uniform(0.4, 1.8) * (1 + 0.25 * masc) * (1 + 0.3 * wr)),
        brow_density=float(r.uniform(0.2, 1.4)),
        brow_thickness=float(r.uniform(0.55, 1.5) * (1 + 0.2 * masc)),
        hair_color=_hair_colour(r, tone),
        lip_blood=float(r.uniform(1.5, 4.0)),
        lip_melanin=float(r.uniform(0.4, 1.0)),
        wrinkles=wr,
        look=look,
    )
