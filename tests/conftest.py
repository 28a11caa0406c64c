"""Shared fixtures. Keeps bpy and caches inside the test run's temporary folder."""

from __future__ import annotations

import os
import tempfile
from pathlib import Path

import numpy as np
import pytest

_RUN_TMP = Path(tempfile.mkdtemp(prefix="dora-tests-"))
# bpy writes to ~/.config/blender, ~/.cache and /tmp/blender_*: keep the machine clean (BLENDER_FACTS.md).
os.environ.setdefault("BLENDER_USER_RESOURCES", str(_RUN_TMP / "blender_user"))
os.environ.setdefault("XDG_CACHE_HOME", str(_RUN_TMP / "cache"))
# The ICT template: the shipped copy (core/data/ict), not one a developer prepared in ~/.local/share.
os.environ.setdefault("XDG_DATA_HOME", str(_RUN_TMP / "data"))


@pytest.fixture(scope="session")
def template():
    from dora_face.core.mesh import load_template

    return load_template()


@pytest.fixture(scope="session")
def tiny_capture_dir(tmp_path_factory) -> Path:
    """A small synthetic capture (8 views of 96x72, 64^2 maps), written once per session. Treat as read-only."""
    from dora_face.core.synth import SynthConfig, make_synthetic_capture

    out = tmp_path_factory.mktemp("tiny_capture") / "capture"
    make_synthetic_capture(out, SynthConfig(seed=3, views=8, width=96, height=72, map_resolution=64))
    return out


@pytest.fixture
def rng():
    return np.random.default_rng(0)
