"""Register and unregister everything the extension adds to Blender, leaving nothing behind.

Registered: the PropertyGroups and their Scene/WindowManager properties, the
preferences, the operators, the panels, one persistent load_pre handler
(cancel a running job before another file replaces the scene), and the
extension's site-packages on sys.path. Unregister removes all of it in reverse
order, after stopping a running job (its timer) and a running pip install,
and can be repeated: register -> unregister -> register -> unregister works.
"""

from __future__ import annotations

import bpy

from . import deps, jobs, preferences, properties
from ..operators import (_common, build_material, cancel_job, import_capture, install_dependencies, preview_hdri,
                         reconstruct_appearance, register_face)
from ..panels import main as panel_main

MODULES = (properties, preferences, _common, import_capture, register_face, reconstruct_appearance, cancel_job,
           preview_hdri, install_dependencies, build_material, panel_main)

_registered: list[type] = []


def classes() -> list[type]:
    return [cls for m in MODULES for cls in m.CLASSES]


@bpy.app.handlers.persistent
def _on_load_pre(*_args):
    # The job's result belongs to the old file's objects: stop it.
    jobs.shutdown()


HANDLERS = ((bpy.app.handlers.load_pre, _on_load_pre),)
TIMERS = (jobs._tick, *install_dependencies.TIMERS)


def register() -> None:
    if _registered:  # registered already (e.g. a second enable without disable)
        return
    deps.add_site_packages()
    deps.status(refresh=True)
    try:
        for cls in classes():
            bpy.utils.register_class(cls)
            _registered.append(cls)
        properties.register_props()
        for handler_list, fn in HANDLERS:
            if fn not in handler_list:
                handler_list.append(fn)
    except Exception:
        unregister()
        raise


def unregister() -> None:
    jobs.shutdown()
    deps.shutdown()
    for fn in TIMERS:
        if bpy.app.timers.is_registered(fn):
            bpy.app.timers.unregister(fn)
    for handler_list, fn in HANDLERS:
        while fn in handler_list:
            handler_list.remove(fn)
    properties.unregister_props()
    for cls in reversed(_registered):
        try:
            bpy.utils.unregister_class(cls)
        except RuntimeError:
            pass
    _registered.clear()
    deps.remove_site_packages()
