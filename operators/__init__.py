"""Operators: one module per user action, each thin: read settings, call core / jobs / scene, report."""
