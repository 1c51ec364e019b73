"""Late and missed samples as seeded sequences, the same wherever they are drawn.

`hil certify` draws run ``r``'s jitter and missed samples of seed ``s`` here, and a
replayed run (``[faults] sample_jitter_s``, ``missed_sample_p``, ``seed``,
``sample_stream``) draws them again here: the simulated drives take sample ``k``
``late(k)`` late, the host's controller skips sample ``k`` when ``missed(k)``. Each
kind comes in blocks of :data:`BLOCK` samples, block ``b`` from
``SeedSequence(seed, spawn_key=(stream, kind, b))``, so a run of any length (or one
that is stopped by hand) reads the same values as the campaign's fixed-length draw.
"""

from __future__ import annotations

import numpy as np
from numpy.typing import NDArray

BLOCK = 4096  # a 10 s run at 2.5 ms in one block per kind: two generators per run
_JITTER, _MISSED = 1, 2


class SampleFaults:
    """Sample ``k`` is ``late(k)`` s late (uniform in ``[0, jitter_s)``) and missed with
    probability ``missed_p``; both off at 0."""

    def __init__(self, seed: int, stream: int, jitter_s: float, missed_p: float) -> None:
        self.seed, self.stream = seed, stream
        self.jitter_s, self.missed_p = jitter_s, missed_p
        self._blocks: dict[tuple[int, int], NDArray[np.float64]] = {}

    def _block(self, kind: int, b: int) -> NDArray[np.float64]:
        blk = self._blocks.get((kind, b))
        if blk is None:
            rng = np.random.default_rng(
                np.random.SeedSequence(self.seed, spawn_key=(self.stream, kind, b))
            )
            blk = self._blocks[(kind, b)] = rng.random(BLOCK)
        return blk

    def late(self, k: int) -> float:
        if self.jitter_s <= 0:
            return 0.0
        return float(self.jitter_s * self._block(_JITTER, k // BLOCK)[k % BLOCK])

    def missed(self, k: int) -> bool:
        if self.missed_p <= 0:
            return False
        return bool(self._block(_MISSED, k // BLOCK)[k % BLOCK] < self.missed_p)

    def _series(self, kind: int, steps: int) -> NDArray[np.float64]:
        blocks = [self._block(kind, b) for b in range(-(-steps // BLOCK))]
        self._blocks.clear()  # a campaign draws each run once: keep no memory
        return np.concatenate(blocks)[:steps] if blocks else np.zeros(0)

    def jitter_series(self, steps: int) -> NDArray[np.float64] | None:
        """``late(k)`` for ``k < steps`` (None when off), as one array."""
        if self.jitter_s <= 0:
            return None
        return self.jitter_s * self._series(_JITTER, steps)

    def missed_series(self, steps: int) -> NDArray[np.bool_] | None:
        if self.missed_p <= 0:
            return None
        return self._series(_MISSED, steps) < self.missed_p
