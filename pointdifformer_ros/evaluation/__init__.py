"""Evaluation: replay runners, baselines, metrics, robustness perturbations, plots, reports."""
