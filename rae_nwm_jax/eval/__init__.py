"""Evaluation: trajectory metrics (ATE/RPE), Frechet distance, the linear dynamics probe, gate analysis.

Submodules are imported on use (``from rae_nwm_jax.eval import probe``) so that reading a metric
does not pull in the world model.
"""
