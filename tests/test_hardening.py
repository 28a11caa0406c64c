"""Issues 12 (sections 1-2) and 16: bad input gives one line naming the file, the field and the fix; a result
folder is never a mix of two runs. Each test failed on the code before its fix."""

from __future__ import annotations

import builtins
import io
import json
import os
import re
import shutil
from pathlib import Path

import numpy as np
import pytest

from dora_face.core.capture import load_capture
from dora_face.core.cli import main as cli_main
from dora_face.core.errors import CaptureError, DoraError


@pytest.fixture
def cap(tiny_capture_dir, tmp_path):
    d = tmp_path / "cap"
    shutil.copytree(tiny_capture_dir, d, ignore=shutil.ignore_patterns(".dora_cache"))
    return d


@pytest.fixture
def deny(monkeypatch, request):
    """deny(path) makes `path` unreadable. As a normal user with chmod; as root (who may read anything), the
    OS's answer to a chmod 000 is reproduced: opening the file, or stat-ing or listing inside the folder,
    raises EACCES."""
    return lambda path: _deny(Path(path), monkeypatch, request)


def _deny(path: Path, monkeypatch, request) -> None:
    if os.geteuid() != 0:
        mode = path.stat().st_mode
        path.chmod(0)
        request.addfinalizer(lambda: path.chmod(mode))
        return
    target = str(path.resolve())
    folder = path.is_dir()

    def hit(p, inside_only):
        try:
            s = os.path.abspath(os.fspath(p))
        except TypeError:
            return False
        return s.startswith(target + os.sep) if inside_only else (s == target or s.startswith(target + os.sep))

    def wrap(fn, inside_only):
        def f(p, *a, **k):
            if hit(p, inside_only):
                raise PermissionError(13, "Permission denied", os.fspath(p))
            return fn(p, *a, **k)
        return f

    monkeypatch.setattr(builtins, "open", wrap(builtins.open, False))
    monkeypatch.setattr(io, "open", wrap(io.open, False))
    if folder:
        monkeypatch.setattr(os, "stat", wrap(os.stat, True))
        monkeypatch.setattr(os, "scandir", wrap(os.scandir, False))
        monkeypatch.setattr(os, "listdir", wrap(os.listdir, False))


def one_line_error(capsys, rc, *fragments):
    err = capsys.readouterr().err
    assert rc == 2, err
    assert "Traceback" not in err and err.count("\n") == 1, err
    for f in fragments:
        assert f in err, err
    return err


def no_doubled_names(msg: str) -> None:
    assert not re.search(r"\b(\w+(?:Error|Exception)): \1\b", msg), msg


# ============================================================================ messages (issue 12 section 2, 16.2-4)


def test_truncated_png_names_the_decoder_error_once(cap):
    p = cap / "image" / "00001.png"
    p.write_bytes(p.read_bytes()[:200])
    c = load_capture(cap)
    with pytest.raises(CaptureError) as e:
        c.load_image(1)
    msg = str(e.value)
    no_doubled_names(msg)
    assert "00001.png" in msg and "Fix:" in msg and "truncated" in msg


def test_jpeg_bytes_in_a_png_file_are_read_as_jpeg(cap):
    from PIL import Image

    p = cap / "image" / "00002.png"
    ref = np.asarray(Image.open(p).convert("RGB"))
    Image.fromarray(ref).save(p, format="JPEG", quality=95)  # JPEG bytes under the .png name
    img = load_capture(cap).load_image(2)
    assert img.shape == ref.shape and abs(img * 255 - ref).mean() < 6


def test_unreadable_mesh_is_one_line(cap, deny):
    deny(cap / "mesh.obj")
    with pytest.raises(CaptureError, match="mesh.obj.*permission denied.*check its permissions"):
        load_capture(cap)


def test_unreadable_lighting_is_told_to_check_permissions(cap, deny):
    deny(cap / "lighting.json")
    with pytest.raises(CaptureError) as e:
        load_capture(cap)
    msg = str(e.value)
    assert "lighting.json" in msg and "permission" in msg and "JSON syntax" not in msg and "re-export" not in msg


def test_unreadable_image_folder_is_one_line(cap, deny):
    deny(cap / "image")
    with pytest.raises(CaptureError) as e:
        load_capture(cap)
    msg = str(e.value)
    assert msg.startswith(str(cap / "image")) and "permissions" in msg and "does not exist" not in msg


def test_unreadable_image_file_is_told_to_check_permissions(cap, deny):
    deny(cap / "image" / "00003.png")
    with pytest.raises(CaptureError) as e:
        load_capture(cap)
    assert "permission denied" in str(e.value) and "re-export" not in str(e.value)


def test_invalid_json_has_one_fix(cap):
    (cap / "transforms.json").write_text('{"frames": [}')
    with pytest.raises(CaptureError) as e:
        load_capture(cap)
    msg = str(e.value)
    assert msg.count("Fix:") == 1 and msg.count("not valid JSON") == 1 and "line 1" in msg, msg


def test_file_path_of_the_wrong_type_is_not_called_missing(cap):
    t = json.loads((cap / "transforms.json").read_text())
    t["frames"][0]["file_path"] = 5
    (cap / "transforms.json").write_text(json.dumps(t))
    with pytest.raises(CaptureError) as e:
        load_capture(cap)
    assert "not a string" in str(e.value) and "missing" not in str(e.value)


def test_capture_path_that_is_a_file(cap):
    with pytest.raises(CaptureError) as e:
        load_capture(cap / "transforms.json")
    assert "is a file, not a folder" in str(e.value) and "does not exist" not in str(e.value)


def test_lighting_json_folder_is_an_error(cap):
    (cap / "lighting.json").unlink()
    (cap / "lighting.json").mkdir()
    with pytest.raises(CaptureError, match=r"lighting\.json: is a folder, not a JSON file"):
        load_capture(cap)


def test_mesh_folder_is_named_as_a_folder(cap):
    (cap / "mesh.obj").unlink()
    (cap / "mesh.obj").mkdir()
    with pytest.raises(CaptureError) as e:
        load_capture(cap)
    assert "is a folder, not a file" in str(e.value) and "not found" not in str(e.value)


def test_format_messages_point_to_the_shipped_doc(cap):
    (cap / "transforms.json").write_text("[1, 2]")
    with pytest.raises(CaptureError) as e:
        load_capture(cap)
    assert "docs/capture_format.md" in str(e.value)
    root = Path(__file__).resolve().parents[1]
    assert (root / "docs" / "capture_format.md").is_file()
    stale = [str(p.relative_to(root)) for p in root.rglob("*.py")
             if "CAPTURE_FORMAT" in p.read_text() and not {".venv", "tests"} & set(p.relative_to(root).parts)]
    assert stale == []


# ============================================================================ the G-buffer cache (issue 12 section 1)


def test_gbuffer_cache_is_in_the_user_cache_not_the_capture(cap, monkeypatch, tmp_path):
    from dora_face.core.raster import default_cache_dir

    monkeypatch.delenv("DORA_CACHE_DIR", raising=False)
    monkeypatch.setenv("XDG_CACHE_HOME", str(tmp_path / "xdg"))
    d = default_cache_dir(cap)
    assert d == tmp_path / "xdg" / "dora-face" / "gbuffers" and d.is_dir()
    assert not (cap / ".dora_cache").exists()
    assert default_cache_dir(cap, root=tmp_path / "mine") == tmp_path / "mine" / "gbuffers"


def test_gbuffer_cache_is_bounded_least_recently_used_first(cap, tmp_path):
    import time

    from dora_face.core.raster import rasterize_views

    c = load_capture(cap)
    cams = [f.camera for f in c.frames[:2]]
    d = tmp_path / "cache"
    d.mkdir()
    rasterize_views(c.mesh, cams, d)
    first = sorted(d.glob("gbuffer_*.npz"))
    one = first[0].stat().st_size
    assert len(first) == 2
    time.sleep(0.05)
    c.mesh.vertices[0] += 0.01  # editing one vertex makes a second full set of entries
    rasterize_views(c.mesh, cams, d, max_cache_bytes=int(2.5 * one))
    now = sorted(d.glob("gbuffer_*.npz"))
    assert len(now) == 2 and not set(now) & set(first)  # the old set went, the one just used stayed


def test_unwritable_cache_folder_is_one_line_with_the_fix(tmp_path):
    from dora_face.core.errors import SettingsError
    from dora_face.core.raster import default_cache_dir

    blocker = tmp_path / "a_file"
    blocker.write_text("not a folder")
    with pytest.raises(SettingsError, match="cache folder cannot be written.*--cache-dir"):
        default_cache_dir(root=blocker / "cache")


# ============================================================================ dora evaluate and dora synth


@pytest.fixture(scope="module")
def one_tile_recon(tiny_capture_dir, tmp_path_factory):
    """An optimize run at 32^2: the default tiling makes the whole map one tile."""
    from dora_face.core import api

    out = tmp_path_factory.mktemp("recon") / "r32"
    api.reconstruct(api.ReconstructConfig(capture=tiny_capture_dir, out=out, method="optimize", resolution=32,
                                          steps=3, views=5, holdout=2))
    return out


def test_seam_score_of_one_tile_is_na_and_null(tiny_capture_dir, one_tile_recon, tmp_path, capsys):
    js = tmp_path / "m.json"
    rc = cli_main(["evaluate", str(tiny_capture_dir), str(one_tile_recon), "--json", str(js)])
    out = capsys.readouterr().out
    assert rc == 0 and "seam score: n/a (one tile)" in out and "nan" not in out
    m = json.loads(js.read_text())  # strict JSON: NaN would not parse as null
    assert m["seam_score_diffuse"] is None and m["seam_score_normal"] is None


def test_evaluate_json_into_a_folder_is_one_line(tiny_capture_dir, one_tile_recon, tmp_path, capsys):
    rc = cli_main(["evaluate", str(tiny_capture_dir), str(one_tile_recon), "--json", str(tmp_path)])
    one_line_error(capsys, rc, "--json", "is a folder", "metrics.json")


def test_evaluate_refuses_a_reconstruction_of_another_capture(cap, one_tile_recon, capsys):
    t = json.loads((cap / "transforms.json").read_text())
    t["frames"][1]["transform_matrix"][0][3] += 0.5  # another capture (one camera moved)
    (cap / "transforms.json").write_text(json.dumps(t))
    rc = cli_main(["evaluate", str(cap), str(one_tile_recon)])
    one_line_error(capsys, rc, "report.json", "made from", "Fix:")


def test_evaluate_accepts_a_copy_of_the_same_capture(cap, one_tile_recon, capsys):
    rc = cli_main(["evaluate", str(cap), str(one_tile_recon)])  # `cap` is a byte-identical copy
    assert rc == 0 and "PSNR" in capsys.readouterr().out


def test_synth_into_an_existing_file_is_one_line(tmp_path, capsys):
    f = tmp_path / "taken.txt"
    f.write_text("mine")
    rc = cli_main(["synth", str(f), "--views", "1", "--width", "32", "--height", "32", "--map-resolution", "16"])
    one_line_error(capsys, rc, "taken.txt", "not a folder")
    assert f.read_text() == "mine"


# ============================================================================ dora reconstruct: --out and validation


@pytest.fixture(scope="module")
def tiny_prior(tmp_path_factory):
    """An untrained tiny prior for 64^2 maps (U-Net downsampling 2): the tiling checks in milliseconds."""
    import torch

    from dora_face.core.prior.checkpoint import save_prior
    from dora_face.core.prior.config import get_config
    from dora_face.core.prior.edm import Prior

    torch.manual_seed(0)
    path = tmp_path_factory.mktemp("prior") / "tiny.safetensors"
    save_prior(Prior(get_config("tiny", map_resolution=64)), path)
    return path


FAST = ["--method", "optimize", "--resolution", "32", "--steps", "2", "--views", "4"]


def snapshot(folder: Path) -> dict[str, bytes]:
    """Every entry of a folder (hidden ones too) with its bytes; folders map to None."""
    return {str(p.relative_to(folder)): (p.read_bytes() if p.is_file() else None) for p in sorted(folder.rglob("*"))}


@pytest.fixture
def old_result(cap, tmp_path):
    """A finished result (seed 1) in tmp_path/out, and its snapshot."""
    out = tmp_path / "out"
    assert cli_main(["reconstruct", str(cap), "--out", str(out), "--seed", "1"] + FAST) == 0
    return out, snapshot(out)


def test_out_equal_to_the_capture_is_refused_and_the_capture_untouched(cap, capsys):
    before = snapshot(cap)
    rc = cli_main(["reconstruct", str(cap), "--out", str(cap), "--force"] + FAST)
    one_line_error(capsys, rc, "--out", "the capture folder", "Fix:")
    rc = cli_main(["reconstruct", str(cap), "--out", str(cap / "image" / "res"), "--force"] + FAST)
    one_line_error(capsys, rc, "inside the capture folder")
    assert snapshot(cap) == before


@pytest.mark.parametrize("case", ["truncated_png", "black_mask", "pad_200", "patch_37", "patch_0", "patch_128"])
def test_bad_input_is_refused_before_the_output_folder_exists(cap, tiny_prior, tmp_path, capsys, case):
    out = tmp_path / "new_out"
    argv = ["reconstruct", str(cap), "--out", str(out), "--prior", str(tiny_prior), "--steps", "1", "--views", "4"]
    if case == "truncated_png":
        p = cap / "image" / "00000.png"
        p.write_bytes(p.read_bytes()[:300])
        fragments = ["00000.png", "truncated"]
    elif case == "black_mask":
        from dora_face.core.fileio import write_image_8bit

        write_image_8bit(cap / "mask" / "00000.png", np.zeros((72, 96)))
        fragments = ["mask", "00000.png", "all black"]
    elif case == "pad_200":
        argv += ["--pad", "200"]
        fragments = ["--pad (200)", "--patch"]
    elif case == "patch_37":
        argv += ["--patch", "37", "--pad", "8"]  # a 53^2 window: the tiny U-Net needs multiples of 2
        fragments = ["--patch 37", "multiples of 2", "use --patch 16, 32, 64"]
    elif case == "patch_0":
        argv += ["--patch", "0"]
        fragments = ["--patch must be at least 1"]
    else:
        argv += ["--patch", "128"]  # larger than the 64^2 map: was silently one tile
        fragments = ["--patch 128", "larger than the 64^2 map", "use --patch"]
    rc = cli_main(argv)
    one_line_error(capsys, rc, *fragments)
    assert not out.exists()


def test_a_failure_after_the_work_removes_the_output_folder_it_created(cap, tmp_path, monkeypatch):
    from dora_face.core import api

    monkeypatch.setenv("DORA_TEST_PUBLISH_HOOK", "fail:normal.png")
    out = tmp_path / "fresh" / "out"
    with pytest.raises(OSError, match="test hook"):
        api.reconstruct(api.ReconstructConfig(capture=cap, out=out, method="optimize", resolution=32, steps=2,
                                              views=4))
    assert not out.exists()


# ============================================================================ publishing: all or nothing


def test_a_folder_named_like_a_result_file_stops_the_run_before_anything_moves(cap, old_result, capsys):
    out, before = old_result
    (out / "diffuse_albedo.png").unlink()
    (out / "diffuse_albedo.png").mkdir()
    before = snapshot(out)
    rc = cli_main(["reconstruct", str(cap), "--out", str(out), "--seed", "2", "--force"] + FAST)
    one_line_error(capsys, rc, "diffuse_albedo.png", "is a folder", "Fix:")
    assert snapshot(out) == before


def test_an_error_while_publishing_restores_the_old_result(cap, old_result, monkeypatch):
    from dora_face.core import api

    out, before = old_result
    monkeypatch.setenv("DORA_TEST_PUBLISH_HOOK", "fail:normal.png")
    with pytest.raises(OSError, match="test hook"):
        api.reconstruct(api.ReconstructConfig(capture=cap, out=out, method="optimize", resolution=32, steps=2,
                                              views=4, seed=2, force=True))
    assert snapshot(out) == before


def _run_until_paused(cap, out, at="normal.png"):
    import subprocess
    import sys

    env = dict(os.environ, DORA_TEST_PUBLISH_HOOK=f"pause:{at}",
               PYTHONPATH=str(Path(__file__).resolve().parents[2]) + os.pathsep + os.environ.get("PYTHONPATH", ""))
    proc = subprocess.Popen([sys.executable, "-m", "dora_face.core.cli", "reconstruct", str(cap), "--out", str(out),
                             "--seed", "2", "--force"] + FAST + ["--steps", "3"], env=env, stdout=subprocess.DEVNULL,
                            stderr=subprocess.PIPE, text=True)
    lines = []
    for line in proc.stderr:
        lines.append(line)
        if "dora-test: publishing paused" in line:
            return proc, lines
    proc.wait()
    raise AssertionError("the run never reached publishing:\n" + "".join(lines))


@pytest.mark.parametrize("sig", ["SIGINT", "SIGTERM"])
def test_a_signal_while_publishing_leaves_the_old_result_and_a_clean_exit(cap, old_result, sig):
    import signal

    out, before = old_result
    proc, _ = _run_until_paused(cap, out)
    assert (out / "diffuse_albedo.png").read_bytes() != before["diffuse_albedo.png"]  # the new one is in place
    proc.send_signal(getattr(signal, sig))
    err = proc.stderr.read()
    rc = proc.wait(timeout=60)
    assert rc == {"SIGINT": 130, "SIGTERM": 143}[sig], err
    assert f"stopped by {sig}" in err and "Traceback" not in err, err
    assert snapshot(out) == before  # wholly old, nothing hidden left behind


def test_after_sigkill_while_publishing_every_reader_sees_the_old_result(cap, old_result, capsys):
    import signal

    out, before = old_result
    proc, _ = _run_until_paused(cap, out)
    proc.send_signal(signal.SIGKILL)
    proc.wait(timeout=60)
    left = {p.name for p in out.iterdir()}
    assert ".dora_publish.json" in left  # the journal says the folder is mid-publish
    rc = cli_main(["evaluate", str(cap), str(out)])
    assert rc == 0 and "previous result is back" in capsys.readouterr().err
    assert snapshot(out) == before


def test_stale_staging_of_dead_processes_is_removed_by_the_next_run(cap, old_result):
    import subprocess

    out, _ = old_result
    dead = subprocess.Popen(["true"])
    dead.wait()
    stale = out / f".dora_staging_{dead.pid}_1"
    stale.mkdir()
    (stale / "diffuse_albedo.png").write_bytes(b"half")
    assert cli_main(["reconstruct", str(cap), "--out", str(out), "--seed", "2", "--force"] + FAST) == 0
    assert not [p.name for p in out.iterdir() if p.name.startswith(".dora")]
    rep = json.loads((out / "report.json").read_text())
    assert rep["settings"]["seed"] == 2


# ============================================================================ lighting: never an estimate passed off as given


def test_estimated_lighting_is_named_in_the_report_and_summary_and_never_written_to_the_capture(cap, tmp_path,
                                                                                             capsys):
    import warnings

    lt = json.loads((cap / "lighting.json").read_text())
    (cap / "lighting.json").write_text(json.dumps({"transfer": lt.get("transfer", "srgb")}))  # flash and sh missing
    before = snapshot(cap)
    out = tmp_path / "est"
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        rc = cli_main(["reconstruct", str(cap), "--out", str(out)] + FAST)
    printed = capsys.readouterr().out
    assert rc == 0
    ours = [w for w in caught if issubclass(w.category, UserWarning)]
    assert not ours, [str(w.message) for w in ours]  # issue 16.5: no library warning for our own code
    info = json.loads((out / "report.json").read_text())["lighting"]
    assert info["given"] == ["transfer"] and sorted(info["estimated"]) == ["flash_intensity", "sh"]
    assert set(info["defaults"]) == {"softplus_beta", "roughness"}
    assert "estimated from the frames: flash_intensity, sh" in printed and "given by lighting.json: transfer" in printed
    assert snapshot(cap) == before  # the estimate went to the result only
    assert "sh" in json.loads((out / "lighting.json").read_text())


def test_reconstruct_keeps_its_cache_out_of_the_capture_and_honours_cache_dir(cap, tmp_path):
    out = tmp_path / "o"
    assert cli_main(["reconstruct", str(cap), "--out", str(out), "--cache-dir", str(tmp_path / "cc")] + FAST) == 0
    assert not (cap / ".dora_cache").exists()
    assert len(list((tmp_path / "cc" / "gbuffers").glob("gbuffer_*.npz"))) >= 4


def test_recovery_after_a_crash_at_every_rename_of_a_publish(tmp_path):
    """Replays publish's renames up to each point a SIGKILL could stop it; recover() always restores the old."""
    import subprocess

    from dora_face.core import outdir

    names = ["a.png", "b.exr", "new_only.json", "report.json"]
    dead = subprocess.Popen(["true"])
    dead.wait()
    for k in range(0, 2 * len(names)):
        out = tmp_path / f"out{k}"
        staging = out / f".dora_staging_{dead.pid}_7"
        backup = out / f".dora_previous_{dead.pid}_7"
        staging.mkdir(parents=True)
        backup.mkdir()
        old = [n for n in names if n != "new_only.json"]
        for n in old:
            (out / n).write_text("old " + n)
        (out / "mine.txt").write_text("the user's")
        for n in names:
            (staging / n).write_text("new " + n)
        before = snapshot(out)
        before = {k2: v for k2, v in before.items() if not k2.startswith(".dora")}
        order = sorted(names, key=lambda n: n == "report.json")
        journal = {"pid": dead.pid, "host": __import__("socket").gethostname(), "time": 1.0,
                   "staging": staging.name, "backup": backup.name, "files": order, "old": old}
        (out / ".dora_publish.json").write_text(json.dumps(journal))
        steps = [(out / n, backup / n) for n in sorted(old, key=lambda n: n != "report.json")]
        steps += [(staging / n, out / n) for n in order]
        for src, dst in steps[:k]:
            os.replace(src, dst)
        assert outdir.recover(out) is not None
        assert snapshot(out) == before, k


def test_sigterm_while_sampling_exits_143_and_creates_no_output_folder(cap, tmp_path):
    import signal
    import subprocess
    import sys

    out = tmp_path / "never"
    env = dict(os.environ,
               PYTHONPATH=str(Path(__file__).resolve().parents[2]) + os.pathsep + os.environ.get("PYTHONPATH", ""))
    proc = subprocess.Popen([sys.executable, "-m", "dora_face.core.cli", "reconstruct", str(cap), "--out", str(out)]
                            + FAST + ["--steps", "100000"], env=env, stdout=subprocess.PIPE,
                            stderr=subprocess.STDOUT, text=True)
    seen = []
    for line in proc.stdout:  # the progress bar appears once sampling runs
        seen.append(line)
        if "optimize:" in line:
            break
    proc.send_signal(signal.SIGTERM)
    rest = proc.stdout.read()
    rc = proc.wait(timeout=60)
    assert rc == 143, "".join(seen) + rest
    assert "stopped by SIGTERM" in rest and "Traceback" not in rest
    assert not out.exists()
