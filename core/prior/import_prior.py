"""`dora import-prior SRC --out PRIOR.safetensors`: a downloaded WildCap prior folder -> our checkpoint, once.

SRC is the folder from the link in WildCap's ENV.md: `config.json` (a
k-diffusion config plus WildCap's "cond" section) and `ckpt.pth` (a k-diffusion
training checkpoint: {"config", "model", "model_ema", "opt", "sched",
"ema_sched", "epoch", "step", ...}). The checkpoint is read with
`torch.load(weights_only=True)`, which builds tensors and plain containers and
refuses any other pickled object, so a malicious file runs nothing. The EMA
weights load strictly into our image_v1 (core.prior.image_v1) and are written
as float32 safetensors whose metadata holds the config, the layout, the
source (file names, sizes, SHA-256, step) and a licence note: a file that
describes itself, taken by `--prior`, batch.py and the Blender preferences.
"""

from __future__ import annotations

import hashlib
import json
import pickle
from pathlib import Path
from typing import Any, Callable

import torch

from ..errors import DoraError, SettingsError
from .wildcap import ImportedPrior, config_from_kdiffusion, load_strict

ProgressFn = Callable[[str, float], None]


def safe_load_checkpoint(path: Path) -> Any:
    """torch.load with weights_only=True; a DoraError (one line) for anything that needs arbitrary unpickling."""
    try:
        return torch.load(path, map_location="cpu", weights_only=True)
    except pickle.UnpicklingError as e:
        detail = " ".join(str(e).split())
        marker = "Unsupported global:"
        if marker in detail:
            detail = detail[detail.index(marker):].split(" This ")[0].split(". ")[0]
        else:
            detail = detail[:160]
        raise DoraError(f"{path}: refused: loading it would need arbitrary unpickling ({detail}), which could run "
                        "code. Fix: use the untouched ckpt.pth from WildCap's download; if you trust a file that "
                        "holds other objects, re-save just its 'model_ema' state dict with torch.save.") from None
    except (RuntimeError, EOFError, OSError, ValueError) as e:
        raise DoraError(f"{path}: not a readable torch checkpoint ({type(e).__name__}: "
                        f"{' '.join(str(e).split())[:160]}). Fix: re-download ckpt.pth.") from None


def _sha256(path: Path) -> str:
    h = hashlib.sha256()
    with open(path, "rb") as f:
        for block in iter(lambda: f.read(1 << 22), b""):
            h.update(block)
    return h.hexdigest()


def read_config(path: Path) -> dict[str, Any]:
    if not path.is_file():
        raise DoraError(f"{path}: config.json not found. Fix: pass the folder downloaded from WildCap's ENV.md link "
                        "(it holds config.json and ckpt.pth).")
    try:
        return json.loads(path.read_text())
    except (json.JSONDecodeError, UnicodeDecodeError) as e:
        raise SettingsError(f"{path}: not valid JSON ({e}). Fix: re-download config.json.") from None


def import_prior(src: str | Path, out: str | Path, map_resolution: int = 1024, window: int | None = None,
                 normal_flip_y: bool = False, progress: ProgressFn | None = None) -> Path:
    """Convert a WildCap prior folder into `out` (safetensors); returns `out`."""
    from .checkpoint import save_imported_prior

    say = progress or (lambda stage, frac: None)
    src, out = Path(src), Path(out)
    if not src.is_dir():
        raise DoraError(f"{src}: not a folder. Fix: pass the downloaded prior folder (config.json + ckpt.pth).")
    if map_resolution < 16 or map_resolution & (map_resolution - 1):
        raise SettingsError(f"--map-resolution must be a power of two >= 16 (got {map_resolution}).")
    if out.suffix != ".safetensors":
        raise SettingsError(f"{out}: the output must end in .safetensors.")
    say("config", 0.0)
    config_path, ckpt_path = src / "config.json", src / "ckpt.pth"
    raw = read_config(config_path)
    # 768 of 1024 is WildCap's crop; at another map resolution the same fraction of the map
    win = window if window is not None else map_resolution * 3 // 4
    cfg = config_from_kdiffusion(raw, str(config_path), map_resolution=map_resolution, window=int(win),
                                 normal_flip_y=bool(normal_flip_y))
    if not ckpt_path.is_file():
        raise DoraError(f"{ckpt_path}: ckpt.pth not found. Fix: download the whole prior folder.")
    say("reading ckpt.pth", 0.1)
    ckpt = safe_load_checkpoint(ckpt_path)
    if not isinstance(ckpt, dict) or "model_ema" not in ckpt:
        keys = sorted(map(str, ckpt)) if isinstance(ckpt, dict) else type(ckpt).__name__
        raise DoraError(f"{ckpt_path}: no 'model_ema' entry (found {keys}). Fix: pass a k-diffusion training "
                        "checkpoint, as WildCap publishes it.")
    sd = ckpt["model_ema"]
    if not isinstance(sd, dict) or not all(torch.is_tensor(v) for v in sd.values()):
        raise DoraError(f"{ckpt_path}: 'model_ema' is not a state dict of tensors. Fix: re-download ckpt.pth.")
    say("building the network", 0.5)
    prior = ImportedPrior(cfg)
    load_strict(prior, sd, ckpt_path)
    say("hashing the source", 0.6)
    cfg.source = {"folder": str(src.resolve()), "config": "config.json", "checkpoint": "ckpt.pth",
                  "checkpoint_bytes": ckpt_path.stat().st_size, "checkpoint_sha256": _sha256(ckpt_path),
                  "config_sha256": _sha256(config_path), "weights": "model_ema",
                  "step": _plain(ckpt.get("step")), "epoch": _plain(ckpt.get("epoch"))}
    say("writing", 0.8)
    training = {"imported_from": "WildCap (github.com/yxuhan/WildCap)", "step": cfg.source["step"],
                "epoch": cfg.source["epoch"], "parameters": prior.n_params()}
    save_imported_prior(prior, out, training)
    say("done", 1.0)
    return out


def _plain(v: Any) -> Any:
    if torch.is_tensor(v) and v.numel() == 1:
        return v.item()
    return v if isinstance(v, (int, float, str, type(None))) else str(v)
