from dataclasses import replace

import numpy as np
import pytest

from pipeline.geometry import invert, transform_points
from pipeline.metrics import DISTANCE_BINS
from pipeline.pairs import (
    bin_index,
    dense_evaluation_pairs,
    eyoc_evaluation_pairs,
    i_max_schedule,
    limit_per_bin,
    read_pairs_csv,
    training_pairs,
    with_ground_truth,
    write_pairs_csv,
)
from schemas.scan import SequenceIndex


def drive(n_frames: int, step_m: float = 1.0, frames: np.ndarray | None = None, name: str = "08") -> SequenceIndex:
    """A sequence driving along a gentle curve, ``step_m`` per frame, yawing with the heading."""
    frames = np.arange(n_frames) if frames is None else frames
    poses = np.tile(np.eye(4), (len(frames), 1, 1))
    s = frames * step_m
    yaw = 0.002 * s
    poses[:, 0, 0], poses[:, 0, 1], poses[:, 1, 0], poses[:, 1, 1] = np.cos(yaw), -np.sin(yaw), np.sin(yaw), np.cos(yaw)
    poses[:, 0, 3], poses[:, 1, 3] = np.sin(yaw) / 0.002, (1 - np.cos(yaw)) / 0.002
    return SequenceIndex(name, frames.astype(np.int64), poses)


def test_ground_truth_maps_source_into_target():
    index = drive(30)
    pair = with_ground_truth(index, 3, 17)
    assert pair.T_target_source is not None and pair.distance_m is not None
    p_source = np.array([[1.0, 2.0, 0.5]])
    world = transform_points(index.pose_of(3), p_source)
    np.testing.assert_allclose(
        transform_points(pair.T_target_source, p_source), transform_points(invert(index.pose_of(17)), world)
    )
    assert pair.distance_m == pytest.approx(14.0, abs=0.01)


def test_dense_evaluation_pairs_fall_in_their_bins_and_keep_every_third():
    index = drive(300)
    pairs = dense_evaluation_pairs(index, seed=1)
    every = dense_evaluation_pairs(index, keep_every=1, seed=1)  # same draws, nothing dropped
    for low, high in DISTANCE_BINS:
        in_bin = [p.pair_id for p in pairs if low <= p.distance_m < high]
        all_in_bin = [p for p in every if low <= p.distance_m < high]
        assert in_bin, f"bin [{low},{high}) is empty"
        assert in_bin == [p.pair_id for p in all_in_bin][::3]
        # one candidate per start frame, the target ahead of it and at most ``high`` metres away
        assert len({p.source for p in all_in_bin}) == len(all_in_bin)
        assert all(p.target - p.source <= high for p in all_in_bin)
    assert sum(low <= p.distance_m < high for p in pairs for low, high in DISTANCE_BINS) == len(pairs)
    assert [p.pair_id for p in dense_evaluation_pairs(index, seed=1)] == [p.pair_id for p in pairs]
    assert [p.pair_id for p in dense_evaluation_pairs(index, seed=2)] != [p.pair_id for p in pairs]


def test_dense_evaluation_pairs_on_a_partial_sequence_reference_present_frames_only():
    frames = np.array([f for f in range(200) if f % 7 != 3])
    index = drive(0, frames=frames)
    pairs = dense_evaluation_pairs(index, keep_every=1)
    present = set(frames.tolist())
    assert pairs and all(p.source in present and p.target in present for p in pairs)


def test_i_max_schedule_matches_eyoc():
    for epoch in range(10):
        assert i_max_schedule(epoch, 10, 30) == int(29 * epoch / 9) + 1
    assert i_max_schedule(0, 5, 11) == 1 and i_max_schedule(4, 5, 11) == 11
    with pytest.raises(ValueError, match="epoch"):
        i_max_schedule(5, 5, 11)


def test_training_pairs_intervals_and_filters():
    index = drive(400, step_m=5.0)
    rng = np.random.default_rng(0)
    pairs = training_pairs(index, i_max=8, rng=rng, start_every=11)
    assert pairs
    assert all(p.source % 11 == 0 for p in pairs)
    intervals = {p.target - p.source for p in pairs}
    assert intervals <= set(range(1, 9)) and len(intervals) > 3
    near = training_pairs(index, i_max=30, rng=np.random.default_rng(0), max_distance_m=100.0)
    assert near and all(p.distance_m <= 100.0 for p in near)
    partial = drive(0, frames=np.arange(0, 400, 2))  # odd frames missing
    assert all(p.target % 2 == 0 for p in training_pairs(partial, 5, np.random.default_rng(0)))


def test_training_intervals_count_scans_where_ids_are_any_numbers():
    ids = np.array([100, 250, 251, 900, 1000, 1003, 1004])  # a folder's stem numbers: gaps, timestamps
    index = drive(0, frames=ids)
    by_number = training_pairs(index, 1, np.random.default_rng(0), start_every=1)
    assert [(p.source, p.target) for p in by_number] == [(250, 251), (1003, 1004)]  # only where ids are adjacent
    by_scan = training_pairs(index, 1, np.random.default_rng(0), start_every=2, intervals_count_scans=True)
    assert [(p.source, p.target) for p in by_scan] == [(100, 250), (251, 900), (1000, 1003)]  # the next scan
    rng_a, rng_b = np.random.default_rng(5), np.random.default_rng(5)
    plain = drive(60)  # ids 0..59: both ways give the same pairs from the same draws
    assert [p.pair_id for p in training_pairs(plain, 4, rng_a)] == [
        p.pair_id for p in training_pairs(plain, 4, rng_b, intervals_count_scans=True)
    ]


def test_listed_pairs_are_checked_against_the_archive(tmp_path):
    from pipeline.archives import open_archive
    from pipeline.pairs import PairSelectionError, check_listed_pairs
    from schemas.scan import ScanPair

    (tmp_path / "08").mkdir()
    for stem in ("010", "012", "014"):
        np.zeros((4, 4), np.float32).tofile(tmp_path / "08" / f"{stem}.bin")
    archive = open_archive("folder", tmp_path)  # frame ids 10, 12, 14: the stems' numbers
    check_listed_pairs(archive, [ScanPair("08", 12, 10)], "list.csv")
    with pytest.raises(PairSelectionError, match=r"list.csv: pair 2 \(08/000001-000002\): no frame 1 in sequence 08"):
        check_listed_pairs(archive, [ScanPair("08", 12, 10), ScanPair("08", 1, 2)], "list.csv")
    with pytest.raises(PairSelectionError, match="no sequence '00'; valid: 08"):
        check_listed_pairs(archive, [ScanPair("00", 1, 2)], "list.csv")
    with pytest.raises(PairSelectionError, match="no pairs listed"):
        check_listed_pairs(archive, [], "list.csv")


def test_pair_csv_round_trip(tmp_path):
    pairs = eyoc_evaluation_pairs([drive(120), drive(90, name="09")])
    path = tmp_path / "pairs.csv"
    write_pairs_csv(path, pairs)
    back = read_pairs_csv(path)
    assert [p.pair_id for p in back] == [p.pair_id for p in pairs]
    for a, b in zip(pairs, back, strict=True):
        np.testing.assert_allclose(a.T_target_source, b.T_target_source, atol=1e-6)
        assert b.distance_m == pytest.approx(a.distance_m, abs=1e-4)
        assert b.sampled_bin == a.sampled_bin is not None


def test_plain_pair_list_and_bad_rows(tmp_path):
    path = tmp_path / "mine.csv"
    path.write_text("sequence,source,target\n08,0,10\n08,5,25\n")
    assert [(p.sequence, p.source, p.target) for p in read_pairs_csv(path)] == [("08", 0, 10), ("08", 5, 25)]
    path.write_text("sequence,source\n08,0\n")
    with pytest.raises(ValueError, match="missing column"):
        read_pairs_csv(path)
    path.write_text("sequence,source,target\n08,0,ten\n")
    with pytest.raises(ValueError, match=r"mine.csv:2: column target"):
        read_pairs_csv(path)


def test_pair_csv_sampled_bin_errors(tmp_path):
    path = tmp_path / "bins.csv"
    path.write_text('sequence,source,target,sampled_bin\n08,0,10,"[5,10)"\n08,0,12,\n08,0,14,5-10\n')
    with pytest.raises(ValueError, match=r"bins.csv:4: column sampled_bin must look like \[5,10\), got '5-10'"):
        read_pairs_csv(path)
    path.write_text('sequence,source,target,sampled_bin\n08,0,10,"[5,10)"\n08,0,12,\n')
    assert [p.sampled_bin for p in read_pairs_csv(path)] == [(5.0, 10.0), None]


# EYOC's test pairs, re-implemented from the protocol's description with numpy's global generator and plain
# loops over frame numbers (every frame on disk, row i = frame i), to compare with pipeline.pairs pair for pair.
def eyoc_reference(drives: list[tuple[str, np.ndarray]], bins=DISTANCE_BINS) -> list[tuple[str, int, int, float]]:
    out = []
    for low, high in bins:
        kept = []
        for name, positions in drives:
            np.random.seed(0)  # noqa: NPY002 - EYOC's generator, on purpose
            start = 0
            while start < len(positions):
                d = np.random.uniform(low, high)  # noqa: NPY002
                first = None
                for frame in range(start, min(start + int(10 * high), len(positions))):
                    if np.linalg.norm(positions[frame] - positions[start]) > d:
                        first = frame
                        break
                if first is None:
                    start += 1
                elif 0 <= first - 1 < len(positions):
                    kept.append((name, start, first - 1, low))
                    start += 11
                else:
                    start += 1
        out.extend(kept[::3])
    return out


def drive_at(rate_hz: float, seconds: float, name: str) -> tuple[SequenceIndex, np.ndarray]:
    """A drive whose speed varies between 0 (a stop of 4 s) and 16 m/s, sampled at ``rate_hz``."""
    t = np.arange(int(seconds * rate_hz)) / rate_hz
    speed = np.clip(8 + 8 * np.sin(t / 7.0), 0, None) * (np.abs(t - 30) > 2)
    along = np.concatenate([[0.0], np.cumsum(speed[1:] / rate_hz)])
    positions = np.stack([along, 0.05 * along, np.zeros_like(along)], axis=1)
    poses = np.tile(np.eye(4), (len(t), 1, 1))
    poses[:, :3, 3] = positions
    return SequenceIndex(name, np.arange(len(t), dtype=np.int64), poses), positions


@pytest.mark.parametrize("rate_hz", [10.0, 2.0])
def test_eyoc_pairs_match_the_protocol_pair_for_pair(rate_hz):
    drives = [drive_at(rate_hz, seconds, name) for seconds, name in ((70, "08"), (45, "09"), (60, "10"))]
    pairs = eyoc_evaluation_pairs([index for index, _ in drives])
    expected = eyoc_reference([(index.sequence, positions) for index, positions in drives])
    assert [(p.sequence, p.source, p.target, p.sampled_bin[0]) for p in pairs] == expected
    low_of = {p.pair_id + str(p.sampled_bin): p for p in pairs}
    assert len(low_of) == len(pairs)
    # pairs below their bin are kept and count in it (at 2 Hz even a frame paired with itself)
    below = [p for p in pairs if p.distance_m < p.sampled_bin[0]]
    assert below and all(bin_index(p) == DISTANCE_BINS.index(p.sampled_bin) for p in below)
    if rate_hz == 2.0:
        assert any(p.source == p.target for p in pairs)
    # within one bin and drive, kept pairs start 11 frames apart or more (3 x 11 after the thinning)
    walk = eyoc_evaluation_pairs([drives[0][0]], bins=[(10, 20)], keep_every=1)
    gaps = np.diff([p.source for p in walk])
    assert len(walk) > 3 and gaps.min() >= 11 and (gaps == 11).any()


def test_eyoc_walk_ends_at_the_first_frame_not_on_disk():
    index, _ = drive_at(10.0, 40, "08")
    assert index.T_world_sensor is not None
    hole = np.arange(200, 211)  # 11 frames: a walk moving 1 or 11 frames at a time lands on one of them
    gap = SequenceIndex("08", np.delete(index.frames, hole), np.delete(index.T_world_sensor, hole, axis=0))
    full = eyoc_evaluation_pairs([index], bins=[(5, 10)], keep_every=1)
    cut = eyoc_evaluation_pairs([gap], bins=[(5, 10)], keep_every=1)
    assert cut and all(p.source < 200 for p in cut) and any(p.source > 211 for p in full)
    before = [p.pair_id for p in full if p.target < 199]  # decided before any window reaches the hole
    assert [p.pair_id for p in cut][: len(before)] == before


def test_limit_per_bin_uses_the_sampled_bin_and_keeps_outside_pairs():
    index = drive(300)
    inside = with_ground_truth(index, 0, 7)  # 7 m
    sampled_low = replace(with_ground_truth(index, 0, 3), sampled_bin=(5.0, 10.0))  # 3 m, drawn for [5,10)
    outside = with_ground_truth(index, 0, 60)  # 60 m: no bin
    assert [bin_index(p) for p in (inside, sampled_low, outside)] == [0, 0, None]
    kept = limit_per_bin([inside, sampled_low, outside], 1)
    assert [p.pair_id for p in kept] == [outside.pair_id, inside.pair_id]
