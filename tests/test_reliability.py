"""Issue 35: two runs into one folder, a full disk, a power cut, and more work than the machine holds.

- one writer per result folder: a second run is refused at once with one line naming the holder; a lock left by
  a killed run is taken over;
- ENOSPC and EIO at every write and rename of publishing, at every staged file, at the cache's writes, and on
  one real small filesystem (a tmpfs, where the machine lets us mount one);
- the durable publish: the order of the fsyncs against the renames;
- the memory estimate: its refusal, --force-memory, and the estimate against a measured peak.
"""

from __future__ import annotations

import builtins
import errno
import io
import json
import os
import shutil
import signal
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest

from dora_face.core import outdir, outlock
from dora_face.core.cli import main as cli_main
from dora_face.core.errors import DoraError, WriteError
from dora_face.core.settings import OUTPUT_FILES
from test_hardening import FAST, cap, old_result, one_line_error, snapshot  # noqa: F401 (fixtures)

ROOT = Path(__file__).resolve().parents[1]
ENV = dict(os.environ, PYTHONPATH=str(ROOT.parent) + os.pathsep + os.environ.get("PYTHONPATH", ""))
CODES = {"ENOSPC": errno.ENOSPC, "EIO": errno.EIO}


def visible(folder: Path) -> dict:
    """The snapshot without our hidden entries (a rolled-back publish leaves none; see each test)."""
    return {k: v for k, v in snapshot(folder).items() if not k.startswith(".dora")}


def error_line(capsys, rc, *fragments) -> str:
    """The run failed with exit 2 and exactly one line of its own (the progress bar, drawn with carriage
    returns, may come before it), no traceback, naming every fragment."""
    err = capsys.readouterr().err
    assert rc == 2, err
    lines = [l.rsplit("\r", 1)[-1] for l in err.splitlines()]
    ours = [l for l in lines if l.strip() and not l.lstrip().startswith(("optimize:", "dps:"))]
    assert "Traceback" not in err and len(ours) == 1 and ours[0].startswith("dora: error: "), err
    for f in fragments:
        assert f in ours[0], ours[0]
    return ours[0]


def _spawn(cap, out, *extra, hook: str | None = None):
    env = dict(ENV)
    if hook:
        env["DORA_TEST_PUBLISH_HOOK"] = hook
    return subprocess.Popen([sys.executable, "-m", "dora_face.core.cli", "reconstruct", str(cap), "--out", str(out),
                             "--force"] + FAST + list(extra), env=env, stdout=subprocess.PIPE,
                            stderr=subprocess.PIPE, text=True)


def _wait_for(stream, text: str, proc) -> list[str]:
    seen = []
    for line in stream:
        seen.append(line)
        if text in line:
            return seen
    proc.wait()
    raise AssertionError(f"never saw {text!r}:\n" + "".join(seen) + proc.stderr.read())


# ============================================================================ 1. one writer per result folder


def test_a_second_run_while_the_first_samples_is_refused_at_once_naming_it(cap, old_result, capsys):
    out, before = old_result
    first = _spawn(cap, out, "--steps", "100000", "--seed", "5")
    try:
        _wait_for(first.stderr, "optimize:", first)  # the first run is sampling (its progress bar is up)
        t = time.monotonic()
        rc = cli_main(["reconstruct", str(cap), "--out", str(out), "--force", "--seed", "6"] + FAST)
        waited = time.monotonic() - t
        err = one_line_error(capsys, rc, str(out), "another run is writing a result there",
                             f"process {first.pid}", "dora reconstruct", "since", "Fix:")
        assert waited < 10, f"the second run waited {waited:.0f} s"
        assert "--seed 5" in err  # the holder's own command line
    finally:
        first.send_signal(signal.SIGTERM)
        rest = first.stderr.read()
        assert first.wait(timeout=60) == 143, rest
    assert snapshot(out) == before  # the first run was stopped: wholly old, its lock gone with it


def test_a_second_run_while_the_first_publishes_is_refused_and_a_killed_holder_is_taken_over(cap, old_result,
                                                                                              capsys):
    out, before = old_result
    first = _spawn(cap, out, "--seed", "5", hook="pause:normal.png")
    _wait_for(first.stderr, "dora-test: publishing paused", first)  # mid-publish: a mix on disk, the journal up
    rc = cli_main(["reconstruct", str(cap), "--out", str(out), "--force", "--seed", "6"] + FAST)
    one_line_error(capsys, rc, f"process {first.pid}", "another run is writing")
    first.send_signal(signal.SIGKILL)
    first.wait(timeout=60)
    assert (out / ".dora_lock").exists() and (out / ".dora_publish.json").exists()  # what the killed run left
    assert outdir.busy(out) is None  # the system dropped its lock
    assert cli_main(["reconstruct", str(cap), "--out", str(out), "--force", "--seed", "7"] + FAST) == 0
    assert json.loads((out / "report.json").read_text())["settings"]["seed"] == 7  # wholly the new run's
    assert not [p.name for p in out.iterdir() if p.name.startswith(".dora")]


def test_the_lock_is_one_holder_even_in_one_process_and_a_dead_holders_file_is_taken_over(tmp_path):
    out = tmp_path / "out"
    out.mkdir()
    held = outdir.lock(out, command="dora reconstruct cap --out out")
    with pytest.raises(outdir.OutputBusy) as e:
        outdir.lock(out)
    msg = str(e.value)
    assert f"process {os.getpid()}" in msg and "(`dora reconstruct cap --out out`)" in msg and "since" in msg
    assert "\n" not in msg and outdir.busy(out) == msg
    held.release()
    assert not (out / ".dora_lock").exists() and outdir.busy(out) is None
    # a killed holder's file: the content says who, but nobody holds the lock
    dead = subprocess.Popen(["true"])
    dead.wait()
    (out / ".dora_lock").write_text(json.dumps({"pid": dead.pid, "command": "dora x", "since": 1.0}))
    again = outdir.lock(out)  # taken over, not refused
    assert json.loads((out / ".dora_lock").read_text())["pid"] == os.getpid()
    again.release()
    (out / ".dora_lock").write_text("{}")
    outdir.recover(out)  # readers remove a dead holder's file
    assert not (out / ".dora_lock").exists()


def test_a_folder_that_did_not_exist_is_locked_from_its_creation(tmp_path):
    out = tmp_path / "new"
    a = outdir.Writer(out)  # no folder yet: nothing to lock, nobody else can publish there either
    b = outdir.Writer(out)  # a second run that also began before OUT existed
    assert a.lock is None and b.lock is None
    staging = outdir.prepare(out, a, 1000)  # creates OUT, then takes the lock before the first staged file
    with pytest.raises(outdir.OutputBusy):  # a run that starts now
        outdir.Writer(out)
    with pytest.raises(outdir.OutputBusy):
        outdir.prepare(out, b, 1000)  # ... is refused where it would stage
    assert staging.path.is_dir() and len(list(out.glob(".dora_staging_*"))) == 1
    (staging.path / "report.json").write_text("{}")
    outdir.publish(staging, ["report.json"])
    a.release()
    assert sorted(p.name for p in out.iterdir()) == ["report.json"]


def test_the_lock_message_is_translated_for_blender():
    from dora_face.dora_addon.messages import for_blender

    msg = outlock._busy_message(Path("/x/out"), {"pid": 7, "command": "dora reconstruct c --out o", "since": time.time()})
    assert "choose another 'Output'" in for_blender(msg)


# ============================================================================ 3. the durable publish


def _fd_path(fd: int) -> str:
    try:
        return os.readlink(f"/proc/self/fd/{fd}")
    except OSError:
        return f"fd{fd}"


@pytest.mark.skipif(not Path("/proc/self/fd").is_dir(), reason="names open files through /proc (Linux)")
def test_publish_fsyncs_files_and_folders_around_its_renames(tmp_path, monkeypatch):
    out, staging = _publish_case(tmp_path / "a")
    events = []
    real_fsync, real_replace, real_link, real_unlink = os.fsync, os.replace, os.link, os.unlink
    monkeypatch.setattr(os, "fsync", lambda fd: (events.append(("fsync", _fd_path(fd))), real_fsync(fd))[1])
    monkeypatch.setattr(os, "replace", lambda a, b: (events.append(("replace", str(b))), real_replace(a, b))[1])
    monkeypatch.setattr(os, "link", lambda a, b: (events.append(("link", str(b))), real_link(a, b))[1])
    monkeypatch.setattr(os, "unlink", lambda p, **k: (events.append(("unlink", str(p))), real_unlink(p, **k))[1])
    outdir.publish(staging, NAMES)
    kinds = [(k, Path(p).name) for k, p in events]
    synced = lambda name: kinds.index(("fsync", name))
    link = kinds.index(("link", ".dora_publish.json"))
    renames = [i for i, (k, _) in enumerate(kinds) if k == "replace"]
    commit = kinds.index(("unlink", ".dora_publish.json"))
    for n in NAMES:  # 1. every staged file and the staging folder before any name changes
        assert synced(n) < link
    assert synced(staging.path.name) < link
    journal_tmp = [i for i, (k, p) in enumerate(kinds) if k == "fsync" and p.endswith(".journal")]
    assert journal_tmp and journal_tmp[0] < link  # 2. the journal's content, then its name ...
    out_syncs = [i for i, (k, p) in enumerate(events) if k == "fsync" and p == str(out)]
    assert any(link < i < renames[0] for i in out_syncs)  # ... on disk before the first rename
    backup = [i for i, (k, p) in enumerate(kinds) if k == "fsync" and p.startswith(".dora_previous_")]
    assert backup and renames[-1] < backup[0] < commit  # 3. the renames on disk before the commit
    assert any(renames[-1] < i < commit for i in out_syncs)
    assert any(i > commit for i in out_syncs)  # 4. the commit itself on disk


def test_the_publish_benchmark_prints_milliseconds(tmp_path):
    r = subprocess.run([sys.executable, str(ROOT / "scripts" / "bench_publish.py"), "--resolution", "64",
                        "--repeats", "2", "--dir", str(tmp_path)], env=ENV, capture_output=True, text=True,
                       timeout=120)
    assert r.returncode == 0, r.stderr
    assert re_ms(r.stdout, "durable publish") and re_ms(r.stdout, "without fsync"), r.stdout


def re_ms(text: str, label: str) -> bool:
    import re

    return re.search(rf"{label}.*\d+(\.\d+)? ms", text) is not None


# ============================================================================ 2. ENOSPC and EIO: publishing


NAMES = ["a.png", "b.exr", "new_only.json", "report.json"]


def _publish_case(folder: Path):
    """OUT with an old result (all names but new_only.json) and a user's file, and a staging with the new one."""
    out = folder / "out"
    out.mkdir(parents=True)
    for n in NAMES:
        if n != "new_only.json":
            (out / n).write_bytes(b"old " + n.encode() * 100)
    (out / "mine.txt").write_text("the user's")
    staging = outdir.prepare(out)
    for n in NAMES:
        (staging.path / n).write_bytes(b"new " + n.encode() * 200)
    return out, staging


class Faults:
    """Counts the filesystem writes and renames of a block (write opens, writes, fsyncs, mkdirs, links, renames,
    the journal's removal: the commit) and fails the k-th with OSError(code); k = None only counts."""

    def __init__(self, monkeypatch, fail_at: int | None = None, code: int = errno.ENOSPC, only=None):
        self.ops: list[str] = []
        self.fail_at, self.code, self.only = fail_at, code, only
        self.failed: str | None = None
        mp = monkeypatch
        real = {n: getattr(os, n) for n in ("replace", "rename", "link", "mkdir", "fsync", "write", "open", "unlink")}
        self.real = real

        def op(label: str, path=None):
            if self.only is not None and not self.only(label, path):
                return
            self.ops.append(label)
            if self.fail_at is not None and len(self.ops) - 1 == self.fail_at:
                self.failed = label
                raise OSError(self.code, os.strerror(self.code), None if path is None else str(path))

        def wrap(name, label, path_arg=0):
            def f(*a, **k):
                op(f"{label} {Path(os.fspath(a[path_arg])).name}" if path_arg is not None else label,
                   a[path_arg] if path_arg is not None else None)
                return real[name](*a, **k)
            mp.setattr(os, name, f)

        wrap("replace", "rename", 1)
        wrap("rename", "rename", 1)
        wrap("link", "link", 1)
        wrap("mkdir", "mkdir", 0)

        def fsync(fd):
            op(f"fsync {Path(_fd_path(fd)).name}")
            return real["fsync"](fd)

        def write(fd, data):
            op(f"write {Path(_fd_path(fd)).name}")
            return real["write"](fd, data)

        def os_open(path, flags, *a, **k):
            if flags & (os.O_WRONLY | os.O_RDWR | os.O_CREAT):
                op(f"create {Path(os.fspath(path)).name}", path)
            return real["open"](path, flags, *a, **k)

        def unlink(path, *a, **k):
            if Path(os.fspath(path)).name == outdir.JOURNAL:
                op("commit (unlink the journal)", path)
            return real["unlink"](path, *a, **k)

        mp.setattr(os, "fsync", fsync)
        mp.setattr(os, "write", write)
        mp.setattr(os, "open", os_open)
        mp.setattr(os, "unlink", unlink)
        faults = self

        class File(io.FileIO):
            pass

        real_open = builtins.open

        def b_open(file, mode="r", *a, **k):
            if isinstance(file, (str, bytes, os.PathLike)) and any(c in mode for c in "wax+"):
                op(f"create {Path(os.fspath(file)).name}", file)
                f = real_open(file, mode, *a, **k)
                return _FailingWrites(f, faults, Path(os.fspath(file)).name)
            return real_open(file, mode, *a, **k)

        mp.setattr(builtins, "open", b_open)
        mp.setattr(io, "open", b_open)
        self.op = op


class _FailingWrites:
    """A file object whose write() counts as an operation (and may fail)."""

    def __init__(self, f, faults, name):
        self._f, self._faults, self._name = f, faults, name

    def write(self, data):
        self._faults.op(f"write {self._name}")
        return self._f.write(data)

    def __enter__(self):
        return self

    def __exit__(self, *exc):
        self._f.close()

    def __getattr__(self, name):
        return getattr(self._f, name)

    def __iter__(self):
        return iter(self._f)


def _publish_ops(tmp_path, monkeypatch) -> list[str]:
    out, staging = _publish_case(tmp_path / "count")
    with monkeypatch.context() as mp:
        f = Faults(mp)
        outdir.publish(staging, NAMES)
    return f.ops


@pytest.mark.parametrize("code", ["ENOSPC", "EIO"])
def test_a_failure_at_every_write_and_rename_of_publishing_keeps_the_previous_result(tmp_path, monkeypatch, code,
                                                                                     capsys):
    ops = _publish_ops(tmp_path, monkeypatch)
    commit = ops.index("commit (unlink the journal)")
    assert sum(o.startswith("rename") for o in ops) == 2 * len(NAMES) - 1 and commit > 0  # the dry run saw them
    assert {"fsync a.png", "fsync report.json", "link .dora_publish.json"} <= set(ops)
    for k, label in enumerate(ops):
        out, staging = _publish_case(tmp_path / f"case{k}")
        before = visible(out)
        with monkeypatch.context() as mp:
            f = Faults(mp, fail_at=k, code=CODES[code])
            if k <= commit:
                with pytest.raises(WriteError) as e:
                    outdir.publish(staging, NAMES)
            else:  # after the commit only the last fsync is left: the new result stands, with a warning
                outdir.publish(staging, NAMES)
        assert f.failed == label
        left = sorted(p.name for p in out.iterdir() if p.name.startswith(".dora"))
        if k <= commit:
            msg = str(e.value)
            assert "\n" not in msg and os.strerror(CODES[code]) in msg and f"({code})" in msg, msg
            assert str(out) in msg and "needs up to" in msg and "holds what it held before" in msg, msg
            assert "Fix:" in msg
            assert visible(out) == before, (k, label)  # the previous result, whole
            assert left == [], (k, label, left)  # no staging, backup or journal left
        else:
            assert (out / "new_only.json").read_bytes().startswith(b"new"), (k, label)
            assert "flushing the folder to disk failed" in capsys.readouterr().err


# ============================================================================ 2. ENOSPC and EIO: the staged files


def _exr_failure(code, stem, real):
    def write(f, path):
        if Path(path).name.startswith(f".{stem}."):
            raise RuntimeError(f'Failed to write pixel data to image file "{path}". {os.strerror(code)}.')
        return real(f, path)
    return write


@pytest.mark.parametrize("code", ["ENOSPC", "EIO"])
@pytest.mark.parametrize("where", ["write", "rename"])
def test_a_failure_at_each_staged_file_is_one_line_and_keeps_the_previous_result(cap, old_result, monkeypatch,
                                                                                  capsys, code, where):
    from dora_face.core import fileio

    out, before = old_result
    real_replace, real_open = os.replace, builtins.open
    for name in OUTPUT_FILES:
        stem, suffix = name.rsplit(".", 1)
        with monkeypatch.context() as mp:
            if where == "rename":  # the staged file's own atomic rename (core/fileio.py atomic_path)
                def replace(a, b, name=name):
                    if Path(b).name == name and Path(b).parent.name.startswith(outdir.STAGING_PREFIX):
                        raise OSError(CODES[code], os.strerror(CODES[code]))
                    return real_replace(a, b)
                mp.setattr(os, "replace", replace)
            elif suffix == "exr":  # OpenEXR writes the file itself and says so with a RuntimeError
                mp.setattr(fileio, "_exr_write", _exr_failure(CODES[code], stem, fileio._exr_write))
            else:  # the data: the first write into the staged file's temporary fails
                def b_open(file, mode="r", *a, name=name, stem=stem, **k):
                    f = real_open(file, mode, *a, **k)
                    p = Path(os.fspath(file)) if isinstance(file, (str, os.PathLike)) else None
                    if p is not None and "w" in mode and p.name.startswith(f".{stem}.") and \
                            p.parent.name.startswith(outdir.STAGING_PREFIX):
                        f.close()
                        raise OSError(CODES[code], os.strerror(CODES[code]))
                    return f
                mp.setattr(builtins, "open", b_open)
                mp.setattr(io, "open", b_open)
            rc = cli_main(["reconstruct", str(cap), "--out", str(out), "--force", "--seed", "2"] + FAST)
        error_line(capsys, rc, f"{out / name}: could not be written", os.strerror(CODES[code]), "needs up to",
                   f"in {out}", "holds what it held before", "Fix:")
        assert snapshot(out) == before, name  # untouched, and no staging or lock left


def test_a_capture_read_with_an_io_error_is_one_line_before_anything_is_written(cap, tmp_path, monkeypatch, capsys):
    target = str(cap / "image" / "00001.png")
    real_open = builtins.open

    def b_open(file, mode="r", *a, **k):
        if isinstance(file, (str, os.PathLike)) and os.path.abspath(os.fspath(file)) == target:
            raise OSError(errno.EIO, os.strerror(errno.EIO), target)
        return real_open(file, mode, *a, **k)

    monkeypatch.setattr(builtins, "open", b_open)
    monkeypatch.setattr(io, "open", b_open)
    out = tmp_path / "never"
    rc = cli_main(["reconstruct", str(cap), "--out", str(out)] + FAST + ["--views", "8"])
    one_line_error(capsys, rc, "00001.png", "Input/output error (EIO)", "check the disk")
    assert not out.exists()


# ============================================================================ 2. ENOSPC and EIO: the cache


def _views(cap_dir):
    from dora_face.core.capture import load_capture

    c = load_capture(cap_dir)
    return c.mesh, [f.camera for f in c.frames[:3]]


def _same(a, b) -> bool:
    return all(np.array_equal(x.pix, y.pix) and np.array_equal(x.uv, y.uv) for x, y in zip(a, b))


@pytest.mark.parametrize("code", ["ENOSPC", "EIO"])
def test_a_failure_at_every_write_of_the_cache_never_fails_the_run(tiny_capture_dir, tmp_path, monkeypatch, code,
                                                                   capsys):
    from dora_face.core.raster import rasterize_views

    mesh, cams = _views(tiny_capture_dir)
    truth = rasterize_views(mesh, cams[:1], None)
    in_cache = lambda label, path: True
    with monkeypatch.context() as mp:
        f = Faults(mp, only=in_cache)
        rasterize_views(mesh, cams[:1], tmp_path / "count")
    ops = f.ops
    assert any(o.startswith("write") for o in ops) and any(o.startswith("rename") for o in ops), ops
    for k, label in enumerate(ops):
        d = tmp_path / f"c{k}"  # created by the cache's first write, as in the dry run
        with monkeypatch.context() as mp:
            f = Faults(mp, fail_at=k, code=CODES[code], only=in_cache)
            got = rasterize_views(mesh, cams[:1], d)
        assert f.failed.split()[0] == label.split()[0] and _same(got, truth), (k, label)  # (names vary)
        left = list(d.iterdir()) if d.exists() else []
        assert not [p.name for p in left if p.name.endswith(".tmp")], (k, label)  # no partial file left
        err = capsys.readouterr().err
        # nothing to evict here: skipped, with one warning that names the folder and the reason
        assert err.count("dora: warning: the rasterization cache") == 1 and str(d) in err, (k, label, err)
        assert os.strerror(CODES[code]) in err and "goes on without caching" in err


def test_a_full_cache_evicts_the_least_recently_used_entries_and_goes_on(tiny_capture_dir, tmp_path, monkeypatch,
                                                                         capsys):
    from dora_face.core import fileio
    from dora_face.core.raster import rasterize_views

    mesh, cams = _views(tiny_capture_dir)
    d = tmp_path / "cache"
    d.mkdir()
    old = []
    for i in range(4):  # four entries of earlier jobs, oldest first, each larger than this job's three
        p = d / f"gbuffer_old{i}.npz"
        p.write_bytes(b"x" * 4_000_000)
        os.utime(p, (1000 + i, 1000 + i))
        old.append(p)
    real = fileio.atomic_path
    calls = []

    def full_once(path):  # the first write finds the disk full
        calls.append(path)
        if len(calls) == 1:
            raise OSError(errno.ENOSPC, os.strerror(errno.ENOSPC))
        return real(path)

    monkeypatch.setattr(fileio, "atomic_path", full_once)
    got = rasterize_views(mesh, cams, d)
    assert _same(got, rasterize_views(mesh, cams, None))
    assert not old[0].exists()  # the least recently used went first ...
    assert all(p.exists() for p in old[1:])  # ... and only as much as this job needs
    assert len(list(d.glob("gbuffer_*.npz"))) >= len(cams) + 1
    assert "warning" not in capsys.readouterr().err  # evicting was enough: no warning


def test_a_cache_folder_that_cannot_be_created_on_a_full_disk_is_skipped(tmp_path, monkeypatch, capsys):
    from dora_face.core.raster import default_cache_dir

    real_mkdir = os.mkdir

    def mkdir(path, *a, **k):
        if "full" in os.fspath(path):
            raise OSError(errno.ENOSPC, os.strerror(errno.ENOSPC), os.fspath(path))
        return real_mkdir(path, *a, **k)

    monkeypatch.setattr(os, "mkdir", mkdir)
    assert default_cache_dir(root=tmp_path / "full") is None
    assert "goes on without caching" in capsys.readouterr().err


# ============================================================================ 2. one real small filesystem


@pytest.fixture
def tmpfs(tmp_path):
    """A 4 MiB tmpfs, where the machine lets us mount one (root, mount allowed); skipped with the reason if not."""
    d = tmp_path / "disk"
    d.mkdir()
    if shutil.which("mount") is None or os.geteuid() != 0:
        pytest.skip("a real small filesystem needs root and mount(8): not a pass, not run here")
    r = subprocess.run(["mount", "-t", "tmpfs", "-o", "size=4m", "tmpfs", str(d)], capture_output=True, text=True)
    if r.returncode != 0:
        pytest.skip(f"mount -t tmpfs was refused here ({r.stderr.strip() or r.returncode}): not a pass, not run")
    yield d
    subprocess.run(["umount", "-l", str(d)], capture_output=True)


def _fill(disk: Path, leave: int) -> None:
    free = shutil.disk_usage(disk).free
    with open(disk / "filler", "wb") as f:
        f.write(b"\0" * max(0, free - leave))


def test_a_real_full_disk_keeps_the_previous_result_and_the_cache_goes_on(cap, tmpfs, tmp_path, capsys):
    out = tmpfs / "out"
    assert cli_main(["reconstruct", str(cap), "--out", str(out), "--cache-dir", str(tmp_path / "c1"),
                     "--seed", "1"] + FAST) == 0
    before = snapshot(out)
    capsys.readouterr()
    _fill(tmpfs, leave=40_000)  # room for a few files of a 128^2 result, not for all of them
    rc = cli_main(["reconstruct", str(cap), "--out", str(out), "--force", "--cache-dir", str(tmp_path / "c1"),
                   "--seed", "2", "--method", "optimize", "--resolution", "128", "--steps", "2", "--views", "4"])
    error_line(capsys, rc, f"{out}/", "could not be written", "No space left on device (ENOSPC)", "needs up to",
               f"in {out}", "free there", "holds what it held before")
    assert snapshot(out) == before  # the previous result, and nothing of the new one
    # the cache on the full disk: the run goes on (its result elsewhere), with one warning
    (tmpfs / "filler").unlink()
    _fill(tmpfs, leave=8_000)
    good = tmp_path / "good"
    assert cli_main(["reconstruct", str(cap), "--out", str(good), "--cache-dir", str(tmpfs / "cache"),
                     "--seed", "3"] + FAST) == 0
    err = capsys.readouterr().err
    assert "dora: warning: the rasterization cache" in err and "No space left on device" in err, err
    assert (good / "report.json").is_file()


# ============================================================================ 4. the memory estimate


def test_the_estimate_is_printed_before_sampling_and_kept_in_the_report(cap, tmp_path, capsys):
    out = tmp_path / "o"
    assert cli_main(["reconstruct", str(cap), "--out", str(out)] + FAST) == 0
    printed = capsys.readouterr().out
    line = next(l for l in printed.splitlines() if "estimate: peak memory" in l)
    assert "GB available RAM" in line and "about" in line and "4 views" in line
    assert printed.index("estimate:") < printed.index("rasterizing")  # before any frame is used
    rep = json.loads((out / "report.json").read_text())
    assert rep["estimate"]["peak_gb"] > 0 and rep["estimate"]["job"]["views"] == 4


def test_more_memory_than_the_machine_has_is_refused_saying_what_fits(cap, tmp_path, monkeypatch, capsys):
    import re

    from dora_face.core import resources
    from dora_face.core.settings import ReconstructConfig

    out = tmp_path / "o"
    argv = ["reconstruct", str(cap), "--out", str(out), "--method", "optimize", "--resolution", "256",
            "--steps", "2", "--views", "8"]

    def need(**kw):
        cfg = ReconstructConfig(capture=cap, out=out, method="optimize", steps=2, **({"resolution": 256, "views": 8}
                                                                                      | kw))
        return resources.estimate(resources.job_for_config(cfg), available=None).peak_bytes

    full = need()
    # a little less than the run needs: both one view fewer... and half the resolution would fit
    room = int(full - 0.5 * min(full - need(views=1), full - need(resolution=128)))
    monkeypatch.setenv(resources.AVAILABLE_ENV, str(room))
    rc = cli_main(argv)
    err = one_line_error(capsys, rc, "this run needs about", "GB available RAM now", "--views", "--resolution",
                         "--device cuda", "--force-memory")
    assert not out.exists()  # refused before anything was created
    views = int(re.search(r"--views (\d+)", err).group(1))
    res = int(re.search(r"--resolution (\d+)", err).group(1))
    assert views < 8 and res < 256
    assert need(views=views) <= room and need(resolution=res) <= room  # each suggestion does fit
    assert cli_main(argv + ["--force-memory"]) == 0  # --force-memory runs it all the same
    assert (out / "report.json").is_file()


def test_the_estimate_grows_with_the_work_and_matches_the_measured_peaks():
    from dora_face.core import resources
    from dora_face.core.resources import Job

    # `dora bench memory` (docs/reconstruction.md, "Memory known up front"): 20 views of 960x720 (4.62 M face
    # pixels) at 1K and 2K, 20 views of 640x480 (2.05 M) at 1K; the peaks each fresh process measured (VmHWM)
    demo = Job(pixels=4_621_560, views=20, frame_pixels=20 * 960 * 720, resolution=1024, method="dps", window=320,
               windows=16, batch=2, prior_width=1.0, steps=50, refine=30, device="cpu", threads=2)
    small_frames = Job(**(vars(demo) | {"pixels": 2_054_021, "frame_pixels": 20 * 640 * 480}))
    two_k = Job(**(vars(demo) | {"resolution": 2048, "windows": 64}))
    for job, measured in ((demo, 5.55), (small_frames, 3.31), (two_k, 6.57)):
        est = resources.estimate(job, available=None).peak_bytes / resources.GB
        assert abs(est / measured - 1) <= 0.15, (est, measured)
    est = resources.estimate(demo, available=None)
    more_views = resources.estimate(Job(**(vars(demo) | {"views": 40, "pixels": 9_243_120})), available=None)
    four_k = resources.estimate(Job(**(vars(demo) | {"resolution": 4096, "windows": 256})), available=None)
    assert more_views.peak_bytes > est.peak_bytes and four_k.peak_bytes > est.peak_bytes
    assert four_k.time_s > 5 * est.time_s


def test_the_estimate_of_a_small_run_is_within_15_percent_of_its_measured_peak(cap, tmp_path):
    """A real run in its own process (its peak is its own: VmHWM, not the ru_maxrss it inherits from pytest): the estimate printed before sampling against
    the peak measured at the end."""
    out = tmp_path / "m"
    r = subprocess.run([sys.executable, "-m", "dora_face.core.cli", "reconstruct", str(cap), "--out", str(out),
                        "--resolution", "64", "--steps", "2", "--views", "8", "--refine", "2",
                        "--prior", str(_tiny_prior(tmp_path))], env=ENV, capture_output=True, text=True, timeout=600)
    assert r.returncode == 0, r.stderr[-2000:]
    rep = json.loads((out / "report.json").read_text())
    ratio = rep["estimate"]["peak_gb"] / rep["peak_rss_gb"]
    assert 0.85 <= ratio <= 1.15, (rep["estimate"]["peak_gb"], rep["peak_rss_gb"])


def _tiny_prior(tmp_path: Path) -> Path:
    import torch

    from dora_face.core.prior.checkpoint import save_prior
    from dora_face.core.prior.config import get_config
    from dora_face.core.prior.edm import Prior

    torch.manual_seed(0)
    path = tmp_path / "tiny.safetensors"
    save_prior(Prior(get_config("tiny", map_resolution=64)), path)
    return path


def test_the_estimate_needs_no_torch_and_reads_the_prior_from_its_header(cap, tmp_path):
    code = ("import sys; from pathlib import Path; from dora_face.core import resources, settings; "
            f"cfg = settings.ReconstructConfig(capture=Path({str(cap)!r}), out=Path('o'), views=8); "
            "e = resources.estimate(resources.job_for_config(cfg)); "
            "print(e.job.resolution, e.job.window, e.job.windows, round(e.job.prior_width, 3)); "
            "sys.exit(1 if 'torch' in sys.modules else 0)")
    r = subprocess.run([sys.executable, "-c", code], env=ENV, capture_output=True, text=True, timeout=120)
    assert r.returncode == 0, r.stdout + r.stderr
    assert r.stdout.split() == ["1024", "320", "16", "1.0"]  # the demo prior's 1K maps, its tiling


def test_the_peak_memory_of_a_child_of_a_large_process_is_its_own():
    """ru_maxrss carries a parent's peak across fork and exec (Linux): a run started by Blender or a benchmark's
    driver would report its parent's size. peak_rss_bytes is the process's own."""
    import numpy as np

    big = np.ones(600 * 2**20 // 8)  # this process: 600 MB more
    big += 1
    code = "from dora_face.core import resources; print(resources.peak_rss_bytes())"
    r = subprocess.run([sys.executable, "-c", code], env=ENV, capture_output=True, text=True, timeout=120)
    assert r.returncode == 0, r.stderr
    from dora_face.core import resources

    assert int(r.stdout) < 300 * 2**20 < 600 * 2**20 < resources.peak_rss_bytes()
    del big
