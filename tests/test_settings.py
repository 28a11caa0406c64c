"""core/settings.py: one definition of the reconstruction settings, from which the front ends' options come."""

from __future__ import annotations

import argparse
import dataclasses
from pathlib import Path

import pytest

from dora_face.core import settings as S
from dora_face.core.errors import SettingsError


def test_every_cli_field_becomes_an_option_and_reads_back():
    p = argparse.ArgumentParser()
    names = S.add_config_arguments(p)
    assert set(names) == {f.name for f in dataclasses.fields(S.ReconstructConfig)} - {"preview_every"}
    args = p.parse_args(["cap", "--out", "o", "--no-overlap", "--zeta", "7.5", "--ict-dir", "ict", "--blend", "mean"])
    cfg = S.config_from_args(args, preview_every=0)
    assert cfg.capture == Path("cap") and cfg.out == Path("o") and cfg.ict_dir == Path("ict")
    assert cfg.no_overlap and cfg.zeta == 7.5 and cfg.blend == "mean" and cfg.preview_every == 0
    # untouched options carry the dataclass defaults
    assert cfg.views == S.default_of("views") and cfg.prior is None and cfg.device == "cpu"
    with pytest.raises(SystemExit):
        p.parse_args(["cap", "--out", "o", "--method", "nope"])  # choices come from the field


def test_front_end_defaults_and_subsets():
    p = argparse.ArgumentParser()
    S.add_config_arguments(p, include=("views", "holdout"), defaults={"holdout": 4})
    a = p.parse_args([])
    assert vars(a) == {"views": 20, "holdout": 4}


def test_batch_options_come_from_the_same_fields():
    import importlib.util

    spec = importlib.util.spec_from_file_location("_batch", Path(__file__).resolve().parents[1] / "batch.py")
    batch = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(batch)
    args = batch.build_parser().parse_args(["--capture", "c", "--out", "o", "--blend", "f.blend", "--no-overlap",
                                            "--zeta", "2"])
    assert args.blend == Path("f.blend")  # the batch's own --blend, not the overlap blending
    cfg = S.config_from_args(args, S.cli_fields(exclude=batch.BATCH_OWN), capture=args.capture, out=args.out)
    assert cfg.blend == "feather" and cfg.no_overlap and cfg.zeta == 2.0


@pytest.mark.parametrize("kw,fragment", [
    (dict(method="x"), "--method"), (dict(guidance="x"), "--guidance"), (dict(blend="x"), "--blend"),
    (dict(steps=0), "--steps"), (dict(views=0), "--views"), (dict(zeta=float("nan")), "--zeta"),
    (dict(resolution=100), "power of two"), (dict(patch=32, pad=32), "--pad"), (dict(device="tpu"), "--device"),
])
def test_validate_names_the_option(kw, fragment):
    with pytest.raises(SettingsError, match=fragment):
        S.ReconstructConfig(capture=Path("c"), out=Path("o"), **kw).validate()


def test_resolve_tiling():
    assert S.resolve_tiling(1024, "cpu") == (256, 32)
    assert S.resolve_tiling(64, "cpu") == (32, 4)
    assert S.resolve_tiling(4096, "cuda") == (448, 64)
    assert S.resolve_tiling(64, "cpu", patch=16) == (16, 4)
    assert S.resolve_tiling(64, "cpu", patch=4) == (4, 3)  # the default pad shrinks below a small patch
    with pytest.raises(SettingsError, match="--pad"):
        S.resolve_tiling(64, "cpu", patch=16, pad=16)


def test_output_table():
    assert S.OUTPUT_FILES[:6] == ("diffuse_albedo.png", "diffuse_albedo.exr", "specular_albedo.png", "normal.png",
                                  "normal.exr", "roughness.png")
    assert len(set(S.OUTPUT_FILES)) == len(S.OUTPUT_FILES) == 9
