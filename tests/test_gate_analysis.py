"""Gate analysis (supplement D): analytic P_dyn / R_dyn, quantiles, and the tiny world model."""

import json

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from rae_nwm_jax.eval.gate_analysis import gate_statistics, world_model_conditioning, write_gate_report

SCALES = np.array([0.5, 1.0, 2.0, 4.0])  # |c_dyn| per sample


def analytic_conditioning(t):
    """|t_emb| = 2 (1 - t), g = t, |c_dyn| = SCALES: P = t s / (2 (1 - t) + t s), R = t s / (2 (1 - t))."""
    d = 6
    u = jnp.eye(d)[0] * 2 * (1 - t)
    v = jnp.eye(d)[1]  # orthogonal to u: the norms are what matter, not the directions
    n = len(SCALES)
    return (jnp.tile(u, (n, 1)), jnp.asarray(SCALES)[:, None] * v, jnp.full((n, d), t))


def test_statistics_match_closed_form():
    ts = [0.1, 0.5, 0.9]
    eps = 1e-8
    stats = gate_statistics(analytic_conditioning, ts, eps=eps)
    assert stats["t"] == ts
    for i, t in enumerate(ts):
        dyn = t * SCALES
        p = dyn / (2 * (1 - t) + dyn)
        r = dyn / (2 * (1 - t) + eps)
        np.testing.assert_allclose(stats["P_dyn"]["median"][i], np.median(p), rtol=1e-5)
        np.testing.assert_allclose(stats["P_dyn"]["q25"][i], np.percentile(p, 25), rtol=1e-5)
        np.testing.assert_allclose(stats["R_dyn"]["q75"][i], np.percentile(r, 75), rtol=1e-5)
    # Dynamics share grows with t under this schedule.
    assert np.all(np.diff(stats["P_dyn"]["median"]) > 0)


def test_tiny_world_model_and_report(tmp_path):
    from rae_nwm_jax.configs import load_config
    from rae_nwm_jax.model.world_model import CDiTDH, abstract_variables, config_from_dict

    cfg = config_from_dict(load_config("tiny_cpu"), "tiny_cpu")
    # Random N(0, 1) weights of the right tree and shapes (compiling the full init is slow on CPU).
    rng = np.random.default_rng(0)
    variables = jax.tree.map(lambda s: rng.normal(size=s.shape).astype(np.float32), abstract_variables(cfg))
    y = jax.random.uniform(jax.random.key(1), (5, 3), minval=-1, maxval=1)
    rel_t = jnp.full((5,), 8 / 128)
    cond = world_model_conditioning(CDiTDH(cfg), variables, y, rel_t)
    ts = np.linspace(0.0, 1.0, 6)
    stats = gate_statistics(cond, ts)
    p = np.array([stats["P_dyn"][q] for q in ("q25", "median", "q75")])
    assert np.all((p >= 0) & (p <= 1)) and np.all(p[0] <= p[1]) and np.all(p[1] <= p[2])
    # P = R / (1 + R) when eps is negligible.
    r = np.array(stats["R_dyn"]["median"])
    np.testing.assert_allclose(stats["P_dyn"]["median"], r / (1 + r), rtol=1e-4)
    paths = write_gate_report(stats, tmp_path / "gate")
    assert json.loads(open(paths["json"]).read())["t"] == pytest.approx(list(ts))
    for name in ("P_dyn", "R_dyn"):
        assert open(paths[name], "rb").read(8) == b"\x89PNG\r\n\x1a\n"
