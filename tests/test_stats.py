"""Wilson intervals of success rates, as printed beside every success figure."""

import pytest

from lerobot_ctvam.stats import format_success, wilson_interval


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
