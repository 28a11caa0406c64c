"""Rebuild core/registration/data/mediapipe_to_ict.json, the MediaPipe -> ICT landmark table.

Needs the `capture` extra (mediapipe==0.10.14) and the ICT template. Renders random ICT identities from
phone sweeps of known cameras, runs the detector, casts each landmark's ray into the known mesh and
averages the hits on the mean template (core/registration/correspondence.py explains each step).

    python scripts/build_landmark_table.py [--identities 10] [--views 20] [--out PATH]
"""

from __future__ import annotations

import argparse
import json
import time
from pathlib import Path

import numpy as np


def main() -> None:
    from dora_face.core.mesh import load_template
    from dora_face.core.registration.correspondence import TABLE_PATH, build_table

    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--identities", type=int, default=10)
    ap.add_argument("--views", type=int, default=20)
    ap.add_argument("--width", type=int, default=960)
    ap.add_argument("--height", type=int, default=720)
    ap.add_argument("--seed", type=int, default=1000, help="first identity seed (evaluation uses other seeds)")
    ap.add_argument("--out", type=Path, default=TABLE_PATH)
    a = ap.parse_args()
    t0 = time.perf_counter()
    table = build_table(load_template(), a.identities, a.views, a.width, a.height, a.seed)
    a.out.parent.mkdir(parents=True, exist_ok=True)
    a.out.write_text(json.dumps(table.to_json(), separators=(",", ":")) + "\n")
    s = table.sigma[table.valid]
    print(f"wrote {a.out}: {table.valid.sum()} landmarks with a surface point; spread (cm) median "
          f"{np.median(s):.3f}, p90 {np.percentile(s, 90):.3f}, max {s.max():.3f}; {time.perf_counter() - t0:.0f} s")


if __name__ == "__main__":
    main()
