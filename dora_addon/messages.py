"""The core's messages as a Blender user should read them: panel fields instead of CLI flags.

The core speaks the CLI's language ("use --views 6 or fewer", "pass --force");
inside Blender the same setting is a field of the DoRA panel or of the
preferences. FIELD_LABELS is the one mapping from a ReconstructConfig field to
where Blender shows it; `for_blender` applies it, and the operators call it
wherever they report a core error (batch.py keeps the flags: it has them).
"""

from __future__ import annotations

import dataclasses
import re

from ..core.settings import ReconstructConfig

# ReconstructConfig field -> (label, where); "panel" is View3D > Sidebar > DoRA.
FIELD_LABELS: dict[str, tuple[str, str]] = {
    "capture": ("Capture", "panel"),
    "out": ("Output", "panel"),
    "prior": ("Prior", "panel"),
    "method": ("Method", "panel"),
    "guidance": ("Guidance", "panel"),
    "resolution": ("Resolution", "panel"),
    "steps": ("Steps", "panel"),
    "patch": ("Patch", "panel"),
    "pad": ("Pad", "panel"),
    "zeta": ("Zeta'", "panel"),
    "views": ("Views", "panel"),
    "seed": ("Seed", "panel"),
    "force": ("Overwrite", "panel"),
    "force_memory": ("Ignore Memory Estimate", "panel"),
    "device": ("Device", "preferences"),
    "threads": ("CPU Threads", "preferences"),
    "ict_dir": ("ICT Template Folder", "preferences"),
}
# ReconstructConfig fields Blender does not show (the CLI and batch.py have them): their flags stay as they are.
NOT_IN_BLENDER = {"holdout", "no_overlap", "blend", "preview_every", "cache_dir",  # cache: the extension folder
                  # the fidelity levers (docs/reconstruction.md): the panel keeps their defaults
                  "zeta_taper", "warm_start", "posterior_samples", "refine", "refine_coarse",
                  "refine_coarse_specular", "refine_tilt", "fill_below", "normal_band",
                  "prox_iters", "prox_r", "prox_eta"}  # --guidance prox: its own defaults in the panel
# CLI flag (without "--") -> field, and the choices of the fields that have some: read from core/settings.py,
# which generates the CLI's options from the same fields.
FLAG_FIELDS = {(f.metadata.get("flag") or "--" + f.name.replace("_", "-"))[2:]: f.name
               for f in dataclasses.fields(ReconstructConfig)}
ENUM_FLAGS = {flag: tuple(f.metadata["choices"]) for flag, name in FLAG_FIELDS.items()
              for f in dataclasses.fields(ReconstructConfig) if f.name == name and f.metadata.get("choices")}
_VALUE = r"([^\s,;:)]+?)(?=[\s,;:)]|\.(?:\s|$)|$)"


def _field(flag: str) -> str:
    return FLAG_FIELDS.get(flag, flag.replace("-", "_"))


def _label(flag: str) -> tuple[str, str] | None:
    """("'Views'", "") or ("'Device'", " in the add-on preferences") for a CLI flag; None if Blender has none."""
    entry = FIELD_LABELS.get(_field(flag))
    if entry is None:
        return None
    label, where = entry
    return f"'{label}'", (" in the add-on preferences" if where == "preferences" else "")




def for_blender(message: str) -> str:
    """Replace every CLI flag the panel or the preferences has with that field's name. Text in `backticks` (a
    command line quoted verbatim, e.g. the run that holds an output folder) is left as it is."""
    parts = re.split(r"(`[^`]*`)", message)
    return "".join(p if p.startswith("`") and p.endswith("`") and len(p) > 1 else _translate(p) for p in parts)


def _translate(message: str) -> str:

    def set_value(m):
        found = _label(m.group(2))
        if found is None:
            return m.group(0)
        verb = "Set" if m.group(1)[0].isupper() else "set"
        return f"{verb} {found[0]}{found[1]} to {m.group(3)}"

    def with_choice(m):
        found = _label(m.group(1))
        return m.group(0) if found is None else f"{found[0]} = {m.group(2)}{found[1]}"

    def plain(m):
        found = _label(m.group(1))
        return m.group(0) if found is None else found[0] + found[1]

    message = re.sub(r"\bpass --force(?![\w-])", "turn on 'Overwrite'", message)  # not --force-memory
    message = re.sub(r"\b([Uu]se|[Pp]ass)(?: e\.g\.)? --([a-z][a-z-]*) " + _VALUE, set_value, message)
    for flag, choices in ENUM_FLAGS.items():  # "--device cuda was asked for": a flag and its choice
        message = re.sub(rf"(?<![\w-])--({flag}) ({'|'.join(choices)})\b", with_choice, message)
    return re.sub(r"(?<![\w-])--([a-z][a-z-]*)", plain, message)
