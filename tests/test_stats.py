"""Wilson intervals of success rates, as printed beside every success figure."""

import pytest

from lerobot_ctvam.stats import format_success, mcnemar_p, wilson_interval


def test_wilson_interval_matches_known_values_and_edges():
    low, high = wilson_interval(7, 20)  # statsmodels proportion_confint(7, 20, method="wilson")
    assert low == pytest.approx(0.1812, abs=1e-4) and high == pytest.approx(0.5671, abs=1e-4)
    assert wilson_interval(0, 50)[0] == 0.0 and wilson_interval(0, 50)[1] == pytest.approx(0.0713, abs=1e-4)
    assert wilson_interval(50, 50)[1] == 1.0 and wilson_interval(50, 50)[0] == pytest.approx(0.9287, abs=1e-4)
    assert format_success(21, 50) == "42.0% [29.4, 55.8] (21/50)"


def test_bad_counts_are_refused():
    with pytest.raises(ValueError, match="at least one episode"):
        wilson_interval(0, 0)
    with pytest.raises(ValueError, match="successes"):
        wilson_interval(6, 5)


def test_mcnemar_p_is_the_exact_two_sided_binomial_of_the_discordant_episodes():
    assert mcnemar_p(28, 13) == pytest.approx(0.02753, abs=1e-4)  # scipy.stats.binomtest(13, 41).pvalue
    assert mcnemar_p(13, 28) == mcnemar_p(28, 13)
    assert mcnemar_p(5, 0) == pytest.approx(2 / 32)
    assert mcnemar_p(0, 0) == 1.0 and mcnemar_p(4, 5) == 1.0
    with pytest.raises(ValueError, match=">= 0"):
        mcnemar_p(-1, 3)
