"""The training wing apart from the shipped model (issue 13.4): the generator split by feature gives the maps of
the one-file generator it replaced (their stored output); the extension zip holds core/skin but not training/, and there
the training commands fail with a one-line message; nothing shipped imports training/."""

from __future__ import annotations

import json
import subprocess
import sys
import zipfile
from pathlib import Path

import numpy as np
import pytest
import torch

import blender_support as bs
from dora_face.core import skin
from dora_face.core.mesh import load_template

# The one-file generator's output (core/prior/procedural.py at 39ff889, the last commit before the split by
# feature), stored once: fixtures/skin_generator_<seed>_<res>.npz holds its maps, height, melanin and blood and
# its parameters as JSON. When they were stored the split generator gave the same arrays bit for bit (on this
# project's AMD EPYC, AVX2); the tolerance below is for another CPU's float rounding, far below any feature.
FIXTURES = Path(__file__).resolve().parent / "fixtures"


# seed 34: stubble, freckles, age spots, marionette lines (wrinkles 1.0); seed 7: no stubble, freckles, 4 moles
@pytest.mark.parametrize("seed,res", [(34, 96), (7, 64)])
def test_split_generator_gives_the_one_file_generators_stored_output(seed, res):
    ref = np.load(FIXTURES / f"skin_generator_{seed}_{res}.npz")
    b = skin.generate(seed, res, load_template())
    assert json.dumps(b.params.to_json(), sort_keys=True) == str(ref["params_json"])
    got = {f: getattr(b.maps, f) for f in ("diffuse", "specular", "normal", "roughness")}
    got |= {f: getattr(b, f) for f in ("height", "melanin", "blood")}
    for field, y in got.items():
        x = torch.from_numpy(ref[field])
        assert x.dtype == y.dtype and x.shape == y.shape, field
        torch.testing.assert_close(y, x, rtol=0, atol=1e-6, msg=field)


def test_nothing_shipped_imports_training():
    from test_architecture import PKG, _graph

    graph = _graph()[0]
    assert f"{PKG}.training.train" in graph  # the graph sees the package
    bad = [f"{m} imports {d}" for m, d_all in graph.items() if not m.startswith(f"{PKG}.training")
           for d in d_all if d.startswith(f"{PKG}.training")]
    assert not bad, bad


def test_zip_ships_the_generator_but_not_training_and_the_commands_say_so(tmp_path):
    z = bs.build_zip(tmp_path / "dist", tool="python")
    names = zipfile.ZipFile(z).namelist()
    assert "core/skin/generator.py" in names and "core/synth.py" in names
    assert not [n for n in names if n.startswith("training/")]
    assert not [n for n in names if n.startswith("core/prior/") and n.rsplit("/", 1)[-1] in
                ("procedural.py", "dataset.py", "train.py", "evaluate.py", "plots.py", "benchmark.py", "toydata.py")]
    root = tmp_path / "installed"
    zipfile.ZipFile(z).extractall(root / "dora_face")
    # An editable install of this checkout adds a finder that would serve dora_face.training from the source
    # tree; the installed extension has none, so the child drops it.
    code = ("import sys; sys.path.insert(0, sys.argv[1]); "
            "sys.meta_path[:] = [f for f in sys.meta_path if not str(getattr(f, '__module__', '')).startswith('__editable__')]; "
            "from dora_face.core import cli, skin; "
            "assert skin.generate_subject(1, 16).diffuse.shape == (3, 16, 16); "
            "sys.exit(cli.main(sys.argv[2:]))")
    for argv, command in ((["train-prior", "data", "--out", "x.safetensors"], "train-prior"),
                          (["make-dataset", "--procedural", "2", "out"], "make-dataset"),
                          (["eval-prior"], "eval-prior")):
        r = subprocess.run([sys.executable, "-c", code, str(root), *argv], capture_output=True, text=True)
        assert r.returncode == 2, r.stderr
        err = r.stderr.strip()
        assert "\n" not in err and "Traceback" not in err, err
        assert err.startswith(f"dora: error: {command}: the training package") and "Fix:" in err, err


def test_broad_variant_widens_the_distribution_and_leaves_demo_subjects_alone(tmp_path):
    from dora_face.core.errors import SettingsError
    from dora_face.training.procedural import write_dataset

    template = load_template()
    demo = [skin.sample_params(s) for s in range(40)]
    broad = [skin.sample_params(s, "broad") for s in range(40)]
    assert all(p.look is None for p in demo) and all(p.look is not None for p in broad)
    assert "look" not in demo[0].to_json() and "spec_level" in broad[0].to_json()["look"]
    # wider ranges than the demo's on the axes issue 9.3 names
    levels = [p.look.spec_level for p in broad]
    assert min(levels) < 0.25 and max(levels) > 0.6
    assert min(p.look.relief for p in broad) < 0.8 and max(p.look.relief for p in broad) > 2.0
    assert max(p.brow_density for p in broad) > max(p.brow_density for p in demo)
    assert sum(p.look.hairline > 0 for p in broad) > 5 and sum(p.look.foundation > 0 for p in broad) > 3
    assert sum(p.look.blemishes > 0 for p in broad) > 5
    tones = sorted(p.skin_tone for p in broad)
    assert tones[0] < 0.1 and tones[-1] > 0.9
    # the maps follow the look: a high-level subject is glossier than a low-level one, a high-relief one rougher
    lo = min(range(40), key=lambda s: broad[s].look.spec_level * (1 - 0.6 * broad[s].look.foundation))
    hi = max(range(40), key=lambda s: broad[s].look.spec_level * (1 - 0.6 * broad[s].look.foundation))
    m_lo, m_hi = (skin.generate(s, 48, template, variant="broad").maps for s in (lo, hi))
    assert float(m_hi.specular.median()) > 2 * float(m_lo.specular.median())
    for m in (m_lo, m_hi):
        assert m.diffuse.isfinite().all() and 0 <= float(m.diffuse.min()) and float(m.diffuse.max()) <= 1
        assert torch.allclose(m.normal.norm(dim=0), torch.ones(48, 48), atol=1e-5)
    # the demo variant is the default and is what it was (the bit-identity test above covers its maps)
    assert torch.equal(skin.generate(7, 32, template).maps.diffuse,
                       skin.generate(7, 32, template, variant="demo").maps.diffuse)
    out = write_dataset(tmp_path / "b", 1, resolution=32, variant="broad", progress=False)
    import json

    assert json.loads((out[0] / "params.json").read_text())["variant"] == "broad"
    assert json.loads((tmp_path / "b" / "dataset.json").read_text())["variant"] == "broad"
    with pytest.raises(SettingsError, match="--variant"):
        write_dataset(tmp_path / "c", 1, resolution=32, variant="wide", progress=False)


def test_make_dataset_cli_takes_the_variant(tmp_path, capsys):
    import json

    from dora_face.core import cli

    out = tmp_path / "b"
    assert cli.main(["make-dataset", "--procedural", "1", str(out), "--resolution", "16", "--variant", "broad"]) == 0
    assert json.loads((out / "dataset.json").read_text())["variant"] == "broad"
    with pytest.raises(SystemExit):  # argparse: not a choice
        cli.main(["make-dataset", "--procedural", "1", str(tmp_path / "c"), "--variant", "wide"])
    assert "invalid choice: 'wide'" in capsys.readouterr().err
