"""Run the reconstruction comparisons of the README's "Results" on one synthetic capture, one after the other,
and print them as a Markdown table (held-out views and maps vs truth, seams, wall time, peak memory).

    python scripts/experiments.py CAPTURE OUT_DIR NAME[=OPTIONS] ...
    python scripts/experiments.py runs/exp/capture runs/exp "zeta1=--zeta 1" "zeta10=--zeta 10" \
        "optimize=--method optimize" "nooverlap=--no-overlap"

Each NAME reconstructs into OUT_DIR/NAME with `dora reconstruct CAPTURE --holdout 4` plus its OPTIONS (the
log in OUT_DIR/NAME.log) and is evaluated by `dora evaluate` (OUT_DIR/NAME/metrics.json). A NAME whose
metrics.json exists is not run again; `--table-only` just prints the table of what is there.
"""

from __future__ import annotations

import argparse
import json
import shlex
import subprocess
import sys
import time
from pathlib import Path

COLUMNS = ["held-out PSNR", "SSIM", "diffuse PSNR", "specular PSNR", "normal error", "seam (diffuse)", "wall",
           "peak RSS"]


def run_one(capture: Path, out: Path, name: str, options: list[str], holdout: int) -> None:
    rec = out / name
    if (rec / "metrics.json").is_file():
        print(f"[experiments] {name}: done before, kept", flush=True)
        return
    dora = [sys.executable, "-m", "dora_face.core.cli"]
    cmd = dora + ["reconstruct", str(capture), "--out", str(rec), "--holdout", str(holdout), "--force"] + options
    t = time.perf_counter()
    print(f"[experiments] {name}: {shlex.join(cmd[3:])}", flush=True)
    with open(out / f"{name}.log", "w") as log:
        subprocess.run(cmd, stdout=log, stderr=subprocess.STDOUT, check=True)
        subprocess.run(dora + ["evaluate", str(capture), str(rec), "--json", str(rec / "metrics.json")],
                       stdout=log, stderr=subprocess.STDOUT, check=True)
    print(f"[experiments] {name}: {time.perf_counter() - t:.0f} s", flush=True)


def row(rec: Path) -> list[str]:
    m = json.loads((rec / "metrics.json").read_text())
    r = json.loads((rec / "report.json").read_text())
    return [f"{m['psnr']:.2f} dB", f"{m['ssim']:.4f}", f"{m['diffuse_psnr']:.2f} dB", f"{m['specular_psnr']:.2f} dB",
            f"{m['normal_angle_deg']:.2f} deg", f"{m['seam_score_diffuse']:.3f}",
            f"{r['timings_s']['total'] / 60:.1f} min", f"{r['peak_rss_gb']:.2f} GB"]


def table(out: Path, runs: list[tuple[str, str]]) -> str:
    lines = ["| run | options | " + " | ".join(COLUMNS) + " |", "| --- | --- |" + " --- |" * len(COLUMNS)]
    for name, opts in runs:
        if (out / name / "metrics.json").is_file():
            lines.append(f"| {name} | `{opts}` | " + " | ".join(row(out / name)) + " |")
    return "\n".join(lines)


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("capture", type=Path)
    ap.add_argument("out", type=Path)
    ap.add_argument("runs", nargs="+", help="NAME=OPTIONS (OPTIONS as for `dora reconstruct`)")
    ap.add_argument("--holdout", type=int, default=4)
    ap.add_argument("--table-only", action="store_true")
    args = ap.parse_args()
    args.out.mkdir(parents=True, exist_ok=True)
    runs = []
    for spec in args.runs:
        name, _, opts = spec.partition("=")
        runs.append((name, opts))
        if not args.table_only:
            run_one(args.capture, args.out, name, shlex.split(opts), args.holdout)
    print(table(args.out, runs))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
