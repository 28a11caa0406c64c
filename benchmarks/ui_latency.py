"""`dora bench ui`: the Blender side's draw-time work on the UI thread, timed (numbers, not pass/fail: the tests
check that the draw does not wait for the CUDA probe by what it shows, tests/test_blender_layers.py).

Each case runs in a fresh process with the bpy module (pip install -e '.[dev]') and the extension registered:
the preferences' first CUDA line (it starts the background probe and must return at once), the later lines
while the probe runs, and the probe's own time, with torch already loaded (after a job: the probe asks it on
its thread) and not (the probe runs a subprocess).
"""

from __future__ import annotations

import time

from .cases import run_case


def _case_cuda_line(q, load_torch: bool):
    import bpy  # noqa: F401 - the extension registers into it

    if load_torch:
        import torch  # noqa: F401

    from .. import register, unregister
    from ..dora_addon import deps, preferences

    register()
    try:
        t0 = time.perf_counter()
        first = preferences.cuda_line()
        first_s = time.perf_counter() - t0
        draws = []
        while deps.cuda_state()[0] in ("unknown", "probing") and time.perf_counter() - t0 < 120:
            t = time.perf_counter()
            preferences.cuda_line()
            draws.append(time.perf_counter() - t)
            time.sleep(0.02)
        probe_s = time.perf_counter() - t0
        q.put({"torch_loaded": load_torch, "first_line": first, "first_line_s": first_s,
               "draw_max_s": max(draws, default=0.0), "draws": len(draws), "probe_s": probe_s,
               "answer": preferences.cuda_line()})
    finally:
        unregister()


def bench_ui() -> dict:
    res = {}
    print("the preferences' CUDA line on the UI thread (the first starts the probe), bpy module, fresh process")
    for load_torch in (True, False):
        r = run_case(_case_cuda_line, load_torch)
        res["torch_loaded" if load_torch else "torch_not_loaded"] = r
        print(f"  torch {'loaded' if load_torch else 'not loaded'}: first line {1000 * r['first_line_s']:.1f} ms "
              f"({r['first_line']!r}), later lines at most {1000 * r['draw_max_s']:.2f} ms over {r['draws']} draws; "
              f"the probe answered in {r['probe_s']:.2f} s: {r['answer']!r}")
    return res
