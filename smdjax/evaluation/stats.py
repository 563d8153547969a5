"""Success rates with Wilson score intervals (Wilson 1927; Newcombe 1998, method 3).

For ``k`` successes in ``n`` episodes, ``p = k / n`` and ``z`` the normal quantile of the level::

    centre    = (p + z^2 / (2 n)) / (1 + z^2 / n)
    half-width = z sqrt(p (1 - p) / n + z^2 / (4 n^2)) / (1 + z^2 / n)

Unlike the normal approximation ``p +- z sqrt(p (1 - p) / n)`` it stays inside ``[0, 1]`` and is not
empty at ``k = 0`` or ``k = n``, which matters for cells of 10 to 100 episodes.
"""

from __future__ import annotations

import math

#: Two-sided 95% normal quantile.
Z95 = 1.959963984540054


def wilson_interval(successes: int, episodes: int, z: float = Z95) -> tuple[float, float]:
    """``(low, high)`` Wilson score interval of a success rate; ``(0, 1)`` when ``episodes == 0``."""
    k, n = int(successes), int(episodes)
    if n < 0 or not 0 <= k <= max(n, 0):
        raise ValueError(f"need 0 <= successes <= episodes, got {k} of {n}")
    if n == 0:
        return 0.0, 1.0
    p = k / n
    denom = 1.0 + z * z / n
    centre = (p + z * z / (2 * n)) / denom
    half = z * math.sqrt(p * (1.0 - p) / n + z * z / (4.0 * n * n)) / denom
    return max(0.0, centre - half), min(1.0, centre + half)


def success_rate(successes: int, episodes: int) -> dict:
    """``{"episodes", "successes", "success_rate", "ci95": [low, high]}`` (rate ``None`` without episodes)."""
    low, high = wilson_interval(successes, episodes)
    return {
        "episodes": int(episodes),
        "successes": int(successes),
        "success_rate": successes / episodes if episodes else None,
        "ci95": [low, high],
    }
