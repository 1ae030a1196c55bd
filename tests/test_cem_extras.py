"""The authors' CEM extras (docs/protocol.md#cem, docs/protocol.md#planning-problems): the optional motion
prior, the pluggable score, predefined problem lists, Matterport3D-format poses.

Planner runs use the pose-encoding stub world model of tests/fixtures_cem.py (no world-model compile).
"""

import argparse
import dataclasses

import jax
import jax.numpy as jnp
import numpy as np
import pytest
import torch

from rae_nwm_jax.options import add_arguments, from_args
from rae_nwm_jax.planning import trajectory_samplers as ts
from rae_nwm_jax.planning.cem import CEMConfig, cem_plan, plan_sharded
from rae_nwm_jax.planning.motion_prior import MotionPrior, apply_motion_prior, no_backtrack
from rae_nwm_jax.planning.scores import dino_distance
from fixtures_cem import stub_problems, stub_rollout, stub_variables

# --- motion prior -----------------------------------------------------------------------------


def torch_motion_prior(dxy, beta, backtrack_allow, eps=1e-6):
    """The behaviour of the authors' ``WM_Planning_Evaluator.apply_motion_prior`` (planning_eval.py),
    written out in torch for ``dxy [N, T, 2]``."""
    out = dxy.clone().float()
    n, t, _ = out.shape
    if t <= 1:
        return out

    def unit(v):
        return torch.nan_to_num(v / (v.norm(dim=-1, keepdim=True) + eps))

    first_norm = out[:, 0].norm(dim=-1, keepdim=True)
    heading = torch.nan_to_num(torch.where(first_norm > eps, out[:, 0] / (first_norm + eps), unit(out[:, 1])))
    for i in range(1, t):
        blend = beta * heading + (1 - beta) * unit(out[:, i - 1])
        blend_norm = blend.norm(dim=-1, keepdim=True)
        heading = torch.nan_to_num(torch.where(blend_norm > eps, blend / (blend_norm + eps), heading))
        along = (out[:, i] * heading).sum(-1, keepdim=True)
        out[:, i] = (out[:, i] - along * heading) + along.clamp(min=-backtrack_allow) * heading
    return out


# One compile for every case: the prior's knobs enter as traced scalars, candidates are [6, 8, 2].
batched_no_backtrack = jax.jit(jax.vmap(no_backtrack, in_axes=(0, None, None)))


@pytest.mark.parametrize("beta, backtrack", [(0.8, 0.0), (0.3, 0.004), (1.0, -0.002)])
def test_motion_prior_matches_the_authors_apply_motion_prior(beta, backtrack):
    # Parity vs planning_eval.py's apply_motion_prior (float32, tolerance 1e-6) on steps that zig-zag
    # and back up, one candidate with a zero first step (the direction then starts from the second).
    rng = np.random.default_rng(0)
    dxy = rng.normal(0.0, 0.01, size=(6, 8, 2)).astype(np.float32)
    dxy[:, 3] *= -1.0
    dxy[0, 0] = 0.0
    ref = torch_motion_prior(torch.from_numpy(dxy), beta, backtrack).numpy()
    got = batched_no_backtrack(jnp.asarray(dxy), backtrack, beta)
    np.testing.assert_allclose(got, ref, atol=1e-6)
    assert not np.allclose(ref, dxy, atol=1e-4)  # the prior changed these steps
    np.testing.assert_array_equal(got[:, 0], dxy[:, 0])  # the first step is kept


def test_motion_prior_by_hand_and_mix():
    # Straight ahead, then a step straight back, then a sideways step: with backtrack_allow 0 the
    # backward step loses its backward part (becomes 0; eps leaves ~2e-8) and the sideways step is kept.
    dxy = np.zeros((6, 8, 2), np.float32)
    dxy[0, :3] = [[0.01, 0.0], [-0.01, 0.0], [0.0, 0.01]]
    out = batched_no_backtrack(dxy, 0.0, 0.8)
    np.testing.assert_allclose(out[0, :3], [[0.01, 0.0], [0.0, 0.0], [0.0, 0.01]], atol=1e-7)
    np.testing.assert_allclose(batched_no_backtrack(dxy, 0.004, 0.8)[0, 1], [-0.004, 0.0], atol=1e-7)
    # planning_eval.py: deltas = (1 - prior_mix) * deltas + prior_mix * apply_motion_prior(deltas).
    mixed = jax.jit(jax.vmap(lambda d: apply_motion_prior(d, MotionPrior(mix=0.25))))(dxy)
    np.testing.assert_allclose(mixed, 0.75 * dxy + 0.25 * np.asarray(out), atol=1e-7)
    assert apply_motion_prior(dxy, MotionPrior()) is dxy  # off: nothing traced
    with pytest.raises(ValueError, match="prior_mix"):
        MotionPrior(mix=1.5)


def test_motion_prior_defaults_and_plan_flags():
    # planning_eval.py argparse: --prior_mix 0.0, --backtrack_allow 0.0, --prior_beta 0.8 (off).
    from rae_nwm_jax.runners.evaluate import PlanJob

    cfg = CEMConfig()
    assert (cfg.prior_mix, cfg.backtrack_allow, cfg.prior_beta) == (0.0, 0.0, 0.8)
    assert not cfg.motion_prior.enabled
    parser = argparse.ArgumentParser()
    add_arguments(parser, PlanJob)
    base = ["--checkpoint", "c", "--cache", "k", "--data", "d", "--dataset", "recon", "--out", "o"]
    job = from_args(PlanJob, parser.parse_args(base + ["--prior-mix", "0.5", "--backtrack-allow", "0.01",
                                                       "--prior-beta", "0.6"]))
    assert (job.cem.prior_mix, job.cem.backtrack_allow, job.cem.prior_beta) == (0.5, 0.01, 0.6)
    assert from_args(PlanJob, parser.parse_args(base)).cem == CEMConfig()


TINY = dict(num_samples=12, horizon=4, num_elites=3, opt_steps=1, trajectory="curve")
ON = CEMConfig(**TINY, prior_mix=1.0)
TARGETS = [[[0.02, 0.0, 0.0], [0.015, 0.006, 0.0], [0.01, 0.01, 0.05]],
           [[0.01, 0.0, 0.0], [-0.01, -0.004, 0.0], [0.01, -0.01, -0.1]]]


@pytest.fixture(scope="module")
def tiny_problems():
    variables = stub_variables()
    context, goal, _ = jax.jit(lambda v: stub_problems(v, TARGETS, TINY["horizon"]))(variables)  # one compile
    # Started at the targets (per-problem mu0), so the plans keep the second one's backward step.
    return variables, context, goal, jnp.asarray(TARGETS), ts.get_prior("recon").arrays(3)[1]


@pytest.fixture(scope="module")
def plan_on(tiny_problems):
    return cem_plan(*tiny_problems, jax.random.key(0), rollout_fn=stub_rollout, cfg=ON)


def test_motion_prior_off_leaves_the_program_unchanged(tiny_problems):
    # planning_eval.py applies the prior only `if self.prior_mix != 0.0`: with mix 0 the other two
    # knobs lower to the very same program as the default config, so the same numbers bit for bit
    # (test_motion_prior_shapes_the_plan shows that a mix of 1 changes the plan).
    def program(cfg):
        return cem_plan.lower(*tiny_problems, jax.random.key(0), rollout_fn=stub_rollout, cfg=cfg).as_text()

    assert program(CEMConfig(**TINY, backtrack_allow=0.01, prior_beta=0.3)) == program(CEMConfig(**TINY))


def test_motion_prior_shapes_the_plan(plan_on):
    # On, the plan's steps are the prior-blended expansion of mu (the authors apply the prior to the
    # final plan too): with mix 1 and backtrack_allow 0 they never back up along the travel direction.
    res = plan_on

    @jax.jit
    def expansions(mu):
        with_prior = jax.vmap(lambda m: ts.candidate_actions(m, 4, ON.motion_prior))(mu)
        plain = jax.vmap(lambda m: ts.candidate_actions(m, 4))(mu)
        return with_prior, plain, batched_no_backtrack(plain[..., :2], 0.0, 0.8)

    with_prior, plain, clamped = expansions(res.mu)
    np.testing.assert_allclose(res.actions, with_prior, atol=1e-7)
    assert not np.allclose(res.actions, plain, atol=1e-6)  # target 2 backs up: the prior matters
    np.testing.assert_allclose(res.actions[..., :2], clamped, atol=1e-7)


# --- pluggable score --------------------------------------------------------------------------


def per_problem_score(score_variables, final, goal, score_input):
    """A score that reads its target from score_inputs and a scale from score_variables."""
    del goal
    return score_variables["scale"] * dino_distance(final, score_input["target"])


def test_score_is_pluggable_with_per_problem_inputs(tiny_problems, plan_on):
    # The DINO score routed through score_fn / score_variables / score_inputs gives the default plan
    # (scaled scores, same elites), sharded over the 8 CPU devices with the 2 problems padded.
    variables, context, goal, mu0, sigma0 = tiny_problems
    res = plan_sharded(variables, context, jnp.zeros_like(goal), mu0, sigma0, jax.random.key(0),
                       rollout_fn=stub_rollout, cfg=ON, score_fn=per_problem_score,
                       score_variables={"scale": jnp.float32(2.0)}, score_inputs={"target": goal})
    np.testing.assert_allclose(res.mu, plan_on.mu, atol=1e-5)
    np.testing.assert_allclose(res.score, 2.0 * plan_on.score, atol=1e-5)
    with pytest.raises(ValueError, match="score_fn returned shape"):
        cem_plan(variables, context, goal, mu0, sigma0, jax.random.key(0), rollout_fn=stub_rollout,
                 cfg=CEMConfig(**TINY), score_fn=lambda v, f, g, s: dino_distance(f, g)[:1])


# --- predefined problem lists -----------------------------------------------------------------

from rae_nwm_jax.data import nwm_format as nf  # noqa: E402
from rae_nwm_jax.planning import problems as pl  # noqa: E402


def _pickle(path, obj):
    import pickle

    with open(path, "wb") as f:
        pickle.dump(obj, f)
    return path


class _CreatesFile:
    def __init__(self, path):
        self.path = str(path)

    def __reduce__(self):  # unpickling would call open(path, "w")
        return (open, (self.path, "w"))


def test_navigation_eval_pkl_entries_are_the_problems(tmp_path):
    # NWM's data_splits/recon/test/navigation_eval.pkl (read by the authors' datasets.py as the
    # evaluation index) is a list of (trajectory, t, min goal offset, max goal offset) tuples, e.g.
    # ('jackal_2019-08-06-14-12-43_19_r00', 59, 8, 8); numpy integers load too.
    path = _pickle(tmp_path / pl.NAVIGATION_EVAL, [("b", 11, 8, 8), ("a", 3, np.int64(8), 8), ("b", 3, 8, 8)])
    problems = pl.read_problem_list(path)
    assert problems.names == ("b", "a") and problems.entries[1] == ("a", 3, 8, 8)
    starts = pl.problem_starts(problems, ["a", "b"], [12, 20], horizon=8, context=4, every=8)
    assert starts.tolist() == [[1, 11], [0, 3], [1, 3]]
    for entries, needle in [([("c", 3, 8, 8)], r"not among the loaded.*\['c'\]"),
                            ([("a", 4, 8, 8)], r"entry 0 \(a, t=4\) is out of range.*12 frames.*\[3, 3\]"),
                            ([("b", 2, 8, 8)], r"entry 0 \(b, t=2\) is out of range"),
                            ([("b", 3, 8, 16)], r"goal offsets 8\.\.16"),
                            ([("b", 3.5, 8, 8)], r"entry 0 is \('b', 3\.5")]:
        bad = pl.read_problem_list if "entry 0 is" in needle else None
        path = _pickle(tmp_path / "bad.pkl", entries)
        with pytest.raises(ValueError, match=needle):
            if bad:
                bad(path)
            else:
                pl.problem_starts(pl.read_problem_list(path), ["a", "b"], [12, 20], horizon=8, context=4, every=8)


def test_problem_list_pickle_admits_plain_data_only(tmp_path):
    # A crafted list that would create a file is refused, naming the file and the global; no file appears.
    marker = tmp_path / "pwned"
    path = _pickle(tmp_path / "nav.pkl", [("a", 3, 8, 8), _CreatesFile(marker)])
    with pytest.raises(ValueError, match=r"nav\.pkl: refused to load io\.open") as info:
        pl.read_problem_list(path)
    assert isinstance(info.value, pl.InvalidInputError) and not marker.exists()


def test_rollout_traj_names_and_the_authors_lookup_order(tmp_path):
    # planning_eval.py get_dataset_eval: navigation_eval.pkl if present, else rollout_traj_names.txt,
    # else traj_names.txt; a name list gives every start (t = C-1 every traj_stride 8, t + 8 < T).
    split = tmp_path / "recon" / "test"
    split.mkdir(parents=True)
    assert pl.find_problem_list(split) is None
    (split / pl.ROLLOUT_NAMES).write_text("b\n\na\nb\n")
    assert pl.resolve_problem_list(None, split) == split / pl.ROLLOUT_NAMES
    problems = pl.read_problem_list(split / pl.ROLLOUT_NAMES)
    starts = pl.problem_starts(problems, ["b", "a"], [28, 12], horizon=8, context=4, every=8)
    assert starts.tolist() == [[0, 3], [0, 11], [0, 19], [1, 3], [0, 3], [0, 11], [0, 19]]
    _pickle(split / pl.NAVIGATION_EVAL, [("a", 3, 8, 8)])
    assert pl.find_problem_list(split) == split / pl.NAVIGATION_EVAL
    assert pl.resolve_problem_list("all", split) is None
    with pytest.raises(FileNotFoundError, match="nope.txt"):
        pl.resolve_problem_list(str(tmp_path / "nope.txt"), split)


def _synthetic_cache(root):
    """3 synthetic recon trajectories of 14 frames (traj_2 is the test split) and their token cache
    (tokens [14, 4, 3]: each frame's mean colour, repeated)."""
    from rae_nwm_jax.data import token_cache

    def encode(images):
        return np.repeat(np.asarray(images, np.float32).mean(axis=(1, 2))[:, None], 4, axis=1)

    nf.write_synthetic_dataset(root, "recon", 3, 14, image_hw=(12, 16), num_test=1)
    token_cache.cache_tokens(root, root / "cache", encode, encoder_id={"tiny": 1}, image_size=8, batch_size=8,
                             progress=False)


def test_problem_trajectories_load_by_name_and_feed_the_planner(tmp_path, monkeypatch):
    # The authors load listed trajectories by name, whether or not the split lists them: a train
    # trajectory plans; a missing one is one error naming it. The planner is asked exactly the
    # problems given (goal = the token frame `horizon` ahead of each listed start).
    from rae_nwm_jax.eval import planning as ep
    from rae_nwm_jax.planning import cem

    _synthetic_cache(tmp_path)
    names = tmp_path / "names.txt"
    names.write_text("traj_2\ntraj_0\n")  # traj_0 is a train trajectory
    trajs = ep.load_problem_trajectories(tmp_path, "recon", pl.read_problem_list(names), cache=tmp_path / "cache")
    assert [tr.name for tr in trajs] == ["traj_2", "traj_0"] and trajs[1].tokens.shape == (14, 4, 3)
    asked = []

    def fake_plan(variables, context, goal, mu0, sigma0, key, *, rollout_fn, cfg, mesh):
        asked.append(np.asarray(goal))
        n = len(goal)
        return cem.CEMResult(*(np.zeros(s, np.float32) for s in [(n, 1, 3)] * 2 + [(n, 4, 3), (n, 4, 2), (n,), (n,),
                                                                                      (n, 1, 3)]))

    monkeypatch.setattr(cem, "plan_sharded", fake_plan)
    monkeypatch.setattr(ep, "trajectory_metrics", lambda pred, gt, *a: {"ate": np.zeros(len(gt))})
    starts = np.array([[1, 5], [0, 1], [1, 9]])
    run = ep.evaluate_planning({}, trajs, rollout_fn=None, cfg=CEMConfig(horizon=4, trajectory="line"),
                               prior=ts.get_prior("recon"), key=jax.random.key(0), context=2, batch_size=3, starts=starts)
    np.testing.assert_array_equal(run.starts, starts)
    np.testing.assert_array_equal(asked[0], [trajs[1].tokens[9], trajs[0].tokens[5], trajs[1].tokens[13]])
    names.write_text("traj_2\nmissing_1\n")
    with pytest.raises(ValueError, match=r"names\.txt: 1 listed trajectories.*\['missing_1'\]"):
        ep.load_problem_trajectories(tmp_path, "recon", pl.read_problem_list(names), cache=tmp_path / "cache")


def test_plan_runner_takes_the_split_folders_list_like_the_authors(tmp_path, monkeypatch):
    # planning_eval.py: a navigation_eval.pkl in the test split folder is the problem list (its
    # trajectories loaded by name, here one from the train split); `--problems all` plans every start
    # of traj_names.txt. The world model and the planners are stand-ins: only the wiring is under test.
    import types

    from rae_nwm_jax import api
    from rae_nwm_jax.eval import planning as ep
    from rae_nwm_jax.runners.evaluate import PlanJob, run_plan

    _synthetic_cache(tmp_path)
    nav = _pickle(tmp_path / "data_splits" / "recon" / "test" / pl.NAVIGATION_EVAL, [("traj_0", 3, 4, 4), ("traj_2", 5, 4, 4)])
    wm = types.SimpleNamespace(variables={}, apply_fn=None, cfg=types.SimpleNamespace(context=4), encoder=None,
                               sampler_for=lambda method, steps, shift=None: types.SimpleNamespace(
                                   method=method, num_steps=1, shift=shift))
    seen = {}

    def fake_compare(variables, trajectories, *, starts, **kw):
        seen.update(names=[tr.name for tr in trajectories], starts=starts)
        if starts is None:
            starts = ep.planning_starts([len(tr) for tr in trajectories], kw["cfg"].horizon, kw["context"], kw["every"])
        return {}, ep.PlanningRun({}, None, None, np.asarray(starts))

    def fake_report(rows, out_dir, **kw):
        (tmp_path / "plan.md").write_text("report")
        return {"md": tmp_path / "plan.md"}

    monkeypatch.setattr(api, "load_world_model", lambda *a, **k: wm)
    monkeypatch.setattr(ep, "compare_planners", fake_compare)
    monkeypatch.setattr(ep, "write_planning_report", fake_report)
    job = PlanJob(checkpoint="c", cache=str(tmp_path / "cache"), data=str(tmp_path), dataset="recon",
                  out=str(tmp_path / "o"), ignore_normalization=True, cem=CEMConfig(horizon=4))
    res = run_plan(job).results
    assert seen["names"] == ["traj_0", "traj_2"] and seen["starts"].tolist() == [[0, 3], [1, 5]]
    assert res["problem_list"] == str(nav) and res["problem_trajectories_outside_split"] == 1
    res = run_plan(dataclasses.replace(job, problems="all")).results
    assert seen["names"] == ["traj_2"] and seen["starts"] is None
    assert res["problem_list"] is None and res["problems"] == 1  # t = 3 only: every 8, t + 4 < 14
    # A crafted list is refused, naming it, before the world model is loaded.
    monkeypatch.setattr(api, "load_world_model", lambda *a, **k: pytest.fail("loaded the world model"))
    crafted = _pickle(tmp_path / "crafted.pkl", [_CreatesFile(tmp_path / "pwned")])
    with pytest.raises(ValueError, match=r"crafted\.pkl: refused to load io\.open"):
        run_plan(dataclasses.replace(job, problems=str(crafted)))


# --- Matterport3D / Habitat-format poses ------------------------------------------------------


def test_matterport_poses_are_swapped_and_wrapped_on_load(tmp_path):
    # The authors' datasets.py (_compute_actions, `if self.dataset_name == "mp3d"`): positions[:, [1, 0]]
    # and yaw = (yaw + pi) % (2 pi) - pi. Other datasets' poses are read as stored.
    pos = np.array([[1.0, 2.0], [3.0, 5.0], [4.0, 9.0], [0.0, -1.0]])
    yaw = np.array([0.0, 3.5, -7.0, np.pi])
    frames = np.zeros((4, 6, 8, 3), np.uint8)
    for ds in ("mp3d", "recon"):
        nf.write_trajectory(tmp_path / ds / "t", frames, pos, yaw)
    mp3d = nf.load_trajectory(tmp_path, "mp3d", "t")
    np.testing.assert_array_equal(mp3d.positions, [[2.0, 1.0], [5.0, 3.0], [9.0, 4.0], [-1.0, 0.0]])
    np.testing.assert_allclose(mp3d.yaws, [0.0, 3.5 - 2 * np.pi, -7.0 + 2 * np.pi, -np.pi], atol=1e-12)
    recon = nf.load_trajectory(tmp_path, "recon", "t")
    np.testing.assert_array_equal(recon.positions, pos)
    np.testing.assert_array_equal(recon.yaws, yaw)
