"""Paired comparison of two policies evaluated on the same initial states: exact McNemar.

Every policy of a study rolls out trial ``i`` of a task from the same seed, hence from the same
initial state, so the outcomes come in pairs. Only the discordant pairs carry information on
which policy is better: ``b`` states where the reference succeeded and the baseline failed,
``c`` the reverse. Under the null hypothesis (both succeed with the same probability on each
state) ``b`` is Binomial(b + c, 1/2) given ``b + c``, and the exact two-sided p-value is
``min(1, 2 * P(X <= min(b, c)))``.

Why exact McNemar and not a paired bootstrap: with 20-50 trials per task and many tasks at 0%
or 100%, discordant counts are small (often 0-5), where the chi-square form is off and a
bootstrap interval collapses to a point; the exact test is valid at any count, needs no
resampling (a rebuilt report is identical), and uses the pairing, which an unpaired two-
proportion test would throw away. It is computed with integers (``math.comb``), so it is exact
and needs no scipy; tests check it against scipy's binomial test.
"""

from __future__ import annotations

import math
from collections.abc import Iterable, Mapping
from fractions import Fraction
from typing import Any

__all__ = ["TEST_NAME", "TEST_WHY", "mcnemar_exact", "paired_counts"]

TEST_NAME = "exact McNemar (two-sided binomial test on the discordant pairs)"
TEST_WHY = ("the policies roll out from the same initial states, so outcomes are paired; only "
            "discordant pairs tell them apart, and at 20-50 trials per task their counts are "
            "small (often 0-5), where the chi-square approximation is off and a bootstrap "
            "interval degenerates, while the exact test is valid at any count and deterministic")


def mcnemar_exact(b: int, c: int) -> float:
    """Two-sided exact McNemar p-value for ``b`` and ``c`` discordant pairs (1.0 when none)."""
    for name, value in (("b", b), ("c", c)):
        if not isinstance(value, int) or value < 0:
            raise ValueError(f"{name}={value!r} is invalid: need a count >= 0")
    n = b + c
    if n == 0:
        return 1.0
    tail = sum(math.comb(n, k) for k in range(min(b, c) + 1))
    return float(min(Fraction(1), Fraction(2 * tail, 2**n)))


def paired_counts(reference: Iterable[Mapping[str, Any]],
                  baseline: Iterable[Mapping[str, Any]]) -> dict[str, Any]:
    """Pair two policies' episode records of one task by seed; counts, rates and the p-value.

    Episodes without a partner (a seed only one side ran) are counted in ``unpaired`` and left
    out of everything else.
    """
    mine = {episode["seed"]: bool(episode["success"]) for episode in reference}
    theirs = {episode["seed"]: bool(episode["success"]) for episode in baseline}
    seeds = sorted(mine.keys() & theirs.keys())
    return _summary([(mine[s], theirs[s]) for s in seeds], len(mine.keys() ^ theirs.keys()))


def pooled(entries: Iterable[Mapping[str, Any]]) -> dict[str, Any]:
    """Sum per-task :func:`paired_counts` results into one comparison over all their pairs."""
    entries = list(entries)
    both = sum(e["both"] for e in entries)
    b = sum(e["reference_only"] for e in entries)
    c = sum(e["baseline_only"] for e in entries)
    neither = sum(e["neither"] for e in entries)
    pairs = [(True, True)] * both + [(True, False)] * b + [(False, True)] * c + [(False, False)] * neither
    summary = _summary(pairs, sum(e["unpaired"] for e in entries))
    summary["tasks"] = len(entries)
    return summary


def _summary(pairs: list[tuple[bool, bool]], unpaired: int) -> dict[str, Any]:
    n = len(pairs)
    b = sum(1 for a, z in pairs if a and not z)
    c = sum(1 for a, z in pairs if z and not a)
    reference = sum(a for a, _ in pairs)
    baseline = sum(z for _, z in pairs)
    return {
        "pairs": n,
        "reference_successes": reference,
        "baseline_successes": baseline,
        "difference": (reference - baseline) / n if n else None,
        "both": sum(1 for a, z in pairs if a and z),
        "reference_only": b,
        "baseline_only": c,
        "neither": sum(1 for a, z in pairs if not a and not z),
        "p_value": mcnemar_exact(b, c),
        "unpaired": unpaired,
    }
