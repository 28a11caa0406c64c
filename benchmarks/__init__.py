"""Benchmarks that are not part of the shipped extension (excluded from the zip by blender_manifest.toml).

- ood_skin: an out-of-distribution skin texture model, independent of core/skin/;
- subjects: benchmark captures made from it (and the in-distribution demo subject);
- fidelity: `dora bench fidelity`, the table every change to reconstruction is measured by.
"""
