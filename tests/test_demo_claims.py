"""The demo's claim arithmetic on hand-made numbers: paired differences, the verdict's side, and the
navigation claims over seeds (the reduced demo in test_demo.py checks the report against them)."""

import numpy as np
import pytest

from rae_nwm_jax.demo.claims import navigation_claims, paired, t95


def test_paired_averages_seeds_per_unit_and_reads_the_better_side():
    a = np.array([[1.0, 2.0, 3.0, 4.0], [3.0, 4.0, 5.0, 6.0]])  # seed 1 is 2 higher on every unit
    b = np.zeros_like(a)
    c = paired(a, b)
    diff = a.mean(0)  # [2, 3, 4, 5]
    half = t95(3) * diff.std(ddof=1) / 2
    assert (c["mean"], c["lo"], c["hi"]) == pytest.approx((3.5, 3.5 - half, 3.5 + half))
    assert c["per_seed"] == pytest.approx([2.5, 4.5]) and (c["units"], c["seeds"]) == (4, 2)
    assert c["verdict"] == "fails"  # above zero, lower is better
    assert paired(a, b, higher_is_better=True)["verdict"] == "holds"  # above zero, higher is better
    assert paired(-a, b)["verdict"] == "holds" and paired(-a, b, True)["verdict"] == "fails"
    noisy = paired(np.array([1.0, -1.0, 2.0, -2.0]), np.zeros(4), True)
    assert noisy["verdict"] == "inside the noise" and noisy["seeds"] == 1


def _episodes(success, distance):
    return [{"success": s, "final_distance": d} for s, d in zip(success, distance)]


def test_navigation_claims_pair_episodes_over_seeds():
    cem, rnd, greedy = "CEM + world model", "random walk", "goal-greedy (no world model)"
    by_seed = {
        0: {cem: _episodes([1, 1, 0, 1], [0.5, 0.8, 2.0, 0.9]), rnd: _episodes([0, 1, 0, 0], [2.0, 0.9, 3.0, 2.5]),
            greedy: _episodes([1, 0, 1, 1], [0.4, 2.2, 0.7, 0.6])},
        1: {cem: _episodes([1, 0, 0, 1], [0.6, 1.5, 2.1, 0.7]), rnd: _episodes([0, 0, 0, 1], [2.4, 2.0, 2.8, 0.9]),
            greedy: _episodes([1, 0, 1, 1], [0.4, 2.2, 0.7, 0.6])},
    }
    cl = navigation_claims(by_seed)
    sr = cl["success"][f"{cem} - {rnd}"]
    assert sr["mean"] == pytest.approx(5 / 8 - 2 / 8) and sr["higher_is_better"]
    assert sr["per_seed"] == pytest.approx([0.5, 0.25])
    dist = cl["final_distance"][f"{cem} - {greedy}"]
    assert not dist["higher_is_better"] and dist["units"] == 4 and dist["seeds"] == 2
    assert dist["mean"] == pytest.approx(np.mean([(0.5 + 0.6) / 2 - 0.4, (0.8 + 1.5) / 2 - 2.2,
                                                  (2.0 + 2.1) / 2 - 0.7, (0.9 + 0.7) / 2 - 0.6]))
    # A baseline's success against zero: its SR, over the episodes
    g = cl["success_rate"][greedy]
    assert g["mean"] == pytest.approx(0.75) and g["per_seed"] == pytest.approx([0.75, 0.75])
    assert set(cl["success_rate"]) == {rnd, greedy}
    # Without the CEM policy only the baselines' rates remain
    assert set(navigation_claims({0: {rnd: by_seed[0][rnd]}})) == {"success_rate"}


def _verdicts(bullet: str) -> dict[str, str]:
    """``{verdict: the items listed under it}`` of one summary bullet (``**holds** at A ...; **fails** ...``)."""
    parts = bullet.split("**")
    return dict(zip(parts[1::2], parts[2::2]))


def test_the_summary_states_each_claims_verdict_and_never_calls_noise_a_failure():
    from rae_nwm_jax.demo.claims import fmt
    from rae_nwm_jax.demo.report import summary_section
    from rae_nwm_jax.demo.stages import FLOW, REG

    better, noise, worse = (paired(np.array(v), np.zeros(4)) for v in
                            ([-2.0, -1.5, -1.0, -2.5], [1.0, -1.0, 2.0, -2.0], [2.0, 1.5, 1.0, 2.5]))
    assert [c["verdict"] for c in (better, noise, worse)] == ["holds", "inside the noise", "fails"]
    name = f"{FLOW} - copy last"
    metrics = {"claims": {"seeds": [0], "open_loop": {"direct 1 s": {name: better}, "rollout 0.25 s": {name: noise},
                                                      "rollout 2 s": {name: worse}},
                          "planning": {"ate": {f"CEM + {FLOW} - CEM + {REG}": noise}}},
               "navigation_claims": navigation_claims({0: {"CEM + world model": _episodes([1, 1, 1, 1], [0.5] * 4),
                                                           "random walk": _episodes([0, 0, 0, 0], [2.0] * 4)}})}
    text = "\n".join(summary_section(metrics))
    assert "NO" not in text.split() and "**NO**" not in text
    bullets = {b.split(" (")[0]: b for b in text.splitlines() if b.startswith("- ")}
    ol = _verdicts(next(b for b in text.splitlines() if b.startswith(f"- {name} (")))
    assert f"direct 1 s {fmt(better)}" in ol["holds"] and f"rollout 2 s {fmt(worse)}" in ol["fails"]
    assert f"rollout 0.25 s {fmt(noise)}" in ol["inside the noise"] and "rollout 0.25 s" not in ol["fails"]
    paper = next(b for b in text.splitlines() if b.startswith(f"- CEM + {FLOW} - CEM + {REG} ("))
    assert "the paper's claim" in paper and _verdicts(paper) == {"inside the noise": f" on ATE {fmt(noise)}."}
    # Success is higher-is-better: CEM's 4 of 4 against 0 of 4 holds; the random walk's SR of 0 is noise
    nav = metrics["navigation_claims"]
    cem = next(b for b in text.splitlines() if b.startswith("- CEM + world model - random walk ("))
    assert f"success {fmt(nav['success']['CEM + world model - random walk'])}" in _verdicts(cem)["holds"]
    assert "success: higher is better" in cem and "final distance (m): lower is better" in cem
    claims = 3 + 1 + 2 + 1  # open loop, planning, CEM - random walk on two metrics, the random walk's SR
    verdicts = [c["verdict"] for c in (better, noise, worse, noise, *nav["final_distance"].values(),
                                       *nav["success"].values(), *nav["success_rate"].values())]
    assert (f"{claims} comparisons: {verdicts.count('holds')} hold, {verdicts.count('inside the noise')} inside the "
            f"noise, {verdicts.count('fails')} fail.") in text
    assert len(bullets) == 4


def test_the_reproducibility_paragraph_names_the_machine_and_links_the_cross_machine_figures():
    from rae_nwm_jax.demo.report import machine_record, reproducibility_section

    machine = machine_record()
    assert machine["backend"] == "cpu" and machine["jax"] and machine["cores"] >= 1
    text = "\n".join(reproducibility_section(machine))
    assert text.startswith("## Reproducible where") and f"JAX {machine['jax']}" in text and machine["cpu"] in text
    assert "same numbers to the last digit" in text and "docs/evaluation.md#reproducibility-across-machines" in text
    old = "\n".join(reproducibility_section(None))
    assert "not recorded" in old and "docs/evaluation.md#reproducibility-across-machines" in old
