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
