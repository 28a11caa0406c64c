"""What a prior file is, read from its safetensors header alone: no torch, no weights (for the Blender UI).

A safetensors file starts with an 8-byte little-endian header length and a
JSON header whose "__metadata__" holds our string metadata (checkpoint.py).
"""

from __future__ import annotations

import json
import struct
from pathlib import Path
from typing import Any

_MAX_HEADER = 100 * 1024 * 1024  # the format's own limit


def safetensors_metadata(path: str | Path) -> dict[str, str]:
    """The "__metadata__" dict of a safetensors file; ValueError for anything else."""
    with open(path, "rb") as f:
        head = f.read(8)
        if len(head) != 8:
            raise ValueError("too short for a safetensors file")
        (n,) = struct.unpack("<Q", head)
        if n > _MAX_HEADER:
            raise ValueError("not a safetensors file (header length out of range)")
        header = json.loads(f.read(n))
    if not isinstance(header, dict):
        raise ValueError("not a safetensors header")
    return header.get("__metadata__") or {}


def describe_prior(path: str | Path) -> dict[str, Any]:
    """{'ok', 'summary', 'licence', 'model_type'} of a prior checkpoint, for a one-glance status line."""
    path = Path(path)
    try:
        meta = safetensors_metadata(path)
        if meta.get("format") != "dora-prior-v1":
            raise ValueError(f"not a DoRA prior (format {meta.get('format')!r}); convert WildCap's folder with "
                             "`dora import-prior` first")
        cfg = json.loads(meta.get("config", "{}"))
    except (OSError, ValueError) as e:  # json errors are ValueErrors
        return {"ok": False, "summary": f"{path.name}: {e}", "licence": "", "model_type": ""}
    mtype = meta.get("model_type", "dora-unet")
    if mtype == "kdiffusion-image_v1":
        m = cfg.get("kdiffusion", {}).get("model", {})
        summary = (f"{path.name}: imported k-diffusion {m.get('type', '?')} (WildCap), channels "
                   f"{m.get('channels')}, maps {cfg.get('map_resolution')}^2")
        licence = meta.get("licence", cfg.get("licence", ""))
    else:
        summary = (f"{path.name}: DoRA prior '{cfg.get('preset', '?')}', maps {cfg.get('map_resolution')}^2, "
                   f"patches {cfg.get('patch_size')}^2")
        licence = "trained by DoRA Face Capture (see its training data description)"
    return {"ok": True, "summary": summary, "licence": licence, "model_type": mtype}
