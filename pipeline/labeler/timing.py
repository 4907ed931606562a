"""Per-stage seconds of a labeler: ``timed(stage)`` around each stage, the totals into ``PairLabels.timings``."""

from __future__ import annotations

import time
from collections.abc import Iterator
from contextlib import contextmanager


class StageTimes:
    """(stage, seconds) entries in the order the stages ran."""

    def __init__(self) -> None:
        self.entries: list[tuple[str, float]] = []

    @contextmanager
    def timed(self, stage: str) -> Iterator[None]:
        """Adds the seconds the block takes as an entry of ``stage`` (also when it raises)."""
        start = time.perf_counter()
        try:
            yield
        finally:
            self.entries.append((stage, time.perf_counter() - start))

    def seconds(self, stage: str) -> float:
        return sum(seconds for name, seconds in self.entries if name == stage)

    def totals(self, shares: int = 1) -> tuple[tuple[str, float], ...]:
        """Each stage's seconds summed (in the order the stages first ran), divided by ``shares`` (the pairs of a
        batch that shared them)."""
        stages = dict.fromkeys(name for name, _ in self.entries)
        return tuple((stage, self.seconds(stage) / shares) for stage in stages)
