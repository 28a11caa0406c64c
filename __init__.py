"""DoRA Face Capture: the Blender extension entry. Registers and unregisters everything, leaving nothing behind.

The layers, each importing only the ones below it:

    this file (registration) -> operators/, panels/ -> dora_addon/ -> core/

The repository root is also the Python package `dora_face`; importing it must
not need bpy, so everything of Blender is imported inside register().

Registered: the PropertyGroups and their Scene/WindowManager properties, the
preferences, the operators, the panels, a persistent load_pre handler (stop a
running job before another file replaces the scene, and say so) with its
load_post partner (report it in the new file), and the extension's
site-packages on sys.path. Unregister removes all of it in reverse order,
after stopping a running job (its timer), a running pip install and the CUDA
probe, and can be repeated: register -> unregister -> register -> unregister works.
"""

_registered: list = []
_notice: list[str] = []  # the message of a job that opening a file cancelled, reported after the load


def _modules():
    from .dora_addon import preferences, properties
    from .operators import (_common, build_material, cancel_job, demo_capture, export_engines, import_capture,
                            install_dependencies, new_capture, prepare_ict, preview_hdri, reconstruct_appearance,
                            register_face, show_confidence)
    from .panels import main as panel_main

    return (properties, preferences, _common, import_capture, register_face, new_capture, reconstruct_appearance,
            cancel_job, preview_hdri, install_dependencies, build_material, show_confidence, export_engines,
            prepare_ict, demo_capture, panel_main)


def classes() -> list[type]:
    return [cls for m in _modules() for cls in m.CLASSES]


def _on_load_pre(*_args):
    # The job's result belongs to the old file's objects: stop it, and tell the user why it stopped.
    from .dora_addon import jobs

    job = jobs.interrupt("another .blend file was opened while it ran; no maps were applied. "
                         "Fix: reconstruct again in the new file")
    if job is not None:
        _notice.append(f"{job.name} {job.message}")
        print(f"DoRA WARNING: {_notice[-1]}")


def _on_load_post(*_args):
    from .dora_addon import jobs
    from .operators._common import report_later

    while _notice:
        msg = _notice.pop(0)
        jobs.show_message("CANCELLED", msg)
        report_later("WARNING", msg)


def _handlers():
    import bpy

    return ((bpy.app.handlers.load_pre, _on_load_pre), (bpy.app.handlers.load_post, _on_load_post))


def _timers():
    from .dora_addon import jobs, preferences
    from .operators import install_dependencies

    return (jobs._tick, *preferences.TIMERS, *install_dependencies.TIMERS)


def _use_blender_cache_dir() -> None:
    """Installed as an extension, the G-buffer cache lives in the extension's user folder (kept across updates,
    removed with the extension), unless $DORA_CACHE_DIR names one."""
    import os

    import bpy

    from .core import cache

    if __package__.startswith("bl_ext.") and not os.environ.get(cache.CACHE_ENV):
        cache.set_cache_root(bpy.utils.extension_path_user(__package__, path="cache", create=True))


def register() -> None:
    import bpy

    from .dora_addon import deps, properties

    if _registered:  # registered already (e.g. a second enable without disable)
        return
    deps.add_site_packages()
    deps.status(refresh=True)
    _use_blender_cache_dir()
    try:
        for cls in classes():
            bpy.utils.register_class(cls)
            _registered.append(cls)
        properties.register_props()
        for handler_list, fn in _handlers():
            bpy.app.handlers.persistent(fn)  # survive the file loads they watch
            if fn not in handler_list:
                handler_list.append(fn)
    except Exception:
        unregister()
        raise


def unregister() -> None:
    import bpy

    from .dora_addon import deps, jobs, properties

    jobs.shutdown()
    deps.shutdown()
    for fn in _timers():
        if bpy.app.timers.is_registered(fn):
            bpy.app.timers.unregister(fn)
    for handler_list, fn in _handlers():
        while fn in handler_list:
            handler_list.remove(fn)
    properties.unregister_props()
    for cls in reversed(_registered):
        try:
            bpy.utils.unregister_class(cls)
        except RuntimeError:
            pass
    _registered.clear()
    _notice.clear()
    deps.remove_site_packages()
