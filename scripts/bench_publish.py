"""What the durable publish costs: publishing a result folder with and without its fsyncs, in milliseconds.

    python scripts/bench_publish.py [--resolution 1024] [--repeats 5] [--dir DIR]

Each repeat stages a result of the size `dora reconstruct` writes at that resolution (incompressible bytes, so
the disk sees the whole upper bound, core/resources.py result_bytes), replacing the previous one in DIR (default:
a temporary folder under the current directory; /tmp is often a tmpfs, where fsync costs nothing), then times
`core.outdir.publish`: once as it is, once with os.fsync made a no-op. Prints the medians, and how long the
journal stood (the window in which a SIGKILL or a power cut leaves a publish for `recover` to undo).
"""

from __future__ import annotations

import argparse
import os
import statistics
import sys
import tempfile
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[2]))  # the checkout as the package dora_face

from dora_face.core import outdir  # noqa: E402
from dora_face.core.settings import EXR_MAPS, MAP_FILES, OUTPUT_FILES  # noqa: E402


def file_sizes(n: int) -> dict[str, int]:
    sizes = {}
    for name, (stem, ch) in MAP_FILES.items():
        sizes[f"{stem}.png"] = n * n * ch * 2
        if name in EXR_MAPS:
            sizes[f"{stem}.exr"] = n * n * ch * 4
    sizes |= {"confidence.png": n * n * 2, "preview.png": 1280 * 640 * 3, "lighting.json": 2_000,
              "report.json": 40_000}
    assert set(sizes) == set(OUTPUT_FILES)
    return sizes


def one(out: Path, sizes: dict[str, int], durable: bool) -> dict[str, float]:
    staging = outdir.prepare(out)
    for name, size in sizes.items():
        with open(staging.path / name, "wb") as f:
            f.write(os.urandom(size))
    real_fsync, real_link, real_unlink = os.fsync, os.link, os.unlink
    t = {"files_fsync": 0.0}
    marks = {}

    def fsync(fd):
        t0 = time.perf_counter()
        if durable:
            real_fsync(fd)
        if "link" not in marks:  # before the journal: the staged files and folder
            t["files_fsync"] += time.perf_counter() - t0

    def link(a, b):
        real_link(a, b)
        marks["link"] = time.perf_counter()

    def unlink(p, *a, **k):
        real_unlink(p, *a, **k)
        if Path(p).name == outdir.JOURNAL:
            marks["commit"] = time.perf_counter()

    os.fsync, os.link, os.unlink = fsync, link, unlink
    try:
        t0 = time.perf_counter()
        outdir.publish(staging, list(sizes))
        t["total"] = time.perf_counter() - t0
    finally:
        os.fsync, os.link, os.unlink = real_fsync, real_link, real_unlink
    t["journal_window"] = marks["commit"] - marks["link"]
    return t


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--resolution", type=int, default=1024)
    ap.add_argument("--repeats", type=int, default=5)
    ap.add_argument("--dir", type=Path, default=None, help="where to publish (default: a temporary folder here)")
    args = ap.parse_args(argv)
    sizes = file_sizes(args.resolution)
    base = args.dir or Path.cwd()
    with tempfile.TemporaryDirectory(prefix=".bench_publish_", dir=base) as tmp:
        out = Path(tmp) / "out"
        runs = {True: [], False: []}
        for i in range(args.repeats + 1):  # the first pair warms up (creates the old result)
            for durable in (True, False):
                r = one(out, sizes, durable)
                if i:
                    runs[durable].append(r)
    med = lambda rs, k: statistics.median(r[k] for r in rs) * 1000
    mb = sum(sizes.values()) / 1e6
    print(f"publish of a {args.resolution}^2 result ({len(sizes)} files, {mb:.0f} MB) into {base}, median of "
          f"{args.repeats}:")
    d, n = runs[True], runs[False]
    print(f"  durable publish: {med(d, 'total'):.1f} ms (fsync of the staged files and folder "
          f"{med(d, 'files_fsync'):.1f} ms; journal standing {med(d, 'journal_window'):.1f} ms)")
    print(f"  without fsync:   {med(n, 'total'):.1f} ms (journal standing {med(n, 'journal_window'):.1f} ms)")
    return 0


if __name__ == "__main__":
    sys.exit(main())
