"""The training wing: what makes and judges a prior, never run by a user of the extension, and left out of its zip
(blender_manifest.toml excludes /training/).

- procedural.py: scan datasets of procedural subjects (the generator is core/skin), contact sheets, `dora make-dataset`
- dataset.py: scan folders -> random patches in model space, region crops
- train.py: EDM training (single process or torchrun DDP), resume, EMA, `dora train-prior`
- prior_eval.py: the prior's own evaluation (samples vs held-out data, `dora eval-prior`); reconstruction
  metrics are core/evaluate.py
- plots.py, benchmark.py, toydata.py: loss curves, the network's speed, toy scan folders for tests

Arrows point one way: training imports core, nothing in core imports training (core/cli.py finds these commands
by name, at run time, and says so when the folder is absent).
"""
