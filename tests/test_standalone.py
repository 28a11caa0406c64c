"""A checkout stands alone: a copy of the repository's files with no ../shared beside it and no $DORA_ICT_DIR
runs a small `dora demo` with the prior (the ICT template is the shipped core/data/ict) and imports the capture
in real bpy; and nothing the code, the tests, the scripts or the README's commands run reads ../shared."""

from __future__ import annotations

import json
import os
import shutil
import subprocess
import sys
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]

CHILD = r"""
import json, sys
from pathlib import Path
import dora_face
assert Path(dora_face.__file__).resolve().parent == Path(sys.argv[1]).resolve(), dora_face.__file__
import bpy
dora_face.register()
s = bpy.context.scene.dora
s.capture_dir = sys.argv[2]
bpy.ops.dora.import_capture()
from dora_face.core.mesh import ict_dir
print("@@" + json.dumps({"face": s.target.name if s.target else None,
                         "n_vertices": len(s.target.data.vertices) if s.target else 0,
                         "cameras": len([o for o in bpy.data.objects if o.type == "CAMERA"]),
                         "ict": str(ict_dir())}))
dora_face.unregister()
"""


def _files() -> list[str]:
    """What a clone holds: the tracked files plus the new ones git does not ignore (the working tree's view)."""
    out = subprocess.run(["git", "ls-files", "-z", "--cached", "--others", "--exclude-standard"], cwd=REPO,
                         capture_output=True, check=True).stdout.decode()
    return [f for f in out.split("\0") if f and (REPO / f).is_file()]


def test_a_clone_without_shared_runs_the_demo_and_imports_in_bpy(tmp_path):
    root = tmp_path / "nothing_beside"  # root/../shared does not exist
    clone = root / "dora_face"
    for f in _files():
        (clone / f).parent.mkdir(parents=True, exist_ok=True)
        shutil.copy2(REPO / f, clone / f)
    assert not (root.parent / "shared").exists() and not (clone.parent / "shared").exists()
    env = {k: v for k, v in os.environ.items() if not k.startswith("DORA_")}
    env.update(PYTHONPATH=str(root), XDG_DATA_HOME=str(tmp_path / "data"), XDG_CACHE_HOME=str(tmp_path / "cache"),
               BLENDER_USER_RESOURCES=str(tmp_path / "blender"), OMP_NUM_THREADS="1")
    demo = tmp_path / "demo"
    cmd = [sys.executable, "-c", "import sys; from dora_face.core.cli import main; sys.exit(main())", "demo",
           "--out", str(demo), "--map-resolution", "64", "--width", "96", "--height", "72", "--resolution", "64",
           "--steps", "2", "--views", "3", "--holdout", "1"]
    r = subprocess.run(cmd, capture_output=True, text=True, env=env, cwd=tmp_path, timeout=900)
    assert r.returncode == 0, r.stdout[-3000:] + r.stderr[-3000:]
    assert "[demo] done in" in r.stdout and "held-out views: PSNR" in r.stdout, r.stdout
    report = json.loads((demo / "reconstruction" / "report.json").read_text())
    assert report["method"] == "dps"
    for f in ("diffuse_albedo.png", "specular_albedo.png", "normal.png", "preview.png"):
        assert (demo / "reconstruction" / f).is_file(), f
    r2 = subprocess.run([sys.executable, "-c", CHILD, str(clone), str(demo / "capture")], capture_output=True,
                        text=True, env=env, cwd=tmp_path, timeout=300)
    assert r2.returncode == 0, r2.stdout[-3000:] + r2.stderr[-3000:]
    seen = json.loads(r2.stdout.split("@@")[-1].strip().splitlines()[0])
    assert seen["face"] and seen["n_vertices"] == 9409 and seen["cameras"] >= 3, seen
    assert Path(seen["ict"]) == clone / "core" / "data" / "ict"


def test_nothing_reads_shared():
    """No code, test, script or setup file names ../shared: the reference folder is for developers to read."""
    offenders = []
    for f in _files():
        if not f.endswith((".py", ".sh", ".toml", ".cfg", ".txt")) or f == "tests/test_standalone.py":
            continue
        text = (REPO / f).read_text(errors="replace")
        for needle in ("shared/ict", "../shared", '/ "shared"'):
            if needle in text:
                offenders.append(f"{f}: {needle}")
    assert not offenders, offenders
