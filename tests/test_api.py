"""core/api.py, the one job contract: every long entry takes typed settings, progress (core.results.Progress) and
a cancel event, returns a typed result or raises a DoraError (Cancelled when cancelled)."""

from __future__ import annotations

import dataclasses
import inspect
import threading
import typing

import pytest

from dora_face.core import api
from dora_face.core.errors import Cancelled, DoraError
from dora_face.core.synth import SynthConfig

ENTRIES = ("reconstruct", "capture", "cameras", "register", "import_prior", "synth", "make_dataset")


@pytest.mark.parametrize("name", ENTRIES)
def test_every_long_entry_has_the_one_shape(name):
    fn = getattr(api, name)
    hints = typing.get_type_hints(fn, vars(api) | _settings_types())
    params = list(inspect.signature(fn).parameters.values())
    assert params[0].name == "config" and dataclasses.is_dataclass(hints["config"])
    assert [p.name for p in params[1:3]] == ["progress", "cancel"] and all(p.default is None for p in params[1:3])
    assert dataclasses.is_dataclass(hints["return"]), hints["return"]


def _settings_types() -> dict:
    from dora_face.core.registration.calibrate import CalibrateConfig
    from dora_face.core.registration.pipeline import CaptureConfig
    from dora_face.core.registration.register import RegisterConfig

    return {"CalibrateConfig": CalibrateConfig, "CaptureConfig": CaptureConfig, "RegisterConfig": RegisterConfig,
            "SynthConfig": SynthConfig}


TINY = SynthConfig(seed=3, views=2, width=64, height=48, map_resolution=32)


def test_synth_reports_fractions_up_to_one_and_returns_the_folder(tmp_path):
    seen = []
    res = api.synth(api.SynthJobConfig(tmp_path / "cap", TINY), seen.append)
    assert res.out == tmp_path / "cap" and (res.out / "transforms.json").is_file()
    fr = [p.fraction for p in seen]
    assert seen and {p.stage for p in seen} == {"synth"} and fr == sorted(fr) and 0 <= fr[0] and fr[-1] == 1.0
    assert all(p.message for p in seen)


def test_a_cancelled_synth_raises_cancelled_and_writes_no_cameras(tmp_path):
    ev = threading.Event()
    ev.set()
    with pytest.raises(Cancelled):
        api.synth(api.SynthJobConfig(tmp_path / "cap", TINY), cancel=ev)
    assert not (tmp_path / "cap" / "transforms.json").exists()


def test_make_dataset_reports_each_subject_and_stops_between_subjects(tmp_path):
    seen = []
    res = api.make_dataset(api.DatasetConfig(tmp_path / "ds", n=2, resolution=16), seen.append)
    assert [p.name for p in res.subjects] == ["subject_000", "subject_001"]
    assert [(p.step, p.total) for p in seen] == [(0, 2), (1, 2), (2, 2)] and seen[-1].fraction == 1.0

    ev = threading.Event()

    def cancel_during_the_second(p):
        if p.step == 1:
            ev.set()  # the user presses Cancel while subject 1 is made: seen at the next report, before subject 2

    with pytest.raises(Cancelled):
        api.make_dataset(api.DatasetConfig(tmp_path / "ds2", n=3, resolution=16), cancel_during_the_second, ev)
    assert sorted(p.name for p in (tmp_path / "ds2").iterdir()) == ["subject_000", "subject_001"]  # whole ones


def test_make_dataset_without_the_training_package_is_a_one_line_dora_error(monkeypatch):
    real = api.importlib.import_module

    def missing(name, *a):
        if name.endswith("training.procedural"):
            raise ModuleNotFoundError(f"No module named {name!r}", name=name)
        return real(name, *a)

    monkeypatch.setattr(api.importlib, "import_module", missing)
    with pytest.raises(DoraError, match="source checkout") as e:
        api.make_dataset(api.DatasetConfig("unused", n=1))
    assert "\n" not in str(e.value)


def test_import_prior_of_a_missing_folder_is_a_dora_error(tmp_path):
    with pytest.raises(DoraError, match="nowhere"):
        api.import_prior(api.ImportPriorConfig(tmp_path / "nowhere", tmp_path / "p.safetensors"))
    assert not (tmp_path / "p.safetensors").exists()
