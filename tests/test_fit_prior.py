"""``rae-nwm fit-prior``: the CEM prior fitted to one's own logged poses (docs/planning_and_serving.md#priors),
the file every planning command reads as ``--prior``, and its bad inputs. Poses only: no frames, tokens
or model are written or read."""

import dataclasses
import json
import pickle

import numpy as np
import pytest

from rae_nwm_jax import cli
from rae_nwm_jax.data import nwm_format
from rae_nwm_jax.data.actions import unnormalize_xy
from rae_nwm_jax.planning import trajectory_samplers as ts

SPACING = 0.31


def _poses(seed, length):
    """A robot driving ~SPACING m per frame with a wandering turn rate (metres, radians)."""
    rng = np.random.default_rng(seed)
    yaws = np.cumsum(rng.normal(0.05, 0.15, length)) + rng.uniform(-3, 3)
    steps = SPACING * rng.uniform(0.8, 1.2, (length, 1)) * np.stack([np.cos(yaws), np.sin(yaws)], 1)
    return np.cumsum(steps, 0) + rng.normal(0, 5, 2), yaws


def _write_poses(root, name, positions, yaws):
    d = root / "mybot" / name
    d.mkdir(parents=True)
    with open(d / nwm_format.TRAJ_DATA, "wb") as f:  # no frames: fit-prior must not need them
        pickle.dump({"position": positions, "yaw": yaws}, f)


@pytest.fixture
def data(tmp_path):
    root = tmp_path / "data"
    for i, n in enumerate((30, 24, 40)):
        _write_poses(root, f"run_{i}", *_poses(i, n))
    nwm_format.write_splits(root / "data_splits", "mybot", {"train": ["run_0", "run_1"], "test": ["run_2"]})
    return root


def _train(data):
    return [nwm_format.Trajectory("mybot", n, data / "mybot" / n, *nwm_format.read_traj_data(data / "mybot" / n))
            for n in ("run_0", "run_1")]


def _fit(data, out, *flags):
    return cli.main(["fit-prior", "--data", str(data), "--dataset", "mybot", "--spacing", str(SPACING),
                     "--out", str(out), *flags])


def test_fit_prior_is_the_demos_fit_of_the_training_split_in_normalized_units_and_metres(data, tmp_path, capsys):
    out = tmp_path / "prior.json"
    assert _fit(data, out, "--horizon", "6") == 0
    printed = capsys.readouterr().out
    train = _train(data)
    want = ts.fit_prior(train, SPACING, horizon=6)  # the demo's call (demo/evaluation.py), on train only
    got = ts.get_prior(str(out))
    assert got == want and np.shape(got.mu) == (3, 3)  # JSON keeps float64 exactly
    saved = json.loads(out.read_text())["fit"]
    assert saved["windows"] == (30 - 6) + (24 - 6) and saved["trajectories"] == 2 and saved["spacing"] == SPACING
    # Metres: dx, dy per step = unnormalize(mu) x spacing, spreads x 64 x spacing; b as the extra turn b*pi.
    mu, sigma = np.asarray(want.mu), np.asarray(want.sigma)
    np.testing.assert_allclose(saved["metres"]["mu"], np.c_[unnormalize_xy(mu[:, :2]) * SPACING, mu[:, 2] * np.pi],
                               rtol=1e-12)
    np.testing.assert_allclose(saved["metres"]["sigma"], np.c_[sigma[:, :2] * 64 * SPACING, sigma[:, 2] * np.pi],
                               rtol=1e-12)
    # The logged robot drives ~SPACING m per frame: the fitted forward step, in metres, says so (0.8-1.2 x).
    assert 0.8 * SPACING < saved["metres"]["mu"][1][0] < 1.2 * SPACING
    assert "| mu, point 0 |" in printed and "| sigma, point 2 |" in printed and f"--prior {out}" in printed
    assert f"{saved['metres']['mu'][1][0]:.5f}" in printed


def test_one_spread_and_line_priors(data, tmp_path):
    one = tmp_path / "one.json"
    assert _fit(data, one, "--one-spread") == 0
    train = _train(data)
    assert ts.get_prior(str(one)) == ts.fit_prior(train, SPACING, per_point=False)
    assert np.shape(ts.get_prior(str(one)).mu) == (3,)  # one point, repeated at every control point
    line = tmp_path / "line.json"
    assert _fit(data, line, "--trajectory", "line", "--every", "2") == 0
    prior = ts.get_prior(str(line))
    assert prior == ts.fit_prior(train, SPACING, num_control_points=1, every=2)
    # A per-point prior belongs to its trajectory: the curve's 3 points cannot take it, and the error says how to fit.
    with pytest.raises(ValueError, match="fit-prior --trajectory"):
        prior.arrays(3)


def test_plan_reads_the_fitted_file_before_loading_anything(data, tmp_path, monkeypatch):
    # plan --prior FILE plans from the fitted prior (serve, navigate and export planner read --prior with the
    # same get_prior); a prior of the wrong trajectory is refused before the world model is loaded.
    import types

    from rae_nwm_jax import api
    from rae_nwm_jax.data.token_cache import cache_tokens
    from rae_nwm_jax.eval import planning as ep
    from rae_nwm_jax.planning.cem import CEMConfig
    from rae_nwm_jax.runners.evaluate import PlanJob, run_plan
    from helpers import tiny_encode

    out = tmp_path / "prior.json"
    assert _fit(data, out, "--horizon", "4") == 0
    root = tmp_path / "plan_data"
    nwm_format.write_synthetic_dataset(root, "mybot", 2, 12, image_hw=(12, 16), num_test=1)
    cache_tokens(root, tmp_path / "cache", tiny_encode, encoder_id={"tiny": 1}, image_size=8, progress=False)
    wm = types.SimpleNamespace(variables={}, apply_fn=None, cfg=types.SimpleNamespace(context=4), encoder=None,
                               normalized_tokens=None, sampler_for=lambda *a: types.SimpleNamespace(
                                   method="euler", num_steps=1, shift=None))
    seen = {}

    class Reached(Exception):
        pass

    def fake_compare(variables, trajectories, *, prior, **kw):
        seen["prior"] = prior
        raise Reached

    monkeypatch.setattr(api, "load_world_model", lambda *a, **k: wm)
    monkeypatch.setattr(ep, "compare_planners", fake_compare)
    job = PlanJob(checkpoint="c", cache=str(tmp_path / "cache"), data=str(root), dataset="mybot", spacing=SPACING,
                  out=str(tmp_path / "o"), prior=str(out), cem=CEMConfig(horizon=4), problems="all")
    with pytest.raises(Reached):
        run_plan(job)
    assert seen["prior"] == ts.get_prior(str(out))
    monkeypatch.setattr(api, "load_world_model", lambda *a, **k: pytest.fail("loaded the world model"))
    with pytest.raises(ValueError, match="3 control points but the trajectory uses 1"):
        run_plan(dataclasses.replace(job, cem=CEMConfig(horizon=4, trajectory="line")))


def _error(capsys, argv_rc, *needles):
    assert argv_rc == 2
    err = capsys.readouterr().err
    assert "Traceback" not in err
    for needle in needles:
        assert needle in err, err


def test_bad_inputs_are_named(data, tmp_path, capsys):
    out = tmp_path / "p.json"
    _error(capsys, _fit(data, out, "--split", "val"), "val/traj_names.txt", "rae-nwm split")
    # 30 and 24 poses: a 29-step window fits once in run_0 only; fitting a spread needs two.
    _error(capsys, _fit(data, out, "--horizon", "29"), "the train split of mybot holds 1 window of 29 steps",
           "(2 trajectories, the longest 30 poses)", "lower --horizon")
    _error(capsys, _fit(data, out, "--horizon", "40"), "holds 0 windows of 40 steps")
    _error(capsys, cli.main(["fit-prior", "--data", str(data), "--dataset", "mybot", "--out", str(out)]),
           "no metric_waypoint_spacing known for dataset 'mybot'")
    _error(capsys, _fit(data, tmp_path / "p.txt"), "must end in .json")
    positions, yaws = _poses(7, 20)
    positions[11, 1] = np.nan
    _write_poses(data, "run_nan", positions, yaws)
    nwm_format.write_splits(data / "data_splits", "mybot", {"train": ["run_0", "run_nan"]})
    _error(capsys, _fit(data, out), "run_nan/traj_data.pkl", "non-finite poses, first at frame 11")
    nwm_format.write_splits(data / "data_splits", "mybot", {"train": ["run_0", "gone"]})
    _error(capsys, _fit(data, out), "mybot/gone", "does not exist")
    assert not out.exists()
