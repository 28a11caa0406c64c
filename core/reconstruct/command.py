"""`dora reconstruct`: the command line over core.api.reconstruct (the one job contract); its options are
generated from core/settings.py's ReconstructConfig fields. Outside the engine's package __init__ (core/cli.py
loads it by name), so that this front end may import core.api, which imports the engine."""

from __future__ import annotations

import argparse
from pathlib import Path

from .. import api
from ..results import Progress, ReconstructResult
from ..settings import ReconstructConfig, add_config_arguments, config_from_args


class ConsoleProgress:
    """A `progress` callback for terminals: a tqdm bar while sampling, one line per other stage."""

    def __init__(self, desc: str):
        self.desc = desc
        self.bar = None

    def __call__(self, p: Progress) -> None:
        from tqdm import tqdm

        if p.stage == "sample":
            if self.bar is None:
                self.bar = tqdm(total=p.total, desc=self.desc, unit="step", dynamic_ncols=True)
            self.bar.update(p.step - self.bar.n)
            if p.loss is not None:
                self.bar.set_postfix(L_pho=f"{p.loss:.4g}")
        elif p.stage != "done":
            tqdm.write(f"[{p.elapsed:6.1f} s] {p.message}")

    def close(self) -> None:
        if self.bar is not None:
            self.bar.close()


def run_in_console(cfg: ReconstructConfig) -> ReconstructResult:
    """core.api.reconstruct with a console progress display, then a one-line summary."""
    show = ConsoleProgress(cfg.method)
    try:
        res = api.reconstruct(cfg, show)
    finally:
        show.close()
    print(summary(res))
    return res


def summary(res: ReconstructResult) -> str:
    rep = res.report
    return (f"wrote {len(res.files)} files to {res.out_dir} in {rep['timings_s']['total']:.0f} s "
            f"(peak RSS {rep['peak_rss_gb']:.2f} GB); preview: {res.files.get('preview.png')}\n"
            + lighting_summary(rep["lighting"], res.out_dir))


def lighting_summary(info: dict, out: Path) -> str:
    """One line: which lighting fields the capture gave, which were estimated (and where that went), so an
    estimate never passes for a measurement."""
    parts = [f"given by lighting.json: {', '.join(info['given']) or 'nothing'}"]
    if info["estimated"]:
        parts.append(f"estimated from the frames: {', '.join(info['estimated'])} (written to "
                     f"{Path(out) / 'lighting.json'} only)")
    if info["defaults"]:
        parts.append(f"defaults: {', '.join(info['defaults'])}")
    return "lighting: " + "; ".join(parts)


def _cmd_reconstruct(args: argparse.Namespace) -> int:
    run_in_console(config_from_args(args, preview_every=0))  # no live previews on a terminal
    return 0


def add_commands(sub) -> None:
    p = sub.add_parser("reconstruct", help="reconstruct reflectance maps from a capture folder",
                       description="Reconstruct diffuse albedo, specular albedo and normal maps (docs/capture_format.md).")
    add_config_arguments(p)
    p.set_defaults(func=_cmd_reconstruct)
