"""train-prior on a tiny toy dataset: the loss goes down, resume continues, 2 gloo processes stay in sync."""

import csv
import os
import subprocess
import sys
import textwrap
from pathlib import Path

import pytest
import torch
from safetensors.torch import load_file

from dora_face.core.errors import SettingsError
from dora_face.core.prior.checkpoint import load_prior, load_train_state, read_metadata, train_state_path
from dora_face.core.prior.config import get_config
from dora_face.training.dataset import ScanDataset
from dora_face.core.prior.edm import Prior
from dora_face.training.toydata import write_toy_dataset
from dora_face.training.train import TrainOptions, _validation_batch, ema_decay, train, validation_loss


@pytest.fixture(scope="module")
def toy(tmp_path_factory):
    return write_toy_dataset(tmp_path_factory.mktemp("toy"), 4, 128)


def test_a_few_hundred_steps_lower_the_loss(toy, tmp_path):
    out = tmp_path / "tiny.safetensors"
    res = train(TrainOptions(data=toy, out=out, preset="tiny", steps=200, sample_every=100, val_every=100,
                             log_every=10, progress=False, seed=0))
    cfg = res["prior"].config
    data = ScanDataset(toy, cfg)
    vb = _validation_batch(data, 0)
    torch.manual_seed(0)
    before = validation_loss(Prior(cfg), vb, torch.device("cpu"), bf16=True)  # the initial weights (F = 0)
    after = validation_loss(res["prior"], vb, torch.device("cpu"), bf16=True)
    assert after < 0.8 * before, (before, after)
    rows = list(csv.DictReader(open(tmp_path / "tiny.loss.csv")))
    assert [int(r["step"]) for r in rows] == list(range(10, 201, 10))
    first, last = [float(r["loss"]) for r in rows[:3]], [float(r["loss"]) for r in rows[-3:]]
    assert sum(last) < sum(first)
    vals = [float(r["val_loss"]) for r in rows if r["val_loss"]]
    assert len(vals) == 2 and vals[-1] == pytest.approx(after, rel=1e-4)
    assert all(float(r["samples_per_s"]) > 0 for r in rows)
    # the checkpoint holds the EMA weights and describes its training
    p = load_prior(out)
    assert all(torch.equal(a, b) for a, b in zip(p.state_dict().values(), res["prior"].state_dict().values()))
    meta = read_metadata(out)
    assert meta["training"]["step"] == 200 and meta["training"]["batch"] == cfg.batch
    assert meta["config"].data_description["subjects"] == 4
    assert (tmp_path / "tiny.samples.png").is_file()
    assert sorted(f.name for f in (tmp_path / "tiny_samples").iterdir()) == ["step_0000100.png", "step_0000200.png"]


def test_ema_warmup_schedule():
    assert ema_decay(0, 2 / 3, 0.999) == 0.0
    assert ema_decay(7, 2 / 3, 0.999) == pytest.approx(1 - 8 ** (-2 / 3))
    assert ema_decay(10**7, 2 / 3, 0.999) == 0.999


def test_resume_continues_from_the_saved_step(toy, tmp_path):
    out = tmp_path / "a.safetensors"
    train(TrainOptions(data=toy, out=out, preset="tiny", steps=20, sample_every=0, val_every=0, progress=False))
    st = load_train_state(train_state_path(out))
    assert st["step"] == 20 and st["optimizer"]["state"]
    res = train(TrainOptions(data=toy, out=out, preset="tiny", steps=30, sample_every=0, val_every=0,
                             progress=False, resume=out))
    assert res["step"] == 30 and read_metadata(out)["training"]["step"] == 30
    rows = list(csv.DictReader(open(tmp_path / "a.loss.csv")))
    assert [int(r["step"]) for r in rows] == [10, 20, 30]  # the log continues
    # determinism: a second run to step 20 (same seed), resumed to 30, ends with the same weights
    again = tmp_path / "again.safetensors"
    train(TrainOptions(data=toy, out=again, preset="tiny", steps=20, sample_every=0, val_every=0, progress=False))
    res2 = train(TrainOptions(data=toy, out=again, preset="tiny", steps=30, sample_every=0, val_every=0,
                              progress=False, resume=again))
    assert all(torch.equal(a, b) for a, b in zip(res["model"].state_dict().values(),
                                                 res2["model"].state_dict().values()))


def test_init_fine_tunes_from_a_prior(toy, tmp_path):
    base = tmp_path / "base.safetensors"
    first = train(TrainOptions(data=toy, out=base, preset="tiny", steps=60, sample_every=0, val_every=0,
                               progress=False))
    # zero steps from --init writes the prior's own weights back: nothing else is mixed in
    same = tmp_path / "same.safetensors"
    train(TrainOptions(data=toy, out=same, preset="tiny", steps=0, sample_every=0, val_every=0, progress=False,
                       init=base, seed=5))
    assert all(torch.equal(a, b) for a, b in zip(load_prior(same).state_dict().values(),
                                                 first["prior"].state_dict().values()))
    # a fine-tuning run is a new run (step 0, fresh optimizer) that starts where the prior was
    tuned = tmp_path / "tuned.safetensors"
    res = train(TrainOptions(data=toy, out=tuned, preset="tiny", steps=20, sample_every=0, val_every=0,
                             progress=False, init=base, channel_scale="auto"))
    assert res["step"] == 20 and load_train_state(train_state_path(tuned))["step"] == 20
    meta = read_metadata(tuned)
    assert meta["training"]["init"]["file"] == "base.safetensors"
    assert meta["training"]["init"]["training"]["step"] == 60
    assert meta["config"].channel_scale == first["prior"].config.channel_scale  # the prior's space rules
    scratch = train(TrainOptions(data=toy, out=tmp_path / "scratch.safetensors", preset="tiny", steps=20,
                                 sample_every=0, val_every=0, progress=False))
    vb = _validation_batch(ScanDataset(toy, res["prior"].config), 0)
    cpu = torch.device("cpu")
    assert validation_loss(res["prior"], vb, cpu, True) < validation_loss(scratch["prior"], vb, cpu, True)
    with pytest.raises(SettingsError, match="give one"):
        train(TrainOptions(data=toy, out=tmp_path / "x.safetensors", preset="tiny", steps=1, progress=False,
                           init=base, resume=base))


def test_bad_options_are_refused(toy, tmp_path):
    with pytest.raises(SettingsError, match="must end in .safetensors"):
        train(TrainOptions(data=toy, out=tmp_path / "x.pt", preset="tiny", steps=1, progress=False))
    with pytest.raises(SettingsError, match="choose one of"):
        train(TrainOptions(data=toy, out=tmp_path / "x.safetensors", preset="huge", steps=1, progress=False))


WORKER = textwrap.dedent("""
    import os, sys
    import torch
    from safetensors.torch import save_file
    from dora_face.training.train import TrainOptions, train
    data, out = sys.argv[1], sys.argv[2]
    res = train(TrainOptions(data=data, out=out + "/ddp.safetensors", preset="tiny", steps=6, batch=8,
                             log_every=3, sample_every=0, val_every=0, progress=False, bf16=False))
    assert res["world_size"] == 2, res["world_size"]
    sd = {k: v.detach().contiguous() for k, v in res["model"].state_dict().items()}
    save_file(sd, out + f"/rank{os.environ['RANK']}.safetensors")
""")


def test_two_gloo_processes_keep_identical_weights(toy, tmp_path):
    script = tmp_path / "worker.py"
    script.write_text(WORKER)
    env = {**os.environ, "OMP_NUM_THREADS": "1"}
    cmd = [sys.executable, "-m", "torch.distributed.run", "--standalone", "--nproc_per_node=2", str(script),
           str(toy), str(tmp_path)]
    r = subprocess.run(cmd, env=env, capture_output=True, text=True, timeout=120)
    assert r.returncode == 0, r.stderr[-3000:]
    a, b = load_file(tmp_path / "rank0.safetensors"), load_file(tmp_path / "rank1.safetensors")
    assert a.keys() == b.keys()
    assert all(torch.equal(a[k], b[k]) for k in a)
    # and they trained: the weights moved away from the (seeded, identical) initial ones
    torch.manual_seed(0)
    init = Prior(get_config("tiny")).state_dict()
    assert any(not torch.equal(a[k], init[k].contiguous()) for k in a)
    rows = list(csv.DictReader(open(tmp_path / "ddp.loss.csv")))
    assert [int(r["step"]) for r in rows] == [3, 6]
