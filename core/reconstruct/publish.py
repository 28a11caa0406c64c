"""Staging and publishing, all or nothing: the engine's view of core/outdir.py (torch-free, so the readers
outside the engine - dora evaluate, batch.py, the Blender import - use it without importing torch)."""

from ..outdir import Staging, Writer, check_target, prepare, publish, recover  # noqa: F401
