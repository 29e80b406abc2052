"""guidedvla.stats: the exact McNemar p, the power line's sample size and the paired summary, against values
computed by hand."""

import numpy as np
import pytest

from guidedvla.stats import mcnemar_p, paired, scenes_needed


def test_mcnemar_p_is_the_exact_binomial_test_of_the_discordant_pairs():
    # 1 vs 6 discordant: 2 * (C(7,0) + C(7,1)) / 2^7 = 16 / 128
    assert mcnemar_p(1, 6) == mcnemar_p(6, 1) == 0.125
    assert mcnemar_p(0, 5) == 2 / 2**5 and mcnemar_p(3, 3) == 1.0 and mcnemar_p(0, 0) == 1.0


def test_scenes_needed_is_the_normal_approximation_for_mcnemar():
    # psi 0.2, delta 0.1: (1.959964 sqrt(0.2) + 0.841621 sqrt(0.19))^2 / 0.01 = 154.6 -> 155
    assert scenes_needed(0.2, 0.1) == 155 == scenes_needed(0.2, -0.1)
    # at that n, the exact test rejects about 80% of draws with p01 0.15, p10 0.05 (conservative: a bit less)
    draws = np.random.default_rng(0).multinomial(155, [0.15, 0.05, 0.8], size=2000)
    power = np.mean([mcnemar_p(int(b), int(a)) < 0.05 for b, a, _ in draws])
    assert 0.7 < power < 0.85
    assert scenes_needed(0.05, 0.1) == scenes_needed(0.1, 0.1)  # a difference needs that much discordance
    assert scenes_needed(0.0, 0.1) is None and scenes_needed(0.3, 0.0) is None


def test_paired_counts_discordant_scenes_and_states_the_power_line():
    a = [1, 1, 0, 0, 1, 0, 1, 1]
    b = [1, 0, 1, 1, 1, 1, 1, 1]
    r = paired(a, b)
    assert (r["n"], r["a"], r["b"], r["a_only"], r["b_only"]) == (8, 5 / 8, 7 / 8, 1, 3)
    # Agresti-Min: 1/2 added to each cell, (1.5, 3.5) discordant of 10: centre 0.2, se sqrt(5 - 2^2/10) / 10
    se = np.sqrt(5 - 0.4) / 10
    assert r["difference"]["mean"] == 0.25
    assert r["difference"]["ci95"] == pytest.approx([0.2 - 1.959964 * se, 0.2 + 1.959964 * se])
    # no discordance in 40 scenes is not certainty: the interval keeps a width (plain Wald gives [0, 0])
    lo, hi = paired([1] * 34 + [0] * 6, [1] * 34 + [0] * 6)["difference"]["ci95"]
    assert lo < -0.02 and hi > 0.02 and lo == pytest.approx(-hi)
    assert r["mcnemar_p"] == 2 * 5 / 16 and r["scenes_needed"] == scenes_needed(0.5, 0.1)
    assert f"needs {r['scenes_needed']} scenes" in r["power"] and "4 of 8 scenes" in r["power"]
    assert "no discordant scene in 2" in paired([1, 0], [1, 0])["power"]
    with pytest.raises(ValueError):
        paired([1], [1, 0])
