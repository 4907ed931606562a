"""The dense evaluation sampler's windowed search gives exactly the pairs of the full scan it replaces."""

from __future__ import annotations

import numpy as np
import pytest

from pipeline.metrics import DISTANCE_BINS
from pipeline.pairs import dense_evaluation_pairs, with_ground_truth
from schemas.scan import ScanPair, SequenceIndex


def full_scan_pairs(index: SequenceIndex, keep_every: int = 3, seed: int = 0) -> list[ScanPair]:
    """The protocol as first written: every start frame's distances to all later frames."""
    rng = np.random.default_rng(seed)
    positions, frames, pairs = index.positions, index.frames, []
    for low, high in DISTANCE_BINS:
        collected = []
        for i in range(len(frames)):
            d = rng.uniform(low, high)
            dist = np.linalg.norm(positions[i + 1 :] - positions[i], axis=1)
            beyond = np.flatnonzero(dist >= d)
            if len(beyond) == 0:
                continue
            j = i + int(beyond[0])
            if j > i and low <= dist[j - i - 1] < high:
                collected.append(with_ground_truth(index, int(frames[i]), int(frames[j])))
        pairs.extend(collected[::keep_every])
    return pairs


def wandering(n: int, seed: int) -> SequenceIndex:
    """A drive that stops, reverses and loops back over itself (windows end mid-way through such stretches)."""
    rng = np.random.default_rng(seed)
    heading = np.cumsum(rng.normal(0, 0.2, n))
    speed = rng.choice([0.0, 0.3, 1.5, 4.0], n, p=[0.15, 0.3, 0.4, 0.15]) * rng.choice([1, -1], n, p=[0.9, 0.1])
    poses = np.tile(np.eye(4), (n, 1, 1))
    poses[:, 0, 3], poses[:, 1, 3] = np.cumsum(speed * np.cos(heading)), np.cumsum(speed * np.sin(heading))
    frames = np.cumsum(rng.integers(1, 3, n))  # gaps in the frame numbers
    return SequenceIndex("08", frames.astype(np.int64), poses)


@pytest.mark.parametrize("seed", [0, 1, 2])
def test_windowed_search_equals_the_full_scan(seed: int) -> None:
    index = wandering(700, seed)
    expected = full_scan_pairs(index, seed=seed)
    got = dense_evaluation_pairs(index, seed=seed)
    assert len(expected) > 50
    assert [(p.source, p.target, p.distance_m) for p in got] == [(p.source, p.target, p.distance_m) for p in expected]
