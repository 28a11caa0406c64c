"""Prior checkpoints: exact round trip, plain safetensors (no pickle), self-describing, clear errors."""

import json
import pickle
import struct

import pytest
import torch

from dora_face.core.errors import DoraError
from dora_face.core.maps import LAYOUT, uv_grid
from dora_face.core.mesh import ICT_TEMPLATE_ID
from dora_face.core.prior.checkpoint import (DEMO_PRIOR, load_prior, load_train_state, read_metadata, save_prior,
                                             save_train_state)
from dora_face.core.prior.config import get_config
from dora_face.core.prior.edm import Prior


def trained_looking(cfg, seed=0):
    torch.manual_seed(seed)
    p = Prior(cfg)
    with torch.no_grad():
        for t in p.parameters():
            t.add_(torch.randn_like(t) * 0.02)
    return p.eval()


def test_round_trip_is_exact_and_the_file_describes_itself(tmp_path):
    cfg = get_config("tiny", cond="raw_uv", data_description={"subjects": 3})
    p = trained_looking(cfg)
    path = tmp_path / "p.safetensors"
    save_prior(p, path, training={"steps": 12, "lr": 1e-3})
    q = load_prior(path)
    assert q.config == p.config
    sd_p, sd_q = p.state_dict(), q.state_dict()
    assert sd_p.keys() == sd_q.keys()
    assert all(torch.equal(sd_p[k], sd_q[k]) for k in sd_p)
    x = torch.rand(2, 7, 16, 16) * 2 - 1
    uv = uv_grid(128, 10, 20, 16)[None].expand(2, -1, -1, -1)
    with torch.no_grad():
        assert torch.equal(p(x, torch.tensor([0.3, 3.0]), uv), q(x, torch.tensor([0.3, 3.0]), uv))
    meta = read_metadata(path)
    assert meta["training"] == {"steps": 12, "lr": 1e-3} == q.training_info
    c = meta["config"]
    assert (c.map_resolution, c.patch_size, c.layout, c.cond, c.pe_octaves, c.sigma_data, c.template_id) == (
        128, 16, LAYOUT["id"], "raw_uv", 4, 0.5, ICT_TEMPLATE_ID)
    assert meta["layout"] == LAYOUT and c.data_description == {"subjects": 3}
    assert not any(t.requires_grad for t in q.parameters()) and not q.training


def test_file_is_plain_safetensors_and_loads_with_pickle_disabled(tmp_path, monkeypatch):
    p = trained_looking(get_config("tiny"))
    path = tmp_path / "p.safetensors"
    save_prior(p, path)
    raw = path.read_bytes()
    (n,) = struct.unpack("<Q", raw[:8])
    header = json.loads(raw[8:8 + n])  # a JSON header, then raw little-endian tensor bytes
    assert header["__metadata__"]["format"] == "dora-prior-v1"
    assert all(v["dtype"] == "F32" for k, v in header.items() if k != "__metadata__")
    assert b"\x80\x04\x95" not in raw[:8 + n]  # no pickle protocol-4 frame in the header

    def refuse(*a, **k):
        raise AssertionError("unpickling attempted")

    monkeypatch.setattr(pickle, "loads", refuse)
    monkeypatch.setattr(pickle, "load", refuse)
    monkeypatch.setattr(pickle, "Unpickler", refuse)
    monkeypatch.setattr(torch, "load", refuse)
    q = load_prior(path)
    assert all(torch.equal(a, b) for a, b in zip(p.state_dict().values(), q.state_dict().values()))


def test_bf16_storage_halves_the_file_and_loads_as_float32(tmp_path):
    p = trained_looking(get_config("tiny"))
    save_prior(p, tmp_path / "a.safetensors")
    save_prior(p, tmp_path / "b.safetensors", dtype=torch.bfloat16)
    a, b = (tmp_path / "a.safetensors").stat().st_size, (tmp_path / "b.safetensors").stat().st_size
    assert b < 0.6 * a
    q = load_prior(tmp_path / "b.safetensors")
    assert all(t.dtype == torch.float32 for t in q.parameters())
    w = dict(p.named_parameters())["inner.proj_in.weight"]
    assert torch.allclose(dict(q.named_parameters())["inner.proj_in.weight"], w, rtol=1e-2, atol=1e-3)


def test_missing_and_invalid_files_give_clear_errors(tmp_path):
    with pytest.raises(DoraError, match="nope.safetensors: prior checkpoint not found"):
        load_prior(tmp_path / "nope.safetensors")
    junk = tmp_path / "junk.safetensors"
    junk.write_bytes(b"\x01\x02not a safetensors file at all")
    with pytest.raises(DoraError, match="junk.safetensors: not a valid safetensors"):
        load_prior(junk)
    pt = tmp_path / "model.pt"
    torch.save(Prior(get_config("tiny")).state_dict(), pt)
    with pytest.raises(DoraError, match="pickled .pt/.ckpt files are not accepted"):
        load_prior(pt)
    from safetensors.torch import save_file

    other = tmp_path / "other.safetensors"
    save_file({"w": torch.zeros(2)}, str(other), metadata={"format": "something-else"})
    with pytest.raises(DoraError, match="not a DoRA prior"):
        load_prior(other)
    # weights that do not fit the config
    p = Prior(get_config("tiny"))
    sd = {k: v.contiguous() for k, v in p.state_dict().items()}
    sd.pop("inner.proj_in.weight")
    bad = tmp_path / "bad.safetensors"
    save_file(sd, str(bad), metadata={"format": "dora-prior-v1", "config": p.config.to_json()})
    with pytest.raises(DoraError, match="do not match the network"):
        load_prior(bad)
    # another channel layout
    wrong = tmp_path / "layout.safetensors"
    save_prior(Prior(get_config("tiny", layout="someone-elses-v9")), wrong)
    with pytest.raises(DoraError, match="channel layout 'someone-elses-v9'"):
        load_prior(wrong)


def test_training_state_round_trip(tmp_path):
    cfg = get_config("tiny")
    model, ema = trained_looking(cfg, 0).train(), trained_looking(cfg, 1)
    opt = torch.optim.AdamW(model.parameters(), lr=1e-3)
    x = torch.rand(2, 7, 16, 16) * 2 - 1
    uv = uv_grid(128, 0, 0, 16)[None].expand(2, -1, -1, -1)
    for _ in range(2):
        opt.zero_grad()
        model.loss(x, uv, generator=torch.Generator().manual_seed(0)).backward()
        opt.step()
    path = tmp_path / "s.train-state.safetensors"
    save_train_state(path, model, ema, opt, step=2, extra={"elapsed_s": 1.5})
    st = load_train_state(path)
    assert st["step"] == 2 and st["extra"] == {"elapsed_s": 1.5} and st["config"] == cfg
    m2 = Prior(cfg)
    m2.load_state_dict(st["model"])
    opt2 = torch.optim.AdamW(m2.parameters(), lr=1e-3)
    opt2.load_state_dict(st["optimizer"])
    # one more identical step on both gives identical weights
    for m, o in ((model, opt), (m2, opt2)):
        o.zero_grad()
        m.loss(x, uv, generator=torch.Generator().manual_seed(1)).backward()
        o.step()
    assert all(torch.equal(a, b) for a, b in zip(model.state_dict().values(), m2.state_dict().values()))


@pytest.mark.skipif(not DEMO_PRIOR.is_file(), reason="the demo prior has not been trained into this checkout yet")
def test_shipped_demo_prior_loads_and_is_small():
    # (its load time is a benchmark figure, not a test: a timed assertion fails on a loaded machine)
    p = load_prior()
    assert DEMO_PRIOR.stat().st_size <= 25 * 2**20
    c = p.config
    assert (c.map_resolution, c.patch_size, c.cond, c.layout) == (1024, 64, "posenc", LAYOUT["id"])


def test_each_layout_names_its_diffuse_encoding_and_the_code_reads_that_field():
    import pytest

    from dora_face.core.errors import DoraError
    from dora_face.core.maps import LAYOUTS, Maps, diffuse_is_linear, maps_to_model, model_to_maps

    assert {k: diffuse_is_linear(k) for k in LAYOUTS} == {"dora-7ch-v1": False, "wildcap-7ch-v1": True}
    m = Maps.constant(8)
    for k in LAYOUTS:
        back = model_to_maps(maps_to_model(m, k), 0.4, k)
        assert torch.allclose(back.diffuse, m.diffuse, atol=1e-5)  # each encoding undone by its own decoding
    srgb, lin = maps_to_model(m, "dora-7ch-v1")[:3], maps_to_model(m, "wildcap-7ch-v1")[:3]
    assert (srgb > lin).all()  # sRGB encodes a mid grey brighter than linear
    with pytest.raises(DoraError, match="diffuse_encoding"):
        diffuse_is_linear({**LAYOUTS["dora-7ch-v1"], "diffuse_encoding": "gamma 2.2"})
