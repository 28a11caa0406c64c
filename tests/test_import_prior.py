"""`dora import-prior`: WildCap's k-diffusion image_v1 prior, converted safely and reproduced exactly.

The reference is independent of our code: k-diffusion 0.1.1.post1's own
`models/image_v1.py`, `layers.py` and `augmentation.py` (its wheel, installed
with --no-deps by scripts/setup.sh; WildCap vendors a byte-identical
image_v1.py), imported with its heavy dependencies stubbed and without
running the package's __init__, plus a transcription of WildCap's CoordImage,
NeRF embedder and modified Denoiser (run_wildcap.py, utils/embedder.py,
k_diffusion/layers.py). Nothing here downloads anything.
"""

from __future__ import annotations

import importlib.util
import json
import pickle
import sys
import types
from pathlib import Path

import pytest
import torch

from dora_face.core import api
from dora_face.core.cli import main as cli_main
from dora_face.core.errors import DoraError, SettingsError
from dora_face.core.maps import uv_grid

# ----------------------------------------------------------------------------- the reference


def _load_reference():
    """k-diffusion's image_v1 / layers / augmentation modules from the installed wheel, deps stubbed."""
    spec = importlib.util.find_spec("k_diffusion")  # finds the package without executing its __init__
    if spec is None or not spec.submodule_search_locations:
        pytest.fail("k-diffusion is not installed: run `pip install --no-deps k-diffusion==0.1.1.post1` "
                    "(scripts/setup.sh does)")
    root = Path(list(spec.submodule_search_locations)[0])
    names = ["k_diffusion", "k_diffusion.models", "k_diffusion.sampling", "k_diffusion.utils", "k_diffusion.layers",
             "k_diffusion.augmentation", "k_diffusion.models.image_v1", "dctorch", "dctorch.functional", "einops",
             "torchvision", "torchvision.transforms", "torchvision.transforms.functional", "skimage",
             "skimage.transform"]
    saved = {n: sys.modules.get(n) for n in names}

    def stub(name, **attrs):
        m = types.ModuleType(name)
        m.__dict__.update(attrs)
        sys.modules[name] = m
        return m

    try:
        pkg = stub("k_diffusion", __path__=[str(root)])
        models = stub("k_diffusion.models", __path__=[str(root / "models")])
        pkg.models = models
        stub("dctorch", functional=stub("dctorch.functional"))
        stub("einops", rearrange=None, repeat=None)
        tv_f = stub("torchvision.transforms.functional")
        stub("torchvision", transforms=stub("torchvision.transforms", functional=tv_f))
        stub("skimage", transform=stub("skimage.transform"))
        pkg.sampling = stub("k_diffusion.sampling")  # only their SimpleLossDenoiser.loss uses it
        loaded = {}
        for name, rel in (("utils", "utils.py"), ("layers", "layers.py"), ("augmentation", "augmentation.py"),
                          ("models.image_v1", "models/image_v1.py")):
            full = f"k_diffusion.{name}"
            s = importlib.util.spec_from_file_location(full, root / rel)
            mod = importlib.util.module_from_spec(s)
            sys.modules[full] = mod
            s.loader.exec_module(mod)
            setattr(models if name.startswith("models.") else pkg, name.split(".")[-1], mod)
            loaded[name] = mod
        return types.SimpleNamespace(image_v1=loaded["models.image_v1"], layers=loaded["layers"],
                                     augmentation=loaded["augmentation"], utils=loaded["utils"])
    finally:
        for n, m in saved.items():
            if m is None:
                sys.modules.pop(n, None)
            else:
                sys.modules[n] = m


@pytest.fixture(scope="module")
def K():
    return _load_reference()


def _embedder(multires: int):
    """utils/embedder.py get_embedder(multires, input_dims=2), transcribed."""
    fns = [lambda x: x]
    for freq in 2.0 ** torch.linspace(0.0, multires - 1, multires):
        for p_fn in (torch.sin, torch.cos):
            fns.append(lambda x, p_fn=p_fn, freq=freq: p_fn(x * freq))
    return lambda x: torch.cat([fn(x) for fn in fns], -1)


def wildcap_coord_image(cond: dict, uv_size: int) -> torch.Tensor:
    """run_wildcap.py CoordImage(cfg).coord_image[None], transcribed: [1, C, N, N]."""
    xs = torch.arange(uv_size)[None, ...].repeat(uv_size, 1) / uv_size
    ys = torch.arange(uv_size)[..., None].repeat(1, uv_size) / uv_size
    if cond["type"] == "coord":
        c = torch.stack([xs, ys], dim=0)
    else:
        c = torch.stack([xs, ys], dim=-1)
        c = 2 * c - 1
        c = _embedder(cond["pos_enc_freq"])(c)
        c = (c + 1) / 2
        c = c.permute(2, 0, 1).contiguous()
    return (2 * c - 1)[None]


def wildcap_denoise(inner_model, x_input: torch.Tensor, sigma: torch.Tensor, sigma_data: float, data_channel: int = 7):
    """WildCap's k_diffusion/layers.py Denoiser.forward (their one change: c_skip on the data channels only)."""
    c_skip = sigma_data**2 / (sigma**2 + sigma_data**2)
    c_out = sigma * sigma_data / (sigma**2 + sigma_data**2) ** 0.5
    c_in = 1 / (sigma**2 + sigma_data**2) ** 0.5
    c_skip, c_out, c_in = (c[:, None, None, None] for c in (c_skip, c_out, c_in))
    return inner_model(x_input * c_in, sigma) * c_out + x_input[:, :data_channel] * c_skip


def make_reference_model(K, model_cfg: dict, cond_channels: int, seed: int = 0):
    """k-diffusion config.make_model for image_v1 as WildCap changed it (unet_cond_dim = condition channels)."""
    torch.manual_seed(seed)
    inner = K.image_v1.ImageDenoiserModelV1(
        model_cfg["input_channels"], model_cfg["mapping_out"], model_cfg["depths"], model_cfg["channels"],
        model_cfg["self_attn_depths"], None, patch_size=model_cfg.get("patch_size", 1),
        dropout_rate=model_cfg.get("dropout_rate", 0.0),
        mapping_cond_dim=model_cfg.get("mapping_cond_dim", 0) + (9 if model_cfg.get("augment_wrapper", True) else 0),
        unet_cond_dim=cond_channels, cross_cond_dim=0, skip_stages=model_cfg.get("skip_stages", 0),
        has_variance=model_cfg.get("has_variance", False))
    model = K.augmentation.KarrasAugmentWrapper(inner) if model_cfg.get("augment_wrapper", True) else inner
    with torch.no_grad():  # random weights everywhere (k-diffusion zero-initialises proj_out and the AdaGN maps)
        for p in model.parameters():
            p.copy_(torch.randn_like(p) * 0.1)
    return model.eval()


def wildcap_config(cond=None, augment=True, mtype="image_v1") -> dict:
    """A WildCap-like config.json: k-diffusion's image_v1 fields plus their "cond" section."""
    return {
        "model": {"type": mtype, "input_channels": 7, "input_size": [256, 256], "patch_size": 1, "mapping_out": 32,
                  "depths": [1, 1, 1], "channels": [32, 64, 128], "self_attn_depths": [False, False, True],
                  "has_variance": False, "loss_config": "karras", "loss_weighting": "karras", "dropout_rate": 0.0,
                  "augment_wrapper": augment, "augment_prob": 0.0, "sigma_data": 0.5, "sigma_min": 0.002,
                  "sigma_max": 80.0, "sigma_sample_density": {"type": "lognormal", "mean": -1.2, "std": 1.2}},
        "cond": cond or {"type": "posenc", "pos_enc_freq": 4},
        "dataset": {"type": "imagefolder", "location": "data/gauface_uv"},
        "optimizer": {"type": "adamw", "lr": 1e-4, "betas": [0.95, 0.999], "eps": 1e-6, "weight_decay": 1e-3},
        "lr_sched": {"type": "constant", "warmup": 0.0},
        "ema_sched": {"type": "inverse", "power": 0.6667, "max_value": 0.9999},
    }


def write_wildcap_folder(folder: Path, config: dict, model: torch.nn.Module) -> Path:
    """config.json + ckpt.pth in the layout of k-diffusion's train.py save()."""
    folder.mkdir(parents=True, exist_ok=True)
    (folder / "config.json").write_text(json.dumps(config, indent=2))
    opt = torch.optim.AdamW(model.parameters(), lr=1e-4)
    sched = torch.optim.lr_scheduler.LambdaLR(opt, lambda s: 1.0)
    raw = {k: v + 0.01 for k, v in model.state_dict().items()}  # the non-EMA weights differ
    torch.save({"config": config, "model": raw, "model_ema": model.state_dict(), "opt": opt.state_dict(),
                "sched": sched.state_dict(),
                "ema_sched": {"inv_gamma": 1.0, "power": 0.6667, "min_value": 0.0, "max_value": 0.9999,
                              "start_at": 0, "last_epoch": 4321},
                "epoch": 7, "step": 4321, "gns_stats": None, "ema_stats": {"loss": 0.1234},
                "demo_gen": torch.Generator().manual_seed(0).get_state(), "elapsed": 3600.5},
               folder / "ckpt.pth")
    return folder


def cond_dim(cond: dict) -> int:
    return 2 + 4 * cond["pos_enc_freq"] if cond["type"] == "posenc" else 2


# ----------------------------------------------------------------------------- exactness

CASES = [({"type": "posenc", "pos_enc_freq": 4}, True, {}), ({"type": "coord"}, False, {}),
         ({"type": "posenc", "pos_enc_freq": 2}, True, {"patch_size": 2, "has_variance": True})]


@pytest.mark.parametrize("cond,augment,extra", CASES,
                         ids=["posenc+augment-wrapper", "coord+bare-model", "patch2+variance-head"])
def test_converted_prior_matches_kdiffusion_and_wildcap_to_1e5(K, tmp_path, cond, augment, extra):
    from dora_face.core.prior.checkpoint import load_prior
    from dora_face.core.prior.import_prior import import_prior
    from dora_face.core.prior.wildcap import OURS, THEIRS

    config = wildcap_config(cond, augment)
    config["model"].update(extra)
    ref = make_reference_model(K, config["model"], cond_dim(cond))
    src = write_wildcap_folder(tmp_path / "wildcap_model", config, ref)
    n = 128
    out = import_prior(src, tmp_path / "wildcap.safetensors", map_resolution=n)
    prior = load_prior(out)
    assert prior.config.window == 96 and prior.layout["id"] == "wildcap-7ch-v1"

    coord = wildcap_coord_image(cond, n)
    g = torch.Generator().manual_seed(1)
    for (r0, c0, h, w), sigma in (((16, 32, 64, 48), 2.5), ((0, 0, 128, 128), 0.05), ((60, 4, 32, 96), 40.0)):
        x_theirs = torch.randn(2, 7, h, w, generator=g) * sigma + torch.rand(2, 7, h, w, generator=g) * 2 - 1
        sig = torch.tensor([sigma, sigma * 0.7])
        with torch.no_grad():  # (with a variance head, WildCap's Denoiser never asks for it: return_variance=False)
            want = wildcap_denoise(ref, torch.cat([x_theirs, coord[..., r0:r0 + h, c0:c0 + w].expand(2, -1, -1, -1)],
                                                  1), sig, 0.5)
            uv = uv_grid(n, r0, c0, (h, w))[None].expand(2, -1, -1, -1)
            got = prior(x_theirs[:, list(OURS)], sig, uv)[:, list(THEIRS)]
        err = (got - want).abs().max().item()
        assert err < 1e-5, f"window {(r0, c0, h, w)} sigma {sigma}: max |ours - theirs| = {err:.3g}"
        assert want.abs().max() > 0.5  # a real signal, not two zeros


def test_condition_matches_wildcap_coord_image_bit_for_bit():
    from dora_face.core.prior.wildcap import coordinate_image

    for cond in ({"type": "posenc", "pos_enc_freq": 6}, {"type": "coord"}):
        want = wildcap_coord_image(cond, 64)
        got = coordinate_image(uv_grid(64)[None], cond["type"], cond.get("pos_enc_freq", 0), 64)
        assert got.shape == want.shape and (got - want).abs().max().item() < 1e-6


def test_state_dict_loads_strictly_and_a_wrong_one_is_refused(K, tmp_path):
    from dora_face.core.prior.import_prior import import_prior

    config = wildcap_config()
    ref = make_reference_model(K, config["model"], cond_dim(config["cond"]))
    src = write_wildcap_folder(tmp_path / "m", config, ref)
    bad = json.loads((src / "config.json").read_text())
    bad["model"]["depths"] = [1, 2, 1]  # one more block than the weights have
    (src / "config.json").write_text(json.dumps(bad))
    with pytest.raises(DoraError, match=r"do not match.*18 missing \(inner_model\.u_net.*1 unexpected"):
        import_prior(src, tmp_path / "x.safetensors", map_resolution=64)
    assert not (tmp_path / "x.safetensors").exists()


# ----------------------------------------------------------------------------- safety and errors


class _Payload:
    """Unpickling this runs exec(): it writes a marker file."""

    def __init__(self, marker: Path):
        self.marker = marker

    def __reduce__(self):
        return exec, (f"open({str(self.marker)!r}, 'w').write('ran')",)


@pytest.mark.parametrize("kind", ["torch.save zip", "raw pickle"])
def test_malicious_pickle_is_refused_and_runs_nothing(tmp_path, capsys, kind):
    src = tmp_path / "evil"
    src.mkdir()
    (src / "config.json").write_text(json.dumps(wildcap_config()))
    marker = tmp_path / "marker.txt"
    if kind == "raw pickle":
        (src / "ckpt.pth").write_bytes(pickle.dumps({"model_ema": _Payload(marker)}, protocol=2))
    else:
        torch.save({"model_ema": _Payload(marker)}, src / "ckpt.pth")
    rc = cli_main(["import-prior", str(src), "--out", str(tmp_path / "p.safetensors")])
    err = capsys.readouterr().err
    assert rc == 2 and "refused" in err and "arbitrary unpickling" in err and err.count("\n") == 1, err
    assert "Traceback" not in err
    assert not marker.exists() and not (tmp_path / "p.safetensors").exists()
    # the payload is live: an unrestricted load would have run it
    if kind == "torch.save zip":
        torch.load(src / "ckpt.pth", weights_only=False)
        assert marker.read_text() == "ran"


@pytest.mark.parametrize("mtype", ["image_transformer_v2", "guided_diffusion"])
def test_unsupported_model_type_fails_with_a_clear_message(tmp_path, capsys, mtype):
    src = tmp_path / "m"
    src.mkdir()
    (src / "config.json").write_text(json.dumps(wildcap_config(mtype=mtype)))
    (src / "ckpt.pth").write_bytes(b"never read")
    rc = cli_main(["import-prior", str(src), "--out", str(tmp_path / "p.safetensors")])
    err = capsys.readouterr().err
    assert rc == 2 and err.count("\n") == 1 and "Traceback" not in err
    assert f"model type {mtype!r} is not supported" in err and "image_v1" in err and "config.json" in err


@pytest.mark.parametrize("cond,fragment", [({"type": "noise"}, "redrawn at every run"),
                                           ({"type": "posenc"}, "pos_enc_freq")])
def test_unsupported_condition_fails_clearly(cond, fragment):
    from dora_face.core.prior.wildcap import config_from_kdiffusion

    with pytest.raises(SettingsError, match=fragment):
        config_from_kdiffusion(wildcap_config(cond), "config.json")


def test_missing_files_are_one_line_errors(tmp_path, capsys):
    rc = cli_main(["import-prior", str(tmp_path), "--out", str(tmp_path / "p.safetensors")])
    err = capsys.readouterr().err
    assert rc == 2 and "config.json not found" in err and err.count("\n") == 1


# ----------------------------------------------------------------------------- the file and its use


def test_cli_writes_a_self_describing_checkpoint(K, tmp_path, capsys):
    import hashlib

    from dora_face.core.prior.checkpoint import read_metadata
    from dora_face.core.prior.header import describe_prior

    config = wildcap_config()
    ref = make_reference_model(K, config["model"], cond_dim(config["cond"]))
    src = write_wildcap_folder(tmp_path / "m", config, ref)
    out = tmp_path / "wildcap.safetensors"
    assert cli_main(["import-prior", str(src), "--out", str(out)]) == 0
    assert "licence" in capsys.readouterr().out
    info = read_metadata(out)
    c = info["config"]
    assert info["model_type"] == "kdiffusion-image_v1" and c.map_resolution == 1024 and c.window == 768
    assert c.kdiffusion["model"]["channels"] == [32, 64, 128] and c.cond == "posenc" and c.pe_octaves == 4
    assert c.source["checkpoint_sha256"] == hashlib.sha256((src / "ckpt.pth").read_bytes()).hexdigest()
    assert c.source["step"] == 4321 and "GauFace" in info["licence"]
    d = describe_prior(out)  # torch-free, what the Blender preferences show
    assert d["ok"] and "GauFace" in d["licence"] and "image_v1" in d["summary"] and "1024" in d["summary"]


def test_default_tiling_follows_the_prior():
    from dora_face.core.prior.wildcap import ImportedPriorConfig
    from dora_face.core.settings import default_tiling

    c = ImportedPriorConfig(kdiffusion=wildcap_config(), map_resolution=1024, window=768)
    assert default_tiling(1024, "cpu", c) == (1024, 0)  # one window: the whole 1K map
    assert default_tiling(2048, "cpu", c) == (1536 - 2 * 192, 192)  # native 3/4-map windows above it
    assert default_tiling(1024, "cpu") == (256, 32)  # our own prior unchanged


@pytest.mark.parametrize("patch", [None, 32], ids=["native-one-window", "patch-dps"])
def test_dps_runs_end_to_end_with_the_converted_prior(K, tiny_capture_dir, tmp_path, patch):
    from dora_face.core.maps import read_maps
    from dora_face.core.prior.import_prior import import_prior

    config = wildcap_config()
    ref = make_reference_model(K, config["model"], cond_dim(config["cond"]))
    for p in ref.parameters():  # small weights: a tame random prior
        p.data.mul_(0.3)
    src = write_wildcap_folder(tmp_path / "m", config, ref)
    prior = import_prior(src, tmp_path / "wildcap.safetensors", map_resolution=64)
    cfg = api.ReconstructConfig(capture=tiny_capture_dir, out=tmp_path / "out", prior=prior, views=4, steps=2,
                                patch=patch, pad=8 if patch else None, preview_every=1, posterior_samples=1)
    res = api.reconstruct(cfg)
    rep = res.report
    assert rep["prior"]["config"]["model_type"] == "kdiffusion-image_v1"
    assert rep["settings"]["n_patches"] == (1 if patch is None else 4)
    assert rep["settings"]["sigma_max"] == 80.0 and len(rep["loss_curve"]) == 2
    maps = read_maps(res.out_dir)
    assert maps.resolution == 64 and all(torch.isfinite(t).all() for t in (maps.diffuse, maps.specular, maps.normal))


# ----------------------------------------------------------------------------- Blender (real bpy, child process)


def child_preferences_show_and_convert(src: str, converted: str) -> dict:
    import bpy

    import dora_face
    from dora_face.dora_addon import jobs, preferences

    dora_face.register()
    try:
        r = {"operator": hasattr(bpy.types, "DORA_OT_import_prior"), "demo": preferences.prior_info(""),
             "converted": preferences.prior_info(converted),
             "missing": preferences.prior_info("/nonexistent/p.safetensors")}
        out = Path(src).parent / "bg.safetensors"
        job = jobs.start(preferences.import_prior_job(Path(src), out), interactive=False)  # the one runner
        job.wait(120)
        r["job"] = [job.state, job.message, job.last_progress.fraction, out.is_file()]
        # cancellable like every job: cancelled at its first report, before anything is written
        job = preferences.import_prior_job(Path(src), Path(src).parent / "never.safetensors")
        job.cancel()
        jobs.start(job, interactive=False).wait(120)
        r["cancelled"] = [job.state, (Path(src).parent / "never.safetensors").exists()]
        return r
    finally:
        dora_face.unregister()


def test_blender_preferences_show_the_active_prior_and_convert_in_the_background(K, tmp_path):
    sys.path.insert(0, str(Path(__file__).resolve().parent))
    import blender_support as bs

    from dora_face.core.prior.import_prior import import_prior

    config = wildcap_config()
    ref = make_reference_model(K, config["model"], cond_dim(config["cond"]))
    src = write_wildcap_folder(tmp_path / "wildcap_model", config, ref)
    converted = import_prior(src, tmp_path / "wildcap.safetensors")
    r = bs.run_child(__file__, "child_preferences_show_and_convert", tmp_path / "bpy", src=str(src),
                     converted=str(converted))
    assert r["operator"]
    ok, summary, licence = r["converted"]
    assert ok and "k-diffusion image_v1" in summary and "1024^2" in summary and "GauFace" in licence
    assert r["demo"][0] and "demo prior" in r["demo"][1]
    assert not r["missing"][0] and "not found" in r["missing"][1]
    assert r["job"] == ["done", f"converted to {src.parent / 'bg.safetensors'}", 1.0, True]
    assert r["cancelled"] == ["cancelled", False]


def test_checkpointing_and_bf16_weights_keep_the_dps_gradient(K, tmp_path):
    from dora_face.core.prior.checkpoint import load_prior
    from dora_face.core.prior.import_prior import import_prior

    config = wildcap_config()
    ref = make_reference_model(K, config["model"], cond_dim(config["cond"]))
    prior = load_prior(import_prior(write_wildcap_folder(tmp_path / "m", config, ref), tmp_path / "p.safetensors",
                                    map_resolution=64))
    x = torch.randn(2, 7, 32, 32, generator=torch.Generator().manual_seed(0))
    uv = uv_grid(64, 8, 16, 32)[None].expand(2, -1, -1, -1)

    def grad(bf16: bool):
        xx = x.clone().requires_grad_(True)
        with torch.autocast("cpu", dtype=torch.bfloat16, enabled=bf16):
            y = prior(xx, torch.tensor([1.5, 0.3]), uv)
        return torch.autograd.grad(y.square().sum(), xx)[0]

    prior.set_checkpointing(False)
    g_plain = grad(False)
    prior.set_checkpointing(True)
    g_ckpt = grad(False)
    assert (g_plain - g_ckpt).abs().max() < 1e-5 * g_plain.abs().max()
    prior.set_weight_dtype(torch.bfloat16)
    g_bf16 = grad(True)
    rel = ((g_bf16 - g_plain).norm() / g_plain.norm()).item()
    assert rel < 0.05, rel  # bf16 is an approximation, but of the same gradient


def test_eval_prior_refuses_an_imported_prior_clearly(K, tmp_path, capsys):
    from dora_face.core.prior.import_prior import import_prior

    config = wildcap_config()
    ref = make_reference_model(K, config["model"], cond_dim(config["cond"]))
    out = import_prior(write_wildcap_folder(tmp_path / "m", config, ref), tmp_path / "w.safetensors",
                       map_resolution=64)
    rc = cli_main(["eval-prior", str(out)])
    err = capsys.readouterr().err
    assert rc == 2 and "an imported prior" in err and err.count("\n") == 1
