"""``rae-nwm navigate``: closed-loop image-goal navigation in MiniWorld, CEM with the world model
against world-model-free baselines on the same episodes."""

from __future__ import annotations

import dataclasses

from rae_nwm_jax.eval.navigation import NavConfig
from rae_nwm_jax.options import count, option, renamed_fields
from rae_nwm_jax.planning.cem import CEMConfig
from rae_nwm_jax.runners import RunResult, runner
from rae_nwm_jax.errors import UnknownKeyError
from rae_nwm_jax.flow.samplers import SAMPLER_METHODS
from rae_nwm_jax.options import positive
from rae_nwm_jax.runners.evaluate import (CEM_FLAGS, ENCODER_HELP, NORM_HELP, SAMPLER_HELP, SHIFT_HELP, STEPS_HELP,
                                         TRUST_HELP, report_text)

POLICIES = ("cem", "random", "greedy")
POLICY_LABELS = {"cem": "CEM + world model", "random": "random walk", "greedy": "goal-greedy (no world model)"}


@renamed_fields(steps="sampler_steps")
@dataclasses.dataclass(frozen=True)
class NavigateJob:
    checkpoint: str = option(help="world model: converted folder, training workdir or .pth.tar")
    encoder: str = option(help="encoder folder (the one the world model's tokens came from)")
    out: str = option(help="output directory: navigation.{json,md}", path="dir")
    trust_checkpoint: bool = option(False, TRUST_HELP)
    ignore_normalization: bool = option(False, NORM_HELP)
    ignore_encoder: bool = option(False, ENCODER_HELP)
    stats: str | None = option(None, "RAE latent statistics for --encoder")
    nav: NavConfig = option(NavConfig(), flags={
        "env": ("--env", "MiniWorld environment"),
        "episodes": ("--episodes", "navigation episodes"),
        "seed": ("--seed", "first layout seed (keep clear of the collection's)"),
        "max_steps": ("--max-steps", "world steps per episode"),
        "min_goal_dist": ("--min-goal-dist", "metres"),
        "max_goal_dist": ("--max-goal-dist", "metres"),
        "success_radius": ("--success-radius", "success: final position within this many metres of the goal"),
        "goal_heading": ("--goal-heading", "goal view heading: uniform | bearing (along the start-goal line)"),
        "goal_clearance": ("--goal-clearance", "metres of free floor the goal view must see ahead (0: any)"),
        "start_clearance": ("--start-clearance", "turn the start until this many metres are free ahead (0: as reset)"),
        "stop_distance": ("--stop-distance", "stop when DINO(view, goal image) <= this"),
        "greedy_turn": ("--greedy-turn", "goal-greedy's turn in place, radians"),
        "image_size": ("--image-size", "encoder input size"),
        "width": ("--width", "render width"),
        "height": ("--height", "render height"),
    }, seed={"any_int": True})
    policies: tuple[str, ...] = option(POLICIES, "policies to compare", choices=POLICIES)
    draw_seed: int | None = option(None, "seed of the policies' random draws (CEM's candidates, the random walk); "
                                   "default: the first layout seed, --seed", type=int)
    prior: str = option("default", "CEM prior: a name (planning.trajectory_samplers.DATASET_PRIORS) or a prior .json")
    cem: CEMConfig = option(CEMConfig(), flags={k: CEM_FLAGS[k] for k in ("num_samples", "num_elites", "opt_steps",
                                                                          "horizon", "rollout_stride")})
    sampler: str | None = option(None, SAMPLER_HELP, choices=SAMPLER_METHODS)
    sampler_steps: int | None = option(None, STEPS_HELP, type=count, aliases=("--steps",))
    sampler_shift: float | None = option(None, SHIFT_HELP, type=positive)


@runner
def run_navigate(job: NavigateJob) -> RunResult:
    import jax

    from rae_nwm_jax.api import check_encoder, check_token_normalization, load_encoder, load_world_model
    from rae_nwm_jax.eval import navigation as nav
    from rae_nwm_jax.planning.cem import WorldModelRollout
    from rae_nwm_jax.planning.trajectory_samplers import get_prior

    cfg, cem = job.nav, job.cem
    encoder = load_encoder(job.encoder, stats=job.stats, image_size=cfg.image_size)
    prior = get_prior(job.prior)
    unknown = set(job.policies) - set(POLICIES)
    if unknown:
        raise UnknownKeyError(f"unknown navigation policies {sorted(unknown)}; choose from {POLICIES}")
    make = {"random": lambda: nav.random_policy(prior, cem.horizon, cfg.spacing, cem.num_control_points),
            "greedy": lambda: nav.greedy_policy(cfg.greedy_step, cfg.greedy_turn)}
    if "cem" in job.policies:
        wm = load_world_model(job.checkpoint, trust_checkpoint=job.trust_checkpoint)
        if not job.ignore_normalization:
            check_token_normalization(wm, encoder.raw_stats is not None, f"encoder {job.encoder}")
        if not job.ignore_encoder:
            from rae_nwm_jax.data.token_cache import encoder_identity
            from rae_nwm_jax.hub import resolve

            check_encoder(wm, encoder_identity(resolve(job.encoder, "encoder"), job.stats), f"encoder {job.encoder}")
        cfg = dataclasses.replace(cfg, context=wm.cfg.context)
        rollout_fn = WorldModelRollout(wm.apply_fn, wm.sampler_for(job.sampler, job.sampler_steps, job.sampler_shift))
        make["cem"] = lambda: nav.cem_policy(rollout_fn, wm.variables, cem, prior, cfg.spacing)
    policies = {POLICY_LABELS[name]: make[name]() for name in POLICIES if name in job.policies}
    draw_seed = cfg.seed if job.draw_seed is None else job.draw_seed
    report = nav.navigate(encoder.encode, cfg, jax.random.key(draw_seed), policies=policies)
    report["draw_seed"] = draw_seed
    report["prior"] = {"source": job.prior, **dataclasses.asdict(prior)}  # what CEM and the random walk drew from
    paths = nav.write_report(report, job.out)
    return RunResult(report, list(paths.values()), report_text(paths))
