import itertools
import math

import numpy as np
import pytest

from foam.policy.aggregation import TemporalAggregator


def reference_actions(
    chunks: dict[int, np.ndarray], steps: int, r: int, lam: float
) -> np.ndarray:
    """The spec's definition, written plainly: for each step t, of the chunks predicted at
    s <= t < s + k keep the newest min(r, count), weight w_i = exp(-lam * i) with i = 0 the
    oldest kept, and take the weighted mean."""
    out = []
    for t in range(steps):
        covering = [s for s in sorted(chunks) if s <= t < s + len(chunks[s])]
        kept = covering[-r:]
        weights = [math.exp(-lam * i) for i in range(len(kept))]
        total = sum(w * chunks[s][t - s] for w, s in zip(weights, kept))
        out.append(total / sum(weights))
    return np.array(out)


def run_aggregator(
    agg: TemporalAggregator, chunks: dict[int, np.ndarray], steps: int
) -> np.ndarray:
    out = []
    for t in range(steps):
        if agg.needs_query(t):
            agg.add(chunks[t], t)
        out.append(agg.action(t))
    return np.array(out)


def random_chunks(rng: np.random.Generator, steps: int, k: int, dim: int, every: int):
    return {s: rng.normal(size=(k, dim)) for s in range(0, steps, every)}


CASES = [
    # (k, r, lam, query_every)
    (1, 1, 0.01, 1),
    (1, 5, 0.01, 1),
    (5, 1, 0.01, 1),
    (5, 1, 0.01, 5),
    (5, 3, 0.01, 1),
    (5, 5, 0.5, 1),
    (5, 9, 0.5, 1),  # r > k
    (7, 3, 0.2, 2),
    (7, 100, 0.01, 3),  # k not a multiple of query_every, r > k
    (8, 4, 0.0, 4),  # plain mean
    (10, 4, -0.3, 1),  # negative lambda favours newer chunks
    (20, 6, 1.0, 1),
    (30, 12, 0.05, 7),
    (45, 10, 0.01, 45),  # query once per chunk
]


@pytest.mark.parametrize("k,r,lam,every", CASES)
def test_matches_reference(k: int, r: int, lam: float, every: int) -> None:
    rng = np.random.default_rng(k * 1000 + r * 10 + every)
    steps = 3 * k + 5  # covers the start-up (fewer than r chunks) and the steady state
    chunks = random_chunks(rng, steps, k, 3, every)
    agg = TemporalAggregator(k, 3, agg_range=r, agg_lambda=lam, query_every=every)
    np.testing.assert_allclose(
        run_aggregator(agg, chunks, steps), reference_actions(chunks, steps, r, lam),
        rtol=1e-12, atol=1e-12,
    )


def test_matches_reference_paper_settings() -> None:
    rng = np.random.default_rng(0)
    k, steps = 450, 600
    chunks = random_chunks(rng, steps, k, 14, 1)
    agg = TemporalAggregator(k, 14)  # defaults r = 100, lambda = 0.01
    np.testing.assert_allclose(
        run_aggregator(agg, chunks, steps), reference_actions(chunks, steps, 100, 0.01),
        rtol=1e-12, atol=1e-12,
    )


@pytest.mark.parametrize(
    "k,every,r",
    [c for c in itertools.product([1, 4, 9], [1, 2, 4], [1, 3, 50]) if c[1] <= c[0]],
)
def test_query_schedule_and_capacity(k: int, every: int, r: int) -> None:
    agg = TemporalAggregator(k, 2, agg_range=r, query_every=every)
    assert agg.capacity == min(r, math.ceil(k / every))
    for t in range(3 * k + 2):
        assert agg.needs_query(t) == (t % every == 0)
        if agg.needs_query(t):
            agg.add(np.zeros((k, 2)), t)
        agg.action(t)


def test_r1_executes_newest_chunk_open_loop() -> None:
    rng = np.random.default_rng(1)
    k, every, steps = 6, 3, 20
    chunks = random_chunks(rng, steps, k, 2, every)
    agg = TemporalAggregator(k, 2, agg_range=1, query_every=every)
    out = run_aggregator(agg, chunks, steps)
    expected = [chunks[t - t % every][t % every] for t in range(steps)]
    np.testing.assert_array_equal(out, expected)


def test_reset_forgets_previous_episode() -> None:
    rng = np.random.default_rng(2)
    k, steps = 5, 12
    first = random_chunks(rng, steps, k, 2, 1)
    second = random_chunks(rng, steps, k, 2, 1)
    agg = TemporalAggregator(k, 2, agg_range=3, agg_lambda=0.1)
    run_aggregator(agg, first, steps)
    agg.reset()
    assert agg.last_query_step is None
    np.testing.assert_allclose(
        run_aggregator(agg, second, steps), reference_actions(second, steps, 3, 0.1),
        rtol=1e-12,
    )


def test_protocol_errors() -> None:
    agg = TemporalAggregator(4, 2, query_every=2)
    with pytest.raises(RuntimeError, match="query the policy"):
        agg.action(0)
    with pytest.raises(ValueError, match="shape"):
        agg.add(np.zeros((3, 2)), 0)
    agg.add(np.zeros((4, 2)), 0)
    with pytest.raises(ValueError, match="query_every"):
        agg.add(np.zeros((4, 2)), 1)  # too soon: would overflow the sized buffer
    with pytest.raises(RuntimeError, match="no chunk covers step 4"):
        agg.action(4)  # skipped the query due at step 2
    agg.add(np.zeros((4, 2)), 2)
    with pytest.raises(ValueError, match="before the last query"):
        agg.action(1)


@pytest.mark.parametrize(
    "kwargs",
    [
        {"chunk_size": 0, "action_dim": 2},
        {"chunk_size": 4, "action_dim": 0},
        {"chunk_size": 4, "action_dim": 2, "agg_range": 0},
        {"chunk_size": 4, "action_dim": 2, "agg_lambda": float("nan")},
        {"chunk_size": 4, "action_dim": 2, "query_every": 0},
        {"chunk_size": 4, "action_dim": 2, "query_every": 5},
    ],
)
def test_rejects_bad_parameters(kwargs: dict) -> None:
    with pytest.raises(ValueError):
        TemporalAggregator(**kwargs)
