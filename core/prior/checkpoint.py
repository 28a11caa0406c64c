"""Prior checkpoints: safetensors files that describe themselves, loaded without unpickling.

A prior file `NAME.safetensors` holds the (EMA) weights of `Prior.state_dict()`
and, in its string metadata:

- `format`: "dora-prior-v1"
- `config`: the full `PriorConfig` as JSON (map resolution, patch size,
  channel layout id, condition and PE octaves, sigma_data, template id, sizes,
  training data description)
- `layout`: `core.maps.LAYOUT` as JSON (channels and their scaling)
- `training`: how it was trained (steps, batch, lr, wall time, command), JSON

An imported prior (`dora import-prior`, core.prior.wildcap) is the same
format with `model_type` = "kdiffusion-image_v1" in the metadata: `config`
is then an `ImportedPriorConfig` (their k-diffusion config, condition, map
resolution, native window, layout, source, licence) and the tensors are
k-diffusion's own state dict names. `load_prior` builds whichever the file
says.

Resuming training needs more than the weights: `NAME.train-state.safetensors`
next to it keeps the raw weights, the EMA weights, the AdamW state and the step
(the same format, tensors plus JSON metadata; never a pickle).
"""

from __future__ import annotations

import json
from pathlib import Path
from typing import Any

import torch

from ..settings import DEMO_PRIOR  # one definition, importable without torch
from ..errors import DoraError, describe
from ..fileio import atomic_path
from ..maps import LAYOUT, LAYOUTS
from .config import PriorConfig
from .edm import Prior
from .wildcap import MODEL_TYPE as IMPORTED_TYPE, ImportedPrior, ImportedPriorConfig, load_strict

FORMAT = "dora-prior-v1"
STATE_FORMAT = "dora-prior-train-state-v1"


__all__ = ["Prior", "load_prior", "save_prior", "read_metadata", "DEMO_PRIOR", "train_state_path",
           "save_train_state", "load_train_state"]


def _tensors(sd: dict[str, torch.Tensor], prefix: str = "") -> dict[str, torch.Tensor]:
    return {prefix + k: v.detach().to("cpu").contiguous() for k, v in sd.items()}


def _save(path: Path, tensors: dict[str, torch.Tensor], metadata: dict[str, str]) -> None:
    from safetensors.torch import save_file

    with atomic_path(path) as tmp:
        save_file(tensors, str(tmp), metadata=metadata)


def _open(path: Path, what: str):
    """(tensors on CPU, metadata) of a safetensors file, or a DoraError naming the file."""
    from safetensors import safe_open

    if not path.is_file():
        raise DoraError(f"{path}: {what} not found. Fix: check the path (train one with `dora train-prior`).")
    try:
        with safe_open(str(path), framework="pt", device="cpu") as f:
            meta = f.metadata() or {}
            tensors = {k: f.get_tensor(k) for k in f.keys()}
    except Exception as e:  # safetensors raises several error types for a broken header or file
        raise DoraError(f"{path}: not a valid safetensors {what} ({describe(e)}). "
                        "Fix: re-download or re-train it; pickled .pt/.ckpt files are not accepted.") from None
    return tensors, meta


def save_prior(prior: Prior, path: str | Path, training: dict[str, Any] | None = None,
               dtype: torch.dtype = torch.float32) -> None:
    """Write the prior's weights (as `dtype`) with config, layout and training description, atomically."""
    sd = {k: (v.to(dtype) if v.is_floating_point() else v) for k, v in prior.state_dict().items()}
    meta = {"format": FORMAT, "config": prior.config.to_json(), "layout": json.dumps(LAYOUT),
            "training": json.dumps(training or {}, default=str)}
    _save(Path(path), _tensors(sd), meta)


def save_imported_prior(prior: ImportedPrior, path: str | Path, training: dict[str, Any] | None = None) -> None:
    """Write an imported prior: their state dict names, float32, with its config, layout, source and licence."""
    sd = {k: (v.float() if v.is_floating_point() else v) for k, v in prior.model.state_dict().items()}
    meta = {"format": FORMAT, "model_type": IMPORTED_TYPE, "config": prior.config.to_json(),
            "layout": json.dumps(prior.layout), "training": json.dumps(training or {}, default=str),
            "licence": prior.config.licence, "source": json.dumps(prior.config.source, default=str)}
    _save(Path(path), _tensors(sd), meta)


def read_metadata(path: str | Path) -> dict[str, Any]:
    """{'config': PriorConfig | ImportedPriorConfig, 'layout': dict, 'training': dict, 'model_type': str,
    'licence': str} of a prior file, without building the model."""
    path = Path(path)
    _, meta = _open(path, "prior checkpoint")
    return _parse_meta(path, meta)


def _parse_meta(path: Path, meta: dict[str, str]) -> dict[str, Any]:
    if meta.get("format") != FORMAT:
        raise DoraError(f"{path}: not a DoRA prior (metadata format {meta.get('format')!r}, expected {FORMAT!r}). "
                        "Fix: pass a checkpoint written by `dora train-prior`.")
    model_type = meta.get("model_type", "dora-unet")
    if model_type not in ("dora-unet", IMPORTED_TYPE):
        raise DoraError(f"{path}: model type {model_type!r} is unknown to this version (it knows dora-unet and "
                        f"{IMPORTED_TYPE}). Fix: update DoRA Face Capture.")
    cls = ImportedPriorConfig if model_type == IMPORTED_TYPE else PriorConfig
    try:
        config = cls.from_dict(json.loads(meta["config"]))
        layout = json.loads(meta.get("layout", "{}"))
        training = json.loads(meta.get("training", "{}"))
    except (KeyError, json.JSONDecodeError, TypeError) as e:
        raise DoraError(f"{path}: the checkpoint's config metadata is broken ({e}). Fix: re-train or "
                        "re-import it.") from None
    if model_type == IMPORTED_TYPE and config.layout in LAYOUTS:
        return {"config": config, "layout": layout, "training": training, "model_type": model_type,
                "licence": meta.get("licence", config.licence)}
    if config.layout != LAYOUT["id"]:
        raise DoraError(f"{path}: the prior uses channel layout {config.layout!r}, this version needs "
                        f"{LAYOUT['id']!r}. Fix: use a prior trained by this version of DoRA Face Capture.")
    return {"config": config, "layout": layout, "training": training, "model_type": model_type, "licence": ""}


def load_prior(path: str | Path | None = None, device: str | torch.device = "cpu") -> Prior | ImportedPrior:
    """The prior in `path` (None: the shipped demo prior) in eval mode on `device`, weights float32."""
    path = Path(path) if path is not None else DEMO_PRIOR
    if not path.is_file() and path == DEMO_PRIOR:
        raise DoraError(f"{path}: the demo prior is missing from this installation. Fix: reinstall the "
                        "extension, or train a prior (docs/prior.md) and pass it with --prior.")
    tensors, meta = _open(path, "prior checkpoint")
    info = _parse_meta(path, meta)
    if info["model_type"] == IMPORTED_TYPE:
        prior = ImportedPrior(info["config"])
        load_strict(prior, tensors, path)
        prior.training_info = info["training"]
        prior.source = str(path)
        return prior.to(device).eval().requires_grad_(False)
    prior = Prior(info["config"])
    try:
        prior.load_state_dict({k: v.float() if v.is_floating_point() else v for k, v in tensors.items()},
                              strict=True)
    except RuntimeError as e:
        raise DoraError(f"{path}: the weights do not match the network its config describes ({e}). "
                        "Fix: re-train the prior.") from None
    prior.training_info = info["training"]
    prior.source = str(path)
    return prior.to(device).eval().requires_grad_(False)


# ----------------------------------------------------------------------------- training state


def train_state_path(ckpt: str | Path) -> Path:
    ckpt = Path(ckpt)
    return ckpt.with_name(ckpt.name.removesuffix(".safetensors") + ".train-state.safetensors")


def save_train_state(path: str | Path, model: Prior, ema: Prior, optimizer: torch.optim.Optimizer,
                     step: int, extra: dict[str, Any] | None = None) -> None:
    """Raw + EMA weights, the optimizer state (tensors) and its hyper-parameters (JSON), atomically."""
    tensors = {**_tensors(model.state_dict(), "model."), **_tensors(ema.state_dict(), "ema.")}
    osd = optimizer.state_dict()
    for idx, st in osd["state"].items():
        for k, v in st.items():
            tensors[f"opt.{idx}.{k}"] = torch.as_tensor(v).detach().cpu().contiguous()
    meta = {"format": STATE_FORMAT, "step": str(int(step)), "config": model.config.to_json(),
            "param_groups": json.dumps(osd["param_groups"]), "extra": json.dumps(extra or {}, default=str)}
    _save(Path(path), tensors, meta)


def load_train_state(path: str | Path) -> dict[str, Any]:
    """{'step', 'config', 'model', 'ema', 'optimizer' (a state_dict), 'extra'} from save_train_state's file."""
    path = Path(path)
    tensors, meta = _open(path, "training state")
    if meta.get("format") != STATE_FORMAT:
        raise DoraError(f"{path}: not a DoRA training state (format {meta.get('format')!r}). Fix: resume from a "
                        "checkpoint written by `dora train-prior` (it writes NAME.train-state.safetensors).")
    model = {k[6:]: v for k, v in tensors.items() if k.startswith("model.")}
    ema = {k[4:]: v for k, v in tensors.items() if k.startswith("ema.")}
    state: dict[int, dict[str, torch.Tensor]] = {}
    for k, v in tensors.items():
        if k.startswith("opt."):
            _, idx, name = k.split(".", 2)
            state.setdefault(int(idx), {})[name] = v
    return {"step": int(meta["step"]), "config": PriorConfig.from_dict(json.loads(meta["config"])),
            "model": model, "ema": ema,
            "optimizer": {"state": state, "param_groups": json.loads(meta["param_groups"])},
            "extra": json.loads(meta.get("extra", "{}"))}
