"""The extension as a user gets it: the built zip installs, enables, disables and re-enables in real bpy 4.5,
registers and unregisters twice without leftovers, registers with torch missing; the core never imports bpy."""

from __future__ import annotations

import ast
import posixpath
import re
import subprocess
import sys
import zipfile
from pathlib import Path

import pytest

sys.path.insert(0, str(Path(__file__).resolve().parent))
import blender_support as bs  # noqa: E402

ID = "dora_face"
MODULE = f"bl_ext.user_default.{ID}"


@pytest.fixture(scope="module")
def built_zip(tmp_path_factory):
    return bs.build_zip(tmp_path_factory.mktemp("dist"))


# ----------------------------------------------------------------------------- build


def test_blender_tool_and_fallback_builder_make_the_same_zip(tmp_path):
    a = bs.build_zip(tmp_path / "bpy", tool="bpy")
    b = bs.build_zip(tmp_path / "python", tool="python")
    assert a.name == b.name == f"{ID}-0.1.0.zip"
    with zipfile.ZipFile(a) as za, zipfile.ZipFile(b) as zb:
        assert za.namelist() == zb.namelist()
        for n in za.namelist():
            assert za.read(n) == zb.read(n), n
    assert a.read_bytes() == b.read_bytes()


def test_zip_holds_the_extension_and_the_core_but_no_dev_files(built_zip):
    names = set(zipfile.ZipFile(built_zip).namelist())
    for required in ("blender_manifest.toml", "__init__.py", "batch.py", "core/api.py", "core/mesh.py",
                     "dora_addon/builders/materials.py", "operators/reconstruct_appearance.py", "panels/main.py",
                     "README.md", "docs/capture_format.md", "docs/blender.md"):
        assert required in names, required
    for n in names:
        assert not n.startswith(("tests/", ".venv/", ".git/", ".ci/", "scripts/", "dist/", "benchmarks/")), n
        assert "__pycache__" not in n and not n.endswith(".pyc"), n
    assert "pyproject.toml" not in names
    weights = {p.relative_to(bs.REPO).as_posix() for p in (bs.REPO / "core/prior/weights").glob("*.safetensors")}
    assert weights <= names  # the shipped demo prior travels with the extension


def markdown_links(text: str) -> list[str]:
    """The relative link targets of a Markdown text ([text](target) and ![alt](target)), outside code."""
    text = re.sub(r"```.*?```", "", text, flags=re.S)
    text = re.sub(r"`[^`\n]*`", "", text)
    out = []
    for target in re.findall(r"\]\(([^)\s]+)(?:\s+\"[^\"]*\")?\)", text):
        if re.match(r"^[a-zA-Z][a-zA-Z0-9+.-]*:", target) or target.startswith("#"):
            continue  # a URL, a mailto:, an anchor in the same page
        out.append(target.split("#")[0])
    return [t for t in out if t]


def test_every_relative_link_in_the_zips_docs_resolves_inside_the_zip(built_zip):
    """README.md and docs/*.md travel in the zip; each picture or page they link is in the zip too."""
    with zipfile.ZipFile(built_zip) as z:
        names = set(z.namelist())
        docs = [n for n in names if n.endswith(".md") and (n == "README.md" or n.startswith("docs/"))]
        assert "README.md" in docs and "docs/capture.md" in docs
        broken, checked = [], 0
        for md in docs:
            for target in markdown_links(z.read(md).decode()):
                resolved = posixpath.normpath(posixpath.join(posixpath.dirname(md), target))
                checked += 1
                if resolved not in names and not any(n.startswith(resolved.rstrip("/") + "/") for n in names):
                    broken.append(f"{md} -> {target}")
    assert checked > 10 and not broken, broken


def test_markdown_links_reads_links_not_code():
    text = "see [a](docs/a.md#x), ![p](images/p.png \"t\") and [w](https://x.org/y)\n`f(x)[1](2)`\n```\n[c](d)\n```"
    assert markdown_links(text) == ["docs/a.md", "images/p.png"]


def test_manifest_validates_with_blenders_tool():
    import importlib.util

    spec = importlib.util.spec_from_file_location("_be", bs.REPO / "scripts" / "build_extension.py")
    mod = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(mod)
    tool = mod.find_bpy_extension_tool()
    if tool is None:
        pytest.skip("the bpy module's extension tool is not installed")
    mod.fetch_wheels()  # the manifest's wheels must exist (wheels/ is fetched, not committed)
    r = subprocess.run([sys.executable, str(tool), "validate", str(bs.REPO)], capture_output=True, text=True)
    assert r.returncode == 0, r.stdout + r.stderr
    m = mod.read_manifest()
    assert m["blender_version_min"] == "4.2.0" and m["license"] == ["SPDX:GPL-3.0-or-later"]
    assert set(m["permissions"]) == {"files", "network"}


# ----------------------------------------------------------------------------- install, enable, disable


def child_install_enable_disable(zip_path: str) -> dict:
    import bpy  # noqa: I001 - bpy first: it puts addon_utils on sys.path
    import addon_utils

    r = {}
    bpy.ops.extensions.package_install_files(filepath=zip_path, repo="user_default", enable_on_install=True)
    r["enabled_after_install"] = MODULE in bpy.context.preferences.addons
    r["registered"] = hasattr(bpy.types.Scene, "dora") and hasattr(bpy.types, "DORA_PT_main")
    r["torch_imported_by_enable"] = "torch" in sys.modules
    prefs = bpy.context.preferences.addons[MODULE].preferences
    r["prefs"] = [prefs.device, prefs.threads, prefs.ict_dir]
    r["site_packages_on_path"] = any(p.endswith("site-packages") and ".user" in p and ID in p for p in sys.path)
    mod = sys.modules[MODULE]
    r["module_file"] = mod.__file__
    addon_utils.disable(MODULE)
    r["after_disable"] = bs.leftovers(MODULE)
    addon_utils.enable(MODULE)
    r["reenabled"] = hasattr(bpy.types.Scene, "dora") and MODULE in bpy.context.preferences.addons
    bpy.context.scene.dora.views = 7
    r["views"] = bpy.context.scene.dora.views
    addon_utils.disable(MODULE)
    r["after_second_disable"] = bs.leftovers(MODULE)
    return r


def test_built_zip_installs_enables_disables_and_reenables(built_zip, tmp_path):
    r = bs.run_child(__file__, "child_install_enable_disable", tmp_path, clean_exit=True, zip_path=str(built_zip))
    assert r["enabled_after_install"] and r["registered"]
    assert "/extensions/user_default/dora_face/" in r["module_file"]
    assert r["prefs"] == ["cpu", 0, ""]
    assert r["site_packages_on_path"]
    assert not r["torch_imported_by_enable"], "enabling must not import torch (seconds on the UI thread)"
    assert r["after_disable"] == []
    assert r["reenabled"] and r["views"] == 7
    assert r["after_second_disable"] == []


def child_register_twice() -> dict:
    import bpy

    import dora_face

    rounds = []
    for _ in range(2):
        dora_face.register()
        registered = bs.leftovers("dora_face")
        bpy.context.scene.dora.steps = 3
        dora_face.unregister()
        rounds.append({"while_registered": len(registered), "after": bs.leftovers("dora_face")})
    return {"rounds": rounds}


def test_register_unregister_twice_leaves_nothing_and_the_process_exits(tmp_path):
    # clean_exit: a leftover class or timer would make the child hang at exit (timeout = failure).
    r = bs.run_child(__file__, "child_register_twice", tmp_path, clean_exit=True, timeout=120)
    for rnd in r["rounds"]:
        assert rnd["while_registered"] >= 15  # classes, properties, handler, sys.path entry, operators
        assert rnd["after"] == []


def child_torch_missing(zip_path: str, capture_dir: str) -> dict:
    import bpy  # noqa: I001 - bpy first: it puts addon_utils on sys.path
    import addon_utils

    r = {"torch_importable": True}
    try:
        import torch  # noqa: F401
    except ModuleNotFoundError:
        r["torch_importable"] = False
    bpy.ops.extensions.package_install_files(filepath=zip_path, repo="user_default", enable_on_install=True)
    r["registered"] = hasattr(bpy.types.Scene, "dora") and hasattr(bpy.types, "DORA_PT_reconstruct")
    pref_mod = sys.modules[MODULE + ".dora_addon.preferences"]
    r["rows"] = pref_mod.status_rows()
    r["cuda"] = sys.modules[MODULE + ".dora_addon.deps"].cuda_state()[0]
    # A face object and a capture folder, so the operator gets past poll and reports.
    me = bpy.data.meshes.new("f")
    me.from_pydata([(0, 0, 0), (1, 0, 0), (0, 1, 0)], [], [(0, 1, 2)])
    ob = bpy.data.objects.new("f", me)
    bpy.context.scene.collection.objects.link(ob)
    s = bpy.context.scene.dora
    s.target, s.capture_dir = ob, capture_dir
    r["poll"] = bpy.ops.dora.reconstruct_appearance.poll()
    r["error"] = bs.op_error(bpy.ops.dora.reconstruct_appearance)
    s.capture_dir = str(Path(capture_dir))
    r["import_error"] = bs.op_error(bpy.ops.dora.import_capture)
    r["install_poll"] = bpy.ops.dora.install_dependencies.poll()
    r["install_error"] = bs.op_error(bpy.ops.dora.install_dependencies)
    addon_utils.disable(MODULE)
    r["after_disable"] = bs.leftovers(MODULE)
    return r


def test_registers_and_reports_clearly_with_torch_and_pillow_missing(built_zip, tmp_path):
    cap = tmp_path / "capture"
    cap.mkdir()
    (cap / "transforms.json").write_text("{}")
    r = bs.run_child(__file__, "child_torch_missing", tmp_path, block=["torch", "PIL"], clean_exit=True,
                     zip_path=str(built_zip), capture_dir=str(cap))
    assert r["torch_importable"] is False  # the blocker works: this is a Blender without torch (and Pillow)
    assert r["registered"]
    rows = {name: [version, found, required] for name, version, found, required in r["rows"]}
    assert rows["torch"] == ["not installed", False, True]
    assert rows["numpy"][1] is True and rows["numpy"][0][0].isdigit()
    assert r["poll"] is True
    assert "Missing Python packages: torch" in r["error"] and "pillow" in r["error"]
    assert "Install Dependencies" in r["error"]
    assert "Missing Python package: pillow" in r["import_error"]
    # bpy's default is offline: the installer refuses and says how to allow it.
    assert r["install_poll"] is True and "Online access is disabled" in r["install_error"]
    assert r["after_disable"] == []
    assert not list((cap).glob("dora_maps*")), "nothing may be written on bad input"


# ----------------------------------------------------------------------------- the core is bpy-free


def test_core_source_never_imports_bpy():
    offenders = []
    for path in sorted((bs.REPO / "core").rglob("*.py")):
        tree = ast.parse(path.read_text(), filename=str(path))
        for node in ast.walk(tree):
            names = []
            if isinstance(node, ast.Import):
                names = [a.name for a in node.names]
            elif isinstance(node, ast.ImportFrom) and node.module and node.level == 0:
                names = [node.module]
            for n in names:
                if n.split(".")[0] in ("bpy", "bmesh", "mathutils", "bpy_extras", "addon_utils", "gpu"):
                    offenders.append(f"{path.relative_to(bs.REPO)}:{node.lineno} imports {n}")
    assert offenders == []


def test_importing_the_package_and_core_needs_no_bpy():
    code = ("import sys, importlib, pkgutil, dora_face, dora_face.core as c\n"
            "for m in pkgutil.walk_packages(c.__path__, 'dora_face.core.'):\n"
            "    importlib.import_module(m.name)\n"
            "assert 'bpy' not in sys.modules, 'bpy was imported'\nprint('ok')")
    r = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, cwd=bs.REPO)
    assert r.returncode == 0 and "ok" in r.stdout, r.stderr[-2000:]


# ----------------------------------------------------------------------------- UI code against this Blender's API


def _layout_calls():
    """(function, keyword names, icon) of every UILayout call in panels/ and preferences.py (found with ast)."""
    layouts = {"layout", "col", "row", "box", "grid", "logbox", "self.layout"}
    calls = []
    for path in [*sorted((bs.REPO / "panels").glob("*.py")), bs.REPO / "dora_addon" / "preferences.py"]:
        for node in ast.walk(ast.parse(path.read_text())):
            if not (isinstance(node, ast.Call) and isinstance(node.func, ast.Attribute)):
                continue
            owner = ast.unparse(node.func.value)
            if owner not in layouts:
                continue
            kws = [k.arg for k in node.keywords]
            icon = next((k.value.value for k in node.keywords if k.arg == "icon" and isinstance(k.value, ast.Constant)),
                        None)
            calls.append((node.func.attr, kws, icon, f"{path.name}:{node.lineno}"))
    return calls


def child_layout_api(calls) -> dict:
    import bpy

    fns = bpy.types.UILayout.bl_rna.functions
    icons = set(fns["label"].parameters["icon"].enum_items.keys())
    bad = []
    for fn, kws, icon, where in calls:
        if fn not in fns:
            bad.append(f"{where}: UILayout.{fn} does not exist")
            continue
        params = set(fns[fn].parameters.keys())
        bad += [f"{where}: UILayout.{fn} has no parameter {k}" for k in kws if k not in params]
        if icon is not None and icon not in icons:
            bad.append(f"{where}: icon {icon} does not exist")
    return {"bad": bad, "n": len(calls)}


def test_panel_and_preferences_layout_calls_exist_in_this_blender(tmp_path):
    # Headless bpy cannot draw a panel; this checks every layout call against the real RNA API instead.
    calls = _layout_calls()
    r = bs.run_child(__file__, "child_layout_api", tmp_path, calls=calls)
    assert r["n"] >= 30 and r["bad"] == []
