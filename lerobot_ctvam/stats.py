"""Success rates with their uncertainty: the Wilson score interval of a binomial proportion, and the exact
McNemar test of two settings run from the same starts."""

import math


def wilson_interval(successes: int, n: int, z: float = 1.96) -> tuple[float, float]:
    """95% (z = 1.96) confidence interval of a success rate from n episodes; sound at 0 and n successes."""
    if n <= 0:
        raise ValueError(f"A success rate needs at least one episode, got n={n}.")
    if not 0 <= successes <= n:
        raise ValueError(f"successes must be in [0, {n}], got {successes}.")
    p = successes / n
    centre = (p + z * z / (2 * n)) / (1 + z * z / n)
    half = z * math.sqrt(p * (1 - p) / n + z * z / (4 * n * n)) / (1 + z * z / n)
    return max(0.0, centre - half), min(1.0, centre + half)


def percent_interval(percent: float, n: int) -> tuple[float, float]:
    """The 95% interval, in %, of a success rate given in % over n episodes (lerobot-eval's pc_success)."""
    low, high = wilson_interval(round(percent * n / 100), n)
    return 100 * low, 100 * high


def format_success(successes: int, n: int) -> str:
    """'42.0% [29.4, 55.8] (21/50)': the rate, its 95% interval and the counts."""
    low, high = wilson_interval(successes, n)
    return f"{100 * successes / n:.1f}% [{100 * low:.1f}, {100 * high:.1f}] ({successes}/{n})"


def mcnemar_p(only_a: int, only_b: int) -> float:
    """Two-sided exact McNemar p-value of two settings run from the same seeds: only_a episodes succeeded with
    the first alone, only_b with the second alone (the episodes both solved or both failed say nothing of which
    is better). Under no difference each discordant episode goes either way with probability 1/2."""
    if only_a < 0 or only_b < 0:
        raise ValueError(f"Episode counts must be >= 0, got {only_a} and {only_b}.")
    n, k = only_a + only_b, min(only_a, only_b)
    return min(1.0, 2 * sum(math.comb(n, i) for i in range(k + 1)) / 2**n)
