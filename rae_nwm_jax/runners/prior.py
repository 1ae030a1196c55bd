"""``rae-nwm fit-prior``: the CEM prior fitted to one's own logged motion
(docs/planning_and_serving.md#priors), written as the prior ``.json`` that ``plan``, ``serve``,
``navigate`` and ``export planner`` take as ``--prior``. Reads poses only: no frames, tokens or model."""

from __future__ import annotations

import dataclasses
from pathlib import Path

from rae_nwm_jax.errors import InputError
from rae_nwm_jax.options import count, option, positive
from rae_nwm_jax.runners import RunResult, runner


@dataclasses.dataclass(frozen=True)
class FitPriorJob:
    """``rae-nwm fit-prior``: fit the CEM prior to a split's logged poses (``planning.fit_prior``, as the
    demo fits its priors) and save it as a prior ``.json``."""

    data: str = option(help="NWM-format data root (only <dataset>/<traj>/traj_data.pkl is read)")
    dataset: str = option(help="dataset folder, e.g. mybot")
    out: str = option(help="output prior .json (for --prior of plan, serve, navigate, export planner)", path="file")
    split: str = option("train", "split whose trajectories are fitted (the training split: no test poses)")
    split_root: str | None = option(None, "data_splits folder (default: found beside --data)")
    spacing: float | None = option(None, "metric_waypoint_spacing (m) override (required for a dataset of your own)",
                                   type=positive)
    horizon: int = option(8, "steps per fitted window: the --horizon you plan with", type=count)
    trajectory: str = option("curve", "the CEM trajectory parametrisation you plan with: curve (3 control points) "
                             "or line (1)", choices=("curve", "line"))
    one_spread: bool = option(False, "one control point for every point (the forward step's mean and spread, a "
                              "lateral spread as large as the step, turn spread 0.1) instead of a mean and spread "
                              "per control point; the demo navigates with it (docs/results.md#cem-prior)")
    every: int = option(1, "frames between the starts of fitted windows", type=count)


def _split_trajectories(job: FitPriorJob, split_root):
    """The split's trajectories with their poses only (``nwm_format.Trajectory``; frames are not checked)."""
    from rae_nwm_jax.data import nwm_format
    from rae_nwm_jax.data.bad_input import DataError

    try:
        names = nwm_format.read_split(split_root, job.dataset, job.split)
    except FileNotFoundError as e:
        raise InputError(f"{e}: write the split files with `rae-nwm split {job.data} --dataset {job.dataset}`, "
                         "or pass --split-root / --split") from None
    if not names:
        raise InputError(f"the {job.split} split of {job.dataset} ({Path(split_root) / job.dataset / job.split}) "
                         "lists no trajectory")
    out = []
    for name in names:
        path = Path(job.data) / job.dataset / name
        if not path.is_dir():
            raise DataError("missing_trajectory", path, f"listed in the {job.split} split but the folder does not exist")
        positions, yaws = nwm_format.read_traj_data(path)  # a NaN / inf pose is a DataError naming file and frame
        if job.dataset in nwm_format.MATTERPORT_DATASETS:
            positions, yaws = nwm_format.habitat_to_nwm(positions, yaws)
        out.append(nwm_format.Trajectory(job.dataset, name, path, positions, yaws))
    return out


def prior_table(prior, spacing: float) -> tuple[dict, str]:
    """The prior's means and spreads in normalized units and in metres: ``dx, dy`` per step in m
    (normalized -> waypoint units, ``data.actions.unnormalize_xy``, x ``spacing``) and ``b`` as the
    extra final turn ``b * pi`` in rad. Returns the metric values (JSON-able, ``{"mu": [P][3],
    "sigma": [P][3]}``) and a markdown table, one row per statistic and control point."""
    import numpy as np

    from rae_nwm_jax.data.actions import unnormalize_xy

    mu, sigma = (np.atleast_2d(np.asarray(a, np.float64)) for a in (prior.mu, prior.sigma))
    per_unit = float(unnormalize_xy(1.0) - unnormalize_xy(0.0))  # waypoint units per normalized unit (64)
    metric = {"mu": np.concatenate([unnormalize_xy(mu[:, :2]) * spacing, mu[:, 2:] * np.pi], axis=1),
              "sigma": np.concatenate([sigma[:, :2] * per_unit * spacing, sigma[:, 2:] * np.pi], axis=1)}
    lines = ["| | dx | dy | b | dx (m per step) | dy (m per step) | b pi (rad) |", "|---" * 7 + "|"]
    for stat, values in (("mu", mu), ("sigma", sigma)):
        for i, (norm, met) in enumerate(zip(values, metric[stat])):
            point = f"{stat}, point {i}" if len(values) > 1 else f"{stat}, every point"
            lines.append(f"| {point} | " + " | ".join(f"{v:.5f}" for v in (*norm, *met)) + " |")
    return {k: v.tolist() for k, v in metric.items()}, "\n".join(lines)


@runner
def run_fit_prior(job: FitPriorJob) -> RunResult:
    """Fit ``planning.fit_prior`` to the poses of ``job.split`` and write the prior ``.json``.

    Per control point (default): every window of ``horizon`` steps (a start every ``every`` frames)
    is fitted with the ``trajectory``'s control points, and the prior is their mean and spread; with
    ``one_spread`` one point for every control point. Too few windows (a split of trajectories no
    longer than the horizon), a missing split or trajectory and a non-finite pose are input errors.
    """
    from rae_nwm_jax.data import nwm_format
    from rae_nwm_jax.planning.trajectory_samplers import fit_prior, num_control_points

    if Path(job.out).suffix != ".json":
        raise InputError(f"--out {job.out}: a prior file must end in .json (that is how --prior tells a file from a "
                         "prior's name)")
    spacing = nwm_format.spacing_for(job.dataset, job.spacing, what="--spacing")
    split_root = job.split_root if job.split_root is not None else nwm_format.default_split_root(job.data)
    trajs = _split_trajectories(job, split_root)
    lengths = [len(tr) for tr in trajs]
    if job.one_spread:
        windows, need = sum(n - 1 for n in lengths), "2 steps (3 poses)"
    else:
        windows, need = sum(len(range(0, n - job.horizon, job.every)) for n in lengths), \
            f"2 windows of {job.horizon + 1} poses"
    if windows < 2:
        unit = ("step", "steps") if job.one_spread else (f"window of {job.horizon} steps", f"windows of {job.horizon} steps")
        raise InputError(f"the {job.split} split of {job.dataset} holds {windows} {unit[windows != 1]} "
                         f"({len(trajs)} trajectories, the longest {max(lengths)} poses); fitting needs at least "
                         f"{need}: lower --horizon or --every, or fit on longer trajectories")
    points = num_control_points(job.trajectory)
    prior = fit_prior(trajs, spacing, horizon=job.horizon, num_control_points=points, every=job.every,
                      per_point=not job.one_spread)
    metres, table = prior_table(prior, spacing)
    fit = {"data": str(job.data), "dataset": job.dataset, "split": job.split, "trajectories": len(trajs),
           "windows" if not job.one_spread else "steps": windows, "horizon": job.horizon,
           "trajectory": job.trajectory, "per_point": not job.one_spread, "every": job.every, "spacing": spacing,
           "metres": metres}
    out = prior.save(job.out, fit=fit)
    how = ("one point for every control point" if job.one_spread
           else f"per control point ({job.trajectory}, {points} points, {windows} windows of {job.horizon} steps)")
    text = (f"CEM prior fitted {how} to {len(trajs)} trajectories of {job.dataset} {job.split} "
            f"(spacing {spacing:g} m per waypoint unit); normalized units, then metres and radians:\n{table}\n"
            f"wrote {out} (use it as --prior {out})")
    return RunResult({"prior": dataclasses.asdict(prior), **fit}, [out], text)
