"""The demo's claims as paired differences with 95 % intervals (Student t over windows or problems).

Each claim compares two methods on the same units (evaluation windows or planning problems): the
per-unit difference is averaged over the seeds first (seed s: the models trained with seed s and
evaluated with seed s, so both the training run and the sampler's / CEM's draws vary), then its mean
and t-interval are taken over the units. ``per_seed`` keeps each seed's own mean difference. A claim
"holds" when the whole interval is below zero (above zero for a higher-is-better metric, a success
rate), "fails" when it is on the other side, and is "inside the noise" when it contains zero (or when
there is a single unit, which gives no interval).
"""

from __future__ import annotations

import math

import numpy as np

def t95(dof: int) -> float:
    """The 97.5 % quantile of Student's t with ``dof`` degrees of freedom (NaN below 1)."""
    from scipy.stats import t

    return float(t.ppf(0.975, dof)) if dof >= 1 else math.nan


def paired(a, b, higher_is_better: bool = False) -> dict:
    """``a - b`` for arrays ``[seeds, units]`` (or ``[units]``): mean, 95 % interval, verdict. The
    verdict reads the interval on the better side: below zero, or above it for a ``higher_is_better``
    metric (a success rate)."""
    a, b = np.atleast_2d(np.asarray(a, np.float64)), np.atleast_2d(np.asarray(b, np.float64))
    diff = (a.mean(0) - b.mean(0))  # per unit, averaged over seeds
    n = diff.size
    mean = float(diff.mean())
    half = float(t95(n - 1) * diff.std(ddof=1) / math.sqrt(n)) if n > 1 else math.nan
    lo, hi = mean - half, mean + half
    better, worse = (lo > 0, hi < 0) if higher_is_better else (hi < 0, lo > 0)
    verdict = "holds" if better else "fails" if worse else "inside the noise"
    seed_means = (a - b).mean(1).tolist()  # each seed's own mean difference (the seed-to-seed spread)
    return {"mean": mean, "lo": lo, "hi": hi, "units": n, "seeds": int(a.shape[0]), "verdict": verdict,
            "per_seed": seed_means, "higher_is_better": higher_is_better}


def fmt(c: dict, digits: int = 3) -> str:
    return f"{c['mean']:+.{digits}f} [{c['lo']:+.{digits}f}, {c['hi']:+.{digits}f}]"


def _values(res: dict, mode: str, h: str, which: str) -> np.ndarray:
    return np.asarray(res[mode][h][which]["values"])


def horizons(by_seed: dict):
    """``(label "<direct|rollout> <seconds> s", mode, horizon, copy-last values [windows],
    DINO values [seeds, windows])`` for every reported horizon of ``{seed: evaluate_prediction
    results}`` kept per window (the first seed's copy-last: the windows are the same)."""
    first = next(iter(by_seed.values()))
    for mode in [m for m in first if m == "direct" or m.startswith("rollout_")]:
        for h, m in first[mode].items():
            if not isinstance(m, dict) or "values" not in m.get("dino", {}):
                continue
            label = f"{'direct' if mode == 'direct' else 'rollout'} {m['seconds']:g} s"
            yield (label, mode, h, _values(first, mode, h, "copy_last"),
                   np.stack([_values(r, mode, h, "dino") for r in by_seed.values()]))


def open_loop_claims(flow_by_seed: dict, reg_by_seed: dict, flow: str, reg_name: str) -> dict:
    """``{"<mode> <seconds> s": {"flow - copy": c, "reg - copy": c, "flow - reg": c}}`` per horizon;
    ``*_by_seed``: ``{seed: evaluate_prediction results}`` on the same windows."""
    out = {}
    for label, mode, h, copy, f in horizons(flow_by_seed):
        g = np.stack([_values(r, mode, h, "dino") for r in reg_by_seed.values()])
        out[label] = {f"{flow} - copy last": paired(f, copy), f"{reg_name} - copy last": paired(g, copy),
                      f"{flow} - {reg_name}": paired(f, g)}
    return out


def planning_claims(plans: dict, flow: str, reg_name: str, cem_row: str, metrics=("ate", "final_yaw_err")) -> dict:
    """CEM with each world model against the world-model-free plans and each other, per metric."""

    def per(name, row, metric):
        return np.stack([np.asarray(r["per_problem"][row][metric]) for r in plans[name].values()])

    out = {}
    for metric in metrics:
        f, g = per(flow, cem_row, metric), per(reg_name, cem_row, metric)
        mean, rand = per(flow, "prior mean", metric), per(flow, "random (prior sample)", metric)
        out[metric] = {f"CEM + {flow} - prior mean": paired(f, mean),
                       f"CEM + {flow} - random prior sample": paired(f, rand),
                       f"CEM + {reg_name} - prior mean": paired(g, mean),
                       f"CEM + {flow} - CEM + {reg_name}": paired(f, g)}
    return out


def navigation_claims(by_seed: dict) -> dict:
    """CEM against each world-model-free policy on the same episodes, paired over episodes with each
    episode averaged over the seeds: the final distance to the goal (metres, lower is better) and
    success (0 / 1, higher is better); and each baseline's success against zero (its SR is above zero
    when the interval is). ``by_seed``: ``{seed: {policy: [per-episode dicts]}}`` on the same episodes."""
    from rae_nwm_jax.runners.navigate import POLICY_LABELS

    cem = POLICY_LABELS["cem"]
    first = next(iter(by_seed.values()))

    def per(name, metric):
        return np.stack([[float(r[metric]) for r in results[name]] for results in by_seed.values()])

    out = {}
    if cem in first:
        for metric in ("final_distance", "success"):
            out[metric] = {f"{cem} - {name}": paired(per(cem, metric), per(name, metric), metric == "success")
                           for name in first if name != cem}
    out["success_rate"] = {name: paired(per(name, "success"), np.zeros_like(per(name, "success")), True)
                           for name in first if name != cem}
    return out


def claims_of(open_loop: dict, plans: dict, seeds) -> dict:
    """Every claim of the report from ``{model: {seed: results}}`` of the open loop and of planning."""
    from rae_nwm_jax.demo.stages import CEM, FLOW, REG

    return {"open_loop": open_loop_claims(open_loop[FLOW], open_loop[REG], FLOW, REG),
            "planning": planning_claims(plans, FLOW, REG, CEM), "seeds": list(seeds)}
