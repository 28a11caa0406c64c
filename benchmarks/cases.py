"""Running a benchmark case: in a fresh spawned process, so that its peak resident memory (VmHWM: core.resources.peak_rss_bytes) is its own,
and the best of a few wall times. Used by bench.py, fidelity.py and training/benchmark.py."""

from __future__ import annotations

import multiprocessing as mp
import time


def peak_rss_mb() -> float:
    from ..core.resources import peak_rss_bytes

    return peak_rss_bytes() / 1024.0**2


def best_time(fn, repeat: int = 3) -> float:
    """Best of `repeat` wall times (s) after one warm-up call."""
    fn()
    best = float("inf")
    for _ in range(repeat):
        t = time.perf_counter()
        fn()
        best = min(best, time.perf_counter() - t)
    return best


def run_case(fn, *args) -> dict:
    """fn(q, *args) in a fresh process (so that its peak RSS is its own): what it puts on q. A case that dies
    without a result ends the benchmark with its exit code (its traceback is on stderr), instead of a wait."""
    import queue

    ctx = mp.get_context("spawn")
    q = ctx.Queue()
    p = ctx.Process(target=fn, args=(q, *args))
    p.start()
    while True:
        ended = not p.is_alive()  # before the wait: a result put before it ended is in the pipe by then
        try:
            out = q.get(timeout=1.0)
            break
        except queue.Empty:
            if ended:
                raise SystemExit(f"benchmark case {fn.__name__} ended without a result (exit code "
                                 f"{p.exitcode}; its error is above)") from None
    p.join()
    return out
