"""Training the prior: `dora train-prior DATA_DIR --out CKPT` (one process or many, one code path).

    dora train-prior data/procedural --out runs/demo.safetensors --config demo
    torchrun --nproc_per_node=2 -m dora_face.training.train data/procedural --out runs/demo.safetensors

Recipe (k-diffusion's, scaled down): AdamW, linear learning-rate warm-up then
constant, gradient-norm clipping, EMA of the weights with k-diffusion's
EMAWarmup schedule (decay = min(ema_max, 1 - (1 + step)^-ema_power)); the
saved checkpoint holds the EMA weights. bf16 autocast on CPU (AMX) and CUDA;
the EDM preconditioning stays in float32 (edm.Prior).

Under torchrun (WORLD_SIZE > 1) every process trains on its own random crops
with DistributedDataParallel (gloo on CPU, NCCL on CUDA); `--batch` is the
global batch, split evenly. Rank 0 writes everything:

- CKPT (EMA weights + config, atomically) every `--checkpoint-minutes` and at the end,
- CKPT's `.train-state.safetensors` (raw + EMA weights, AdamW state, step) for `--resume`,
- `NAME.loss.csv`: step, training loss (mean over the log interval and the
  processes), validation loss (EMA weights, a fixed batch with fixed sigmas and
  noise, so it is comparable across steps), lr, gradient norm, samples/s,
- `NAME.samples.png` (and `NAME_samples/step_NNNNNNN.png`): samples at the five
  reference UV positions next to real patches from there, every `--sample-every` steps.

Fine-tuning (`--init PRIOR`) is a new run that starts from PRIOR's (EMA) weights
and config instead of random ones: fresh AdamW state, step 0, the warm-up
again; the checkpoint's training description records PRIOR and its training.

Seeding: the initial weights come from `--seed` (or `--init`); each process draws crops and
noise from its own generator seeded by (seed, rank, start step), so a run is
reproducible, and a resumed run is reproducible too (though not bit-identical
to one that was never interrupted).
"""

from __future__ import annotations

import argparse
import copy
import csv
import json
import math
import os
import sys
import time
from dataclasses import dataclass
from pathlib import Path

import torch
import torch.distributed as dist
from torch import nn

from ..core.errors import DoraError, SettingsError
from ..core.prior.checkpoint import load_prior, load_train_state, save_prior, save_train_state, train_state_path
from ..core.prior.config import PRESETS, get_config
from ..core.prior.edm import Prior
from .dataset import ScanDataset, propose_channel_space


@dataclass
class TrainOptions:
    data: Path
    out: Path
    preset: str = "demo"
    steps: int = 10_000
    batch: int | None = None  # global batch; None: the config's
    lr: float | None = None  # None: the config's
    cond: str | None = None  # override the preset's condition (ablations: raw_uv, none)
    overrides: dict | None = None  # any other PriorConfig fields (programmatic use)
    resume: Path | None = None
    init: Path | None = None  # fine-tune: start from this prior's weights (fresh optimizer and step count)
    device: str = "cpu"
    seed: int = 0
    bf16: bool = True
    sample_every: int = 1000  # 0: only at the end
    sample_steps: int = 32
    val_every: int = 250
    log_every: int = 10
    checkpoint_minutes: float = 15.0
    max_minutes: float | None = None  # stop (and save) after this much training wall time
    threads: int | None = None
    progress: bool = True
    # the prior's own per-channel scaling (PriorConfig.channel_scale/center, core.maps.ModelSpace): None or
    # "off": none (LAYOUT as is, the demo prior's); "auto": measured on the data (dataset.propose_channel_space);
    # or 7 comma-separated scales (centers then are the data's channel means, diffuse 0)
    channel_scale: str | None = None


def ema_decay(step: int, power: float, max_value: float) -> float:
    """k-diffusion's EMAWarmup (inv_gamma = 1): 1 - (1 + step)^-power, clamped to [0, max_value]."""
    return min(max_value, max(0.0, 1.0 - (1.0 + step) ** -power))


@torch.no_grad()
def ema_update(ema: nn.Module, model: nn.Module, decay: float) -> None:
    ep, mp = list(ema.parameters()), list(model.parameters())
    torch._foreach_lerp_(ep, mp, 1.0 - decay)
    for eb, mb in zip(ema.buffers(), model.buffers()):
        eb.copy_(mb)


class _Loss(nn.Module):
    """What DistributedDataParallel wraps: its forward is the EDM loss, so DDP's hooks see it."""

    def __init__(self, prior: Prior):
        super().__init__()
        self.prior = prior

    def forward(self, x0, uv, generator=None):
        return self.prior.loss(x0, uv, generator=generator)


def _init_distributed(device: str) -> tuple[int, int, int]:
    world = int(os.environ.get("WORLD_SIZE", "1"))
    local = int(os.environ.get("LOCAL_RANK", "0"))
    if world > 1 and not dist.is_initialized():
        if device == "cuda":
            torch.cuda.set_device(local)
        dist.init_process_group("nccl" if device == "cuda" else "gloo")
    if dist.is_initialized():
        return dist.get_rank(), dist.get_world_size(), local
    return 0, 1, 0


def _validation_batch(data: ScanDataset, seed: int, n: int = 64, n_sigmas: int = 8):
    """A fixed batch with fixed sigmas (quantiles of the training distribution) and fixed noise."""
    g = torch.Generator().manual_seed(seed + 4242)
    x0, uv = data.sample(n, g)
    cfg = data.config
    q = (torch.arange(n_sigmas, dtype=torch.float64) + 0.5) / n_sigmas
    z = math.sqrt(2) * torch.erfinv(2 * q - 1)
    sig = (cfg.p_mean + cfg.p_std * z).exp().float()
    sigma = sig[torch.arange(n) % n_sigmas]
    noise = torch.randn(x0.shape, generator=g)
    return x0, uv, sigma, noise


@torch.no_grad()
def validation_loss(prior: Prior, batch, device, bf16: bool) -> float:
    x0, uv, sigma, noise = (t.to(device) for t in batch)
    was = prior.training
    prior.eval()
    tot = 0.0
    for i in range(0, len(x0), 16):
        with torch.autocast(device.type, dtype=torch.bfloat16, enabled=bf16):
            tot += float(prior.loss(x0[i:i + 16], uv[i:i + 16], sigma=sigma[i:i + 16], noise=noise[i:i + 16])) * len(
                x0[i:i + 16])
    prior.train(was)
    return tot / len(x0)


def _data_description(data: ScanDataset) -> dict:
    desc = dict(data.description)
    desc["folder"] = Path(desc["folder"]).name
    meta = data.root / "dataset.json"  # written by `dora make-dataset` (procedural data), if present
    if meta.is_file():
        try:
            desc["source"] = json.loads(meta.read_text())
        except json.JSONDecodeError:
            pass
    return desc


def _channel_space(spec: str, data: ScanDataset) -> dict:
    """PriorConfig fields for `--channel-scale auto` or `--channel-scale s1,...,s7`."""
    scale, center = propose_channel_space(data)
    if spec != "auto":
        try:
            scale = tuple(float(v) for v in spec.split(","))
        except ValueError:
            scale = ()
        if len(scale) != data.config.channels or not all(math.isfinite(v) and v > 0 for v in scale):
            raise SettingsError(f"--channel-scale {spec}: give 'auto', 'off' or {data.config.channels} "
                                "comma-separated scales > 0 (LAYOUT order: dR,dG,dB,spec,nx,ny,nz).")
    return {"channel_scale": scale, "channel_center": center}


def train(opts: TrainOptions) -> dict:
    """Train (or resume); returns a summary dict (with the modules: "prior" = EMA, "model" = raw weights).

    Rank 0 writes the files described in the module docstring.
    """
    rank, world, local = _init_distributed(opts.device)
    is_main = rank == 0
    if opts.device == "cuda" and not torch.cuda.is_available():
        raise SettingsError("--device cuda: no CUDA device is available. Fix: use --device cpu.")
    device = torch.device(f"cuda:{local}" if opts.device == "cuda" else "cpu")
    if opts.threads:
        torch.set_num_threads(opts.threads)
    out = Path(opts.out)
    if out.suffix != ".safetensors":
        raise SettingsError(f"--out {out}: the checkpoint name must end in .safetensors.")
    stem = out.name.removesuffix(".safetensors")

    state = None
    init = None
    if opts.resume is not None and opts.init is not None:
        raise SettingsError("--resume and --init: give one (--resume continues a run; --init starts a new run "
                            "from a prior's weights).")
    if opts.init is not None:
        init = load_prior(opts.init)
        if not isinstance(init, Prior):
            raise SettingsError(f"--init {opts.init}: an imported prior cannot be fine-tuned here (its network is "
                                "k-diffusion's). Fix: pass a prior written by `dora train-prior`.")
        config = init.config
        ignored = [f"--cond {opts.cond}"] * bool(opts.cond and opts.cond != config.cond) + \
            [f"--config {opts.preset}"] * (opts.preset != config.preset and opts.preset != "demo") + \
            [f"--channel-scale {opts.channel_scale}"] * (opts.channel_scale not in (None, "off"))
        if ignored and is_main:
            print(f"train-prior: fine-tuning a {config.preset} prior (cond={config.cond}); ignoring "
                  f"{', '.join(ignored)}", file=sys.stderr)
    elif opts.resume is not None:
        state = load_train_state(train_state_path(opts.resume))
        config = state["config"]
        ignored = [f"--cond {opts.cond}"] * bool(opts.cond and opts.cond != config.cond) + \
            [f"--config {opts.preset}"] * (opts.preset != config.preset and opts.preset != "demo")
        if ignored and is_main:
            print(f"train-prior: resuming a {config.preset} prior (cond={config.cond}); ignoring {', '.join(ignored)}",
                  file=sys.stderr)
    else:
        if opts.preset not in PRESETS:
            raise SettingsError(f"--config {opts.preset!r}: choose one of {', '.join(PRESETS)}.")
        config = get_config(opts.preset, **({"cond": opts.cond} if opts.cond else {}), **(opts.overrides or {}))
    batch = opts.batch or config.batch
    lr = opts.lr or config.lr
    if batch % world:
        raise SettingsError(f"--batch {batch} must be divisible by the number of processes ({world}).")
    local_batch = batch // world

    data = ScanDataset(opts.data, config, progress=is_main and opts.progress)
    if state is None and init is None and opts.channel_scale not in (None, "off"):
        config = config.replace(**_channel_space(opts.channel_scale, data))
        data.use_config(config)
        if is_main:
            print(f"train-prior: channel scale {list(config.channel_scale)}, center {list(config.channel_center)}",
                  file=sys.stderr)
    config = config.replace(data_description=_data_description(data))

    torch.manual_seed(opts.seed)  # identical initial weights on every rank (DDP also broadcasts them)
    model = Prior(config).to(device)
    ema = copy.deepcopy(model).requires_grad_(False)
    opt = torch.optim.AdamW(model.parameters(), lr=lr, betas=config.betas, eps=1e-6,
                            weight_decay=config.weight_decay)
    start, elapsed0, samples0 = 0, 0.0, 0
    if state is not None:
        model.load_state_dict(state["model"])
        ema.load_state_dict(state["ema"])
        opt.load_state_dict(state["optimizer"])
        start = state["step"]
        elapsed0 = float(state["extra"].get("elapsed_s", 0.0))
        samples0 = int(state["extra"].get("samples_seen", 0))
    elif init is not None:
        model.load_state_dict(init.state_dict())
        ema.load_state_dict(init.state_dict())
    net: nn.Module = _Loss(model)
    if world > 1:
        net = nn.parallel.DistributedDataParallel(net, device_ids=[local] if device.type == "cuda" else None)

    seed_r = (opts.seed * 1_000_003 + rank * 7919 + start) % (2**63)
    gen = torch.Generator().manual_seed(seed_r)
    noise_gen = torch.Generator(device).manual_seed(seed_r + 1)
    val_batch = _validation_batch(data, opts.seed) if is_main else None

    log_path = out.with_name(stem + ".loss.csv")
    grid_dir = out.with_name(stem + "_samples")
    fields = ["step", "loss", "val_loss", "lr", "grad_norm", "samples_per_s", "elapsed_s", "ema_decay"]
    log_file = writer = None
    if is_main:
        out.parent.mkdir(parents=True, exist_ok=True)
        new = state is None or not log_path.is_file()
        log_file = open(log_path, "w" if new else "a", newline="")
        writer = csv.DictWriter(log_file, fieldnames=fields)
        if new:
            writer.writeheader()

    bar = None
    if is_main and opts.progress:
        from tqdm import tqdm

        bar = tqdm(total=opts.steps, initial=start, unit="step", dynamic_ncols=True, desc="train-prior")

    summary = {"world_size": world, "batch": batch, "lr": lr, "bf16": opts.bf16, "device": device.type,
               "seed": opts.seed, "steps_target": opts.steps, "params": model.n_params(),
               "command": " ".join([Path(sys.argv[0]).name] + sys.argv[1:]), "torch": torch.__version__}
    if init is not None:  # what it was fine-tuned from: that prior's file and its own training description
        summary["init"] = {"file": Path(opts.init).name, "training": init.training_info,
                           "data": init.config.data_description}
    t_start = time.perf_counter()
    t_ckpt = t_start
    t_log, n_log, loss_sum, gnorm = t_start, 0, 0.0, 0.0
    last = {"loss": float("nan"), "val_loss": float("nan")}
    step = start
    smooth = None

    def elapsed() -> float:
        return elapsed0 + time.perf_counter() - t_start

    def save(final: bool = False) -> None:
        info = {**summary, "step": step, "elapsed_s": round(elapsed(), 1),
                "samples_seen": samples0 + (step - start) * batch, "loss": last["loss"],
                "val_loss": last["val_loss"], "ema_decay": ema_decay(step, config.ema_power, config.ema_max)}
        save_prior(ema, out, training=info)
        save_train_state(train_state_path(out), model, ema, opt, step,
                         extra={"elapsed_s": info["elapsed_s"], "samples_seen": info["samples_seen"]})
        if bar is not None:
            bar.write(f"step {step}: saved {out}" + (" (final)" if final else ""))

    def grid() -> None:
        from .prior_eval import real_regions, sample_regions, write_grid

        samples = sample_regions(ema, 4, seed=opts.seed, steps=opts.sample_steps, bf16=opts.bf16)
        real = real_regions(data, subjects=range(min(4, len(data))))
        write_grid(out.with_name(stem + ".samples.png"), samples, real)
        write_grid(grid_dir / f"step_{step:07d}.png", samples, real)

    try:
        model.train()
        while step < opts.steps:
            cur_lr = lr * min(1.0, (step + 1) / max(1, config.warmup_steps))
            for g in opt.param_groups:
                g["lr"] = cur_lr
            x0, uv = data.sample(local_batch, gen)
            x0, uv = x0.to(device, non_blocking=True), uv.to(device, non_blocking=True)
            with torch.autocast(device.type, dtype=torch.bfloat16, enabled=opts.bf16):
                loss = net(x0, uv, noise_gen)
            opt.zero_grad(set_to_none=True)
            loss.backward()
            gn = torch.nn.utils.clip_grad_norm_(model.parameters(), config.grad_clip)
            opt.step()
            ema_update(ema, model, ema_decay(step, config.ema_power, config.ema_max))
            step += 1
            loss_sum += float(loss.detach())
            gnorm += float(gn)
            n_log += 1

            if step % opts.log_every == 0 or step == opts.steps:
                stop = float(opts.max_minutes is not None and is_main and elapsed() > opts.max_minutes * 60)
                t = torch.tensor([loss_sum, gnorm, float(n_log), stop], dtype=torch.float64)
                if world > 1:
                    dist.all_reduce(t)  # sums over ranks; also carries rank 0's stop decision
                now = time.perf_counter()
                sps = t[2].item() / world * batch / max(now - t_log, 1e-9)
                last["loss"] = t[0].item() / t[2].item()
                row = {"step": step, "loss": f"{last['loss']:.5f}", "val_loss": "", "lr": f"{cur_lr:.3g}",
                       "grad_norm": f"{t[1].item() / t[2].item():.4f}", "samples_per_s": f"{sps:.1f}",
                       "elapsed_s": f"{elapsed():.1f}",
                       "ema_decay": f"{ema_decay(step, config.ema_power, config.ema_max):.5f}"}
                if is_main:
                    if opts.val_every and (step % opts.val_every == 0 or step == opts.steps):
                        last["val_loss"] = validation_loss(ema, val_batch, device, opts.bf16)
                        row["val_loss"] = f"{last['val_loss']:.5f}"
                    writer.writerow(row)
                    log_file.flush()
                    smooth = last["loss"] if smooth is None else 0.9 * smooth + 0.1 * last["loss"]
                    if bar is not None:
                        bar.set_postfix(loss=f"{smooth:.4f}", val=f"{last['val_loss']:.4f}", sps=f"{sps:.1f}")
                        bar.update(n_log)
                t_log, n_log, loss_sum, gnorm = now, 0, 0.0, 0.0
                if t[3].item() > 0:
                    if bar is not None:
                        bar.write(f"stopping after {opts.max_minutes} minutes (--max-minutes) at step {step}")
                    break
            if is_main:
                if opts.sample_every and step % opts.sample_every == 0 and step < opts.steps:
                    grid()
                if time.perf_counter() - t_ckpt > opts.checkpoint_minutes * 60:
                    save()
                    t_ckpt = time.perf_counter()
    except KeyboardInterrupt:
        if is_main and step > start:
            save()
        raise
    finally:
        if bar is not None:
            bar.close()
    if is_main:
        if n_log:  # steps since the last log line (a --max-minutes stop lands on a log step, so rarely)
            last["loss"] = loss_sum / n_log
        if opts.val_every:
            last["val_loss"] = validation_loss(ema, val_batch, device, opts.bf16)
        save(final=True)
        grid()
        log_file.close()
    result = {**summary, "step": step, "loss": last["loss"], "val_loss": last["val_loss"],
              "elapsed_s": elapsed(), "out": str(out), "prior": ema, "model": model}
    if world > 1:
        dist.barrier()
        dist.destroy_process_group()
    return result


# ----------------------------------------------------------------------------- CLI


def _add_args(p: argparse.ArgumentParser) -> None:
    p.add_argument("data", type=Path, help="folder of subject folders (diffuse_albedo, specular_albedo, normal)")
    p.add_argument("--out", type=Path, required=True, help="checkpoint to write (NAME.safetensors)")
    p.add_argument("--config", dest="preset", default="demo", choices=sorted(PRESETS), help="size preset")
    p.add_argument("--cond", choices=("posenc", "raw_uv", "none"), default=None,
                   help="override the preset's UV condition (the paper's ablations)")
    p.add_argument("--steps", type=int, default=10_000, help="total optimizer steps (also when resuming)")
    p.add_argument("--batch", type=int, default=None, help="global batch size (default: the preset's)")
    p.add_argument("--lr", type=float, default=None, help="peak learning rate (default: the preset's)")
    p.add_argument("--resume", type=Path, default=None, help="continue from CKPT and its .train-state file")
    p.add_argument("--init", type=Path, default=None, metavar="PRIOR",
                   help="fine-tune: start from PRIOR's weights and config (a new run: fresh optimizer, step 0, "
                        "learning-rate warm-up; --config, --cond and --channel-scale come from PRIOR)")
    p.add_argument("--device", choices=("cpu", "cuda"), default="cpu")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--sample-every", type=int, default=1000, help="steps between sample grids (0: at the end)")
    p.add_argument("--val-every", type=int, default=250, help="steps between validation losses (0: never)")
    p.add_argument("--log-every", type=int, default=10, help="steps between loss-log rows")
    p.add_argument("--checkpoint-minutes", type=float, default=15.0, help="minutes between checkpoints")
    p.add_argument("--max-minutes", type=float, default=None, help="stop and save after this much wall time")
    p.add_argument("--threads", type=int, default=None, help="CPU threads per process (default: torch's)")
    p.add_argument("--bf16", action=argparse.BooleanOptionalAction, default=True, help="bf16 autocast")
    p.add_argument("--no-progress", dest="progress", action="store_false", help="no tqdm bar")
    p.add_argument("--channel-scale", default=None, metavar="auto|off|S1,..,S7",
                   help="the prior's own per-channel model-space scale, recorded in the checkpoint "
                        "(default off: the LAYOUT as is; auto: bring specular and normal detail up to the "
                        "diffuse detail, measured on the data); ignored when resuming")


def _run(args) -> int:
    opts = TrainOptions(**{k: v for k, v in vars(args).items() if k in TrainOptions.__dataclass_fields__})
    res = train(opts)
    if int(os.environ.get("RANK", "0")) == 0:
        print(f"trained {res['step']} steps in {res['elapsed_s'] / 60:.1f} min: loss {res['loss']:.4f}, "
              f"validation loss {res['val_loss']:.4f} -> {res['out']}")
    return 0


def add_commands(sub) -> None:
    p = sub.add_parser("train-prior", help="train the UV-conditioned patch prior on a folder of scans",
                       description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    _add_args(p)
    p.set_defaults(func=_run)


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(prog="python -m dora_face.training.train", description=__doc__,
                                formatter_class=argparse.RawDescriptionHelpFormatter)
    _add_args(p)
    args = p.parse_args(argv)
    try:
        return _run(args)
    except DoraError as e:
        print(f"dora: error: {e}", file=sys.stderr)
        return 2


if __name__ == "__main__":
    sys.exit(main())
