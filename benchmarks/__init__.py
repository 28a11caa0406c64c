"""Benchmarks that are not part of the shipped extension (excluded from the zip by blender_manifest.toml).

- ood_skin: an out-of-distribution skin texture model, independent of core/skin/;
- subjects: benchmark captures made from it (and the in-distribution demo subject);
- fidelity: `dora bench fidelity`, the table every change to reconstruction is measured by;
- bench: the `dora bench` command (render, reconstruct, fidelity), found by core/cli.py through the
  `dora_face.commands` entry point (pyproject.toml); cases: each case in its own process, best-of timing;
- import_benchmark: time and memory of an imported image_v1 prior (`python -m dora_face.benchmarks.import_benchmark`).
"""
