"""Online temporal aggregation of predicted action chunks (policy spec §4).

The policy is queried every ``query_every`` steps and each query returns a chunk of ``k``
future actions. The action executed at step ``t`` blends the chunks that still cover ``t``:
of all chunks predicted at steps ``s <= t < s + k`` keep the most recent ``m = min(r, count)``
and average them with weights ``w_i = exp(-lambda * i)``, ``i = 0`` being the oldest kept
chunk (ACT's convention: with ``lambda > 0`` older predictions weigh more, which smooths).

ACT computes this with a ``T x (T + k)`` table of every prediction of the episode. Here only
the chunks that can still contribute are stored: a chunk queried at ``s`` is useless once
``t >= s + k``, and queries are at least ``query_every`` steps apart, so at most
``ceil(k / query_every)`` chunks are alive at once, and of those only the ``r`` newest count.
A ring buffer of ``min(r, ceil(k / query_every))`` chunks therefore suffices, and a step costs
one gather of ``m`` rows and one weighted sum.
"""

from __future__ import annotations

import math

import numpy as np
from numpy.typing import ArrayLike, NDArray

__all__ = ["TemporalAggregator"]


class TemporalAggregator:
    """Blend overlapping action chunks online; one instance per episode stream.

    Protocol per control step ``t`` (non-decreasing within an episode)::

        if agg.needs_query(t):
            agg.add(policy(obs), t)
        action = agg.action(t)

    ``agg_range=1`` executes the newest chunk as is; ``query_every > 1`` executes it open
    loop between queries (with ``agg_range=1`` this is plain chunked execution).

    Args:
        chunk_size: ``k``, actions per predicted chunk.
        action_dim: size of one action.
        agg_range: ``r``, the most chunks blended for one step (paper: 100).
        agg_lambda: ``lambda`` in ``w_i = exp(-lambda * i)`` (paper: 0.01); 0 is a plain mean,
            negative values favour newer chunks.
        query_every: steps between policy queries, from 1 to ``chunk_size`` (beyond that some
            steps would have no chunk covering them).
    """

    def __init__(
        self,
        chunk_size: int,
        action_dim: int,
        agg_range: int = 100,
        agg_lambda: float = 0.01,
        query_every: int = 1,
    ) -> None:
        if chunk_size < 1:
            raise ValueError(f"chunk_size must be >= 1, got {chunk_size}")
        if action_dim < 1:
            raise ValueError(f"action_dim must be >= 1, got {action_dim}")
        if agg_range < 1:
            raise ValueError(f"agg_range must be >= 1, got {agg_range}")
        if not math.isfinite(agg_lambda):
            raise ValueError(f"agg_lambda must be finite, got {agg_lambda}")
        if not 1 <= query_every <= chunk_size:
            raise ValueError(
                f"query_every must be in [1, chunk_size={chunk_size}], got {query_every}"
            )
        self.chunk_size = chunk_size
        self.action_dim = action_dim
        self.agg_range = agg_range
        self.agg_lambda = agg_lambda
        self.query_every = query_every

        self.capacity = min(agg_range, math.ceil(chunk_size / query_every))
        self._chunks = np.zeros((self.capacity, chunk_size, action_dim), dtype=np.float64)
        self._starts = np.zeros(self.capacity, dtype=np.int64)
        # Weights for the m kept chunks are _weights[:m] (index 0 = oldest kept), normalised
        # by _weight_sums[m]; both depend only on m, so they are computed once here.
        self._weights = np.exp(-agg_lambda * np.arange(self.capacity, dtype=np.float64))
        self._weight_sums = np.concatenate(([0.0], np.cumsum(self._weights)))
        self.reset()

    def reset(self) -> None:
        """Forget all chunks; call at the start of every episode."""
        self._size = 0
        self._next_slot = 0
        # Slots ordered oldest to newest, kept up to date by add() so action() needs no
        # modular arithmetic.
        self._order = np.zeros(0, dtype=np.int64)

    @property
    def last_query_step(self) -> int | None:
        """Step of the newest chunk, or None before the first query of the episode."""
        if self._size == 0:
            return None
        return int(self._starts[self._order[-1]])

    def needs_query(self, t: int) -> bool:
        """Whether the policy must be queried at step ``t`` (and its chunk given to add)."""
        last = self._check_time(t)
        return last is None or t - last >= self.query_every

    def add(self, chunk: ArrayLike, t: int) -> None:
        """Store the chunk predicted at step ``t``; ``chunk[j]`` is the action for ``t + j``.

        Only allowed when ``needs_query(t)``: the buffer is sized for queries at least
        ``query_every`` apart, and an extra chunk would evict one that still counts.
        """
        chunk = np.asarray(chunk)
        if chunk.shape != (self.chunk_size, self.action_dim):
            raise ValueError(
                f"chunk must have shape {(self.chunk_size, self.action_dim)}, got {chunk.shape}"
            )
        if not self.needs_query(t):
            raise ValueError(
                f"add at step {t} is {t - self.last_query_step} step(s) after the last query; "
                f"query_every={self.query_every} (check needs_query first)"
            )
        slot = self._next_slot
        self._chunks[slot] = chunk
        self._starts[slot] = t
        self._next_slot = (slot + 1) % self.capacity
        if self._size < self.capacity:
            self._size += 1
            self._order = np.arange(self._size, dtype=np.int64)
        else:
            # Full: the slot just written held the oldest chunk, so the oldest is now next.
            self._order = np.roll(self._order, -1)

    def action(self, t: int) -> NDArray[np.float64]:
        """The blended action for step ``t``, shape ``(action_dim,)``, float64."""
        last = self._check_time(t)
        if last is None or t >= last + self.chunk_size:
            raise RuntimeError(f"no chunk covers step {t}; query the policy first")
        offsets = t - self._starts[self._order]
        # Starts increase along _order, so the chunks still covering t are a suffix of it.
        alive = int(np.count_nonzero(offsets < self.chunk_size))
        m = min(self.agg_range, alive)
        slots = self._order[-m:]
        rows = self._chunks[slots, offsets[-m:]]
        return (self._weights[:m] @ rows) / self._weight_sums[m]

    def _check_time(self, t: int) -> int | None:
        """Reject steps before the newest chunk (time runs forward); return its step."""
        last = self.last_query_step
        if last is not None and t < last:
            raise ValueError(f"step {t} is before the last query at step {last}; reset first")
        return last
