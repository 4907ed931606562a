"""The scan cache on real (synthetic) scans: hit / miss / replace, every kind of bad entry recomputed and counted,
racing writers, an unwritable root, and the caesar labeler's labels identical with and without the cache."""

from __future__ import annotations

import io
import json
import re
import threading
from pathlib import Path

import numpy as np
import pytest
import torch

from pipeline.archives import open_archive
from pipeline.labeler.base import make_labeler
from pipeline.labeler.dcrm import geometric_saliency
from pipeline.labeler.runner import PairLabelingRunner, build_teacher
from pipeline.pairs import pairs_of_archive
from pipeline.scan_cache import (
    FORMAT_VERSION,
    ScanCache,
    ScanCacheError,
    _digest,
    cache_stats,
    check_writable,
    embeddings_at,
    segmenter_hash,
)
from pipeline.segmentation.base import make_segmenter
from pipeline.sparse import voxelize

VOXEL = 0.3
FAST_CAESAR = {"satr": {"steps_per_iteration": 3, "max_iterations": 2}, "rls": {"sc2": {"max_correspondences": 1000}}}


@pytest.fixture(scope="module")
def archive(tmp_path_factory: pytest.TempPathFactory):
    from pipeline.synth.archive import SynthConfig, SynthSequence, synthesize

    out = tmp_path_factory.mktemp("cache_archive")
    synthesize(out, SynthConfig(seed=5, layouts=("kitti",), kitti_lidar="hdl32e",
                                sequences=(SynthSequence(name="00", split="train", frames=8),)))  # fmt: skip
    return open_archive("kitti", out / "kitti")


@pytest.fixture(scope="module")
def oracle():
    return make_segmenter("oracle")


@pytest.fixture(scope="module")
def scan(archive):
    return archive.load("00", 0)


def new_cache(root: Path, segmenter, precision: str = "float16") -> ScanCache:
    return ScanCache(root, segmenter, segmenter_hash("oracle", None), VOXEL, precision=precision)  # type: ignore[arg-type]


def test_miss_then_hit_and_the_entry_holds_f_sem_and_saliency_at_the_voxels(tmp_path, oracle, scan) -> None:
    cache = new_cache(tmp_path, oracle, "float32")
    first = cache.cues(scan)
    assert (cache.counters.misses, cache.counters.hits, cache.counters.replaced) == (1, 0, 0)
    assert cache.counters.bytes_written == Path(cache.entry_path(scan.content_hash)).stat().st_size
    again = new_cache(tmp_path, oracle, "float32")
    second = again.cues(scan)
    written = cache.counters.bytes_written
    assert (again.counters.hits, again.counters.misses, again.counters.bytes_read) == (1, 0, written)
    voxel_to_point = voxelize(scan.points, VOXEL).voxel_to_point.numpy()
    semantics = oracle(scan)
    for cues in (first, second):
        np.testing.assert_array_equal(cues.voxel_to_point, voxel_to_point)
        np.testing.assert_array_equal(cues.sem_embeddings, semantics.embeddings[voxel_to_point])
        np.testing.assert_array_equal(cues.sem_probabilities, semantics.probabilities()[voxel_to_point])
        expected = geometric_saliency(torch.from_numpy(scan.points[voxel_to_point]), 48).numpy()
        np.testing.assert_array_equal(cues.saliency, expected)
        assert cues.saliency_neighbours == 48


def test_float16_halves_the_semantic_bytes_and_a_miss_returns_what_a_hit_reads(tmp_path, oracle, scan) -> None:
    exact, half = new_cache(tmp_path / "a", oracle, "float32"), new_cache(tmp_path / "b", oracle, "float16")
    exact.cues(scan)
    missed = half.cues(scan)
    assert half.counters.bytes_written < 0.6 * exact.counters.bytes_written
    hit = new_cache(tmp_path / "b", oracle, "float16").cues(scan)
    np.testing.assert_array_equal(missed.sem_embeddings, hit.sem_embeddings)
    np.testing.assert_array_equal(missed.sem_probabilities, hit.sem_probabilities)
    assert hit.sem_embeddings.dtype == np.float32
    reference = oracle(scan).embeddings[hit.voxel_to_point]
    assert np.abs(hit.sem_embeddings - reference).max() < 1e-3


def rewrite_entry(path: Path, change) -> None:
    """Re-encode an entry after ``change(meta, arrays)``, with a matching digest (so only the change is wrong)."""
    with np.load(path) as entry:
        meta = json.loads(entry["meta"].tobytes())
        arrays = {name: entry[name] for name in entry.files if name != "meta"}
    change(meta, arrays)
    if "saliency" in arrays:
        meta["digest"] = _digest(arrays)
    buffer = io.BytesIO()
    np.savez(buffer, meta=np.frombuffer(json.dumps(meta).encode(), dtype=np.uint8), **arrays)
    path.write_bytes(buffer.getvalue())


def truncate(path: Path) -> None:
    path.write_bytes(path.read_bytes()[: path.stat().st_size // 2])


def flip_bytes(path: Path) -> None:
    data = bytearray(path.read_bytes())
    middle = len(data) // 2
    data[middle : middle + 8] = bytes(b ^ 0xFF for b in data[middle : middle + 8])
    path.write_bytes(bytes(data))


def wrong_shape(path: Path) -> None:
    rewrite_entry(path, lambda meta, arrays: arrays.update(sem_embeddings=arrays["sem_embeddings"][:, :-1]))


def wrong_version(path: Path) -> None:
    rewrite_entry(path, lambda meta, arrays: meta.update(format_version=FORMAT_VERSION + 1))


def wrong_voxel_map(path: Path) -> None:
    rewrite_entry(path, lambda meta, arrays: arrays.update(voxel_to_point=arrays["voxel_to_point"][::-1].copy()))


def wrong_dtype(path: Path) -> None:
    rewrite_entry(path, lambda meta, arrays: arrays.update(saliency=arrays["saliency"].astype(np.float64)))


def missing_array(path: Path) -> None:
    rewrite_entry(path, lambda meta, arrays: arrays.pop("saliency"))


def other_scan(path: Path) -> None:
    rewrite_entry(path, lambda meta, arrays: meta.update(content_hash="0" * 32))


@pytest.mark.parametrize(
    "corrupt",
    [truncate, flip_bytes, wrong_shape, wrong_version, wrong_voxel_map, wrong_dtype, missing_array, other_scan],
)
@pytest.mark.parametrize("known_map", [False, True], ids=["checked", "compared"])
def test_a_bad_entry_is_recomputed_replaced_and_counted(tmp_path, oracle, scan, corrupt, known_map) -> None:
    """Also when the caller gives the scan's voxel map (the labeler's runner), which the entry's is compared with."""
    voxel_to_point = voxelize(scan.points, VOXEL).voxel_to_point.numpy() if known_map else None
    good = new_cache(tmp_path, oracle)
    expected = good.cues(scan)
    path = Path(good.entry_path(scan.content_hash))
    corrupt(path)
    cache = new_cache(tmp_path, oracle)
    cues = cache.cues(scan, voxel_to_point)
    assert (cache.counters.replaced, cache.counters.hits, cache.counters.misses) == (1, 0, 0)
    np.testing.assert_array_equal(cues.sem_embeddings, expected.sem_embeddings)
    np.testing.assert_array_equal(cues.voxel_to_point, expected.voxel_to_point)
    after = new_cache(tmp_path, oracle)
    hit = after.cues(scan, voxel_to_point)
    assert after.counters.hits == 1  # the replacement is a valid entry
    np.testing.assert_array_equal(hit.saliency, expected.saliency)


def test_an_entry_of_another_voxel_size_or_segmenter_is_another_key(tmp_path, oracle, scan) -> None:
    new_cache(tmp_path, oracle).cues(scan)
    coarse = ScanCache(tmp_path, oracle, segmenter_hash("oracle", None), 0.5)
    other = ScanCache(tmp_path, oracle, segmenter_hash("oracle", None, {"seed": 1}), VOXEL)
    coarse.cues(scan)
    other.cues(scan)
    assert coarse.counters.misses == other.counters.misses == 1
    stats = cache_stats(tmp_path)
    assert sorted((s.voxel_size, s.entries) for s in stats) == [(0.3, 1), (0.3, 1), (0.5, 1)]
    assert all(s.segmenter == "oracle" and s.bytes > 0 for s in stats)


def test_segmenter_hash_follows_the_checkpoint_bytes(tmp_path) -> None:
    checkpoint = tmp_path / "seg.pt"
    checkpoint.write_bytes(b"weights-1")
    first = segmenter_hash("unet", checkpoint)
    checkpoint.write_bytes(b"weights-2")
    assert segmenter_hash("unet", checkpoint) != first
    assert segmenter_hash("oracle", None) != segmenter_hash("oracle", None, {"embedding_dim": 64})


def test_racing_writers_of_one_entry_leave_a_valid_entry_and_readers_never_see_a_broken_one(
    tmp_path, oracle, scan
) -> None:
    rounds, problems = 4, []
    path = Path(new_cache(tmp_path, oracle).entry_path(scan.content_hash))
    barrier = threading.Barrier(3)
    done = threading.Event()
    reader = new_cache(tmp_path, oracle)

    def write() -> None:
        cache = new_cache(tmp_path, oracle)
        for _ in range(rounds):
            barrier.wait()  # both writers start on an absent entry
            cache.cues(scan)
            barrier.wait()

    def read() -> None:
        while not done.is_set():
            if path.exists():
                try:
                    data = path.read_bytes()
                except FileNotFoundError:
                    continue
                cues, problem = reader._decode(data, scan)
                if cues is None:
                    problems.append(problem)

    writers = [threading.Thread(target=write) for _ in range(2)]
    watcher = threading.Thread(target=read)
    for thread in (*writers, watcher):
        thread.start()
    for _ in range(rounds):
        path.unlink(missing_ok=True)
        barrier.wait()
        barrier.wait()
    done.set()
    for thread in (*writers, watcher):
        thread.join()
    assert problems == []
    final = new_cache(tmp_path, oracle)
    final.cues(scan)
    assert final.counters.hits == 1
    assert not [p for p in path.parent.iterdir() if p.name.endswith(".tmp")]  # no temporaries left behind


def test_an_unwritable_root_fails_before_any_work_naming_it(tmp_path, oracle) -> None:
    blocker = tmp_path / "a-file"
    blocker.write_text("not a folder")
    root = blocker / "cache"
    with pytest.raises(ScanCacheError, match=re.escape(str(root))):
        check_writable(root)
    with pytest.raises(ScanCacheError, match=re.escape(str(root))):
        new_cache(root, oracle).check_writable()


def test_a_root_of_another_format_version_is_refused(tmp_path) -> None:
    check_writable(tmp_path)
    (tmp_path / "_cache.json").write_text(json.dumps({"format": "caesar.scan_cache", "format_version": 99}))
    with pytest.raises(ScanCacheError, match="version"):
        check_writable(tmp_path)


def test_embeddings_at_looks_up_voxel_representatives_and_refuses_other_points(tmp_path, oracle, scan) -> None:
    cues = new_cache(tmp_path, oracle, "float32").cues(scan)
    rows = np.random.default_rng(0).choice(len(cues.voxel_to_point), 50, replace=False)
    raw = cues.voxel_to_point[rows]
    np.testing.assert_array_equal(embeddings_at(cues, raw), oracle(scan).embeddings[raw])
    not_representative = np.setdiff1d(np.arange(scan.num_points), cues.voxel_to_point)[:1]
    assert embeddings_at(cues, np.concatenate([raw, not_representative])) is None


def test_caesar_labels_are_identical_with_and_without_the_cache(tmp_path, archive, oracle, one_torch_thread) -> None:
    pairs = pairs_of_archive(archive, ["00"], "train", seed=0, i_max=2)[:1]
    teacher = build_teacher(None, random_seed=0, small=True)
    plain = PairLabelingRunner(teacher, make_labeler("caesar", FAST_CAESAR), oracle).label(archive, pairs)
    cache = ScanCache(tmp_path, oracle, segmenter_hash("oracle", None), teacher.config.voxel_size, precision="float32")
    cached_runner = PairLabelingRunner(teacher, make_labeler("caesar", FAST_CAESAR), oracle, cache=cache)
    cold = cached_runner.label(archive, pairs)
    warm = cached_runner.label(archive, pairs)
    assert (cache.counters.misses, cache.counters.hits, cache.counters.replaced) == (2, 2, 0)
    for a, b, c in zip(plain, cold, warm, strict=True):
        assert a.labels.status == b.labels.status == c.labels.status == "ok"
        for other in (b, c):
            np.testing.assert_array_equal(a.labels.source_index, other.labels.source_index)
            np.testing.assert_array_equal(a.labels.target_index, other.labels.target_index)
            np.testing.assert_array_equal(a.labels.weights, other.labels.weights)
            np.testing.assert_array_equal(a.labels.T_target_source, other.labels.T_target_source)


def test_a_cache_of_another_voxel_size_than_the_teacher_is_refused(tmp_path, oracle) -> None:
    teacher = build_teacher(None, random_seed=0, small=True)
    cache = ScanCache(tmp_path, oracle, segmenter_hash("oracle", None), 0.5)
    with pytest.raises(ValueError, match=r"voxels of 0\.5 m"):
        PairLabelingRunner(teacher, make_labeler("caesar"), oracle, cache=cache)


class CountingSegmenter:
    """A real segmenter that counts its calls."""

    def __init__(self, inner) -> None:
        self.inner, self.calls = inner, 0
        self.name, self.num_classes, self.embedding_dim = inner.name, inner.num_classes, inner.embedding_dim

    def __call__(self, scan):
        self.calls += 1
        return self.inner(scan)


def test_the_students_spd_targets_from_the_cache_equal_the_segmenters(tmp_path, oracle, scan) -> None:
    from pipeline.student.trainer import _spd_targets, semantic_embeddings

    segmenter = CountingSegmenter(oracle)
    cache = new_cache(tmp_path, segmenter, "float32")
    cues = cache.cues(scan)  # the labeling job filled the entry
    calls = segmenter.calls
    raw = cues.voxel_to_point[np.random.default_rng(1).choice(len(cues.voxel_to_point), 200, replace=False)]
    weights = np.linspace(0, 1, len(raw), dtype=np.float32)
    student_voxels = voxelize(scan.points, VOXEL).point_to_voxel
    from_cache = _spd_targets(scan, segmenter, cache, raw, student_voxels, weights)
    assert segmenter.calls == calls  # read from the entry: the segmenter did not run
    direct = _spd_targets(scan, oracle, None, raw, student_voxels, weights)
    for a, b in zip(from_cache, direct, strict=True):
        assert torch.equal(a, b)
    not_representative = np.setdiff1d(np.arange(scan.num_points), cues.voxel_to_point)[:3]
    fallback = semantic_embeddings(scan, not_representative, segmenter, cache)
    assert segmenter.calls == calls + 1
    np.testing.assert_array_equal(fallback, oracle(scan).embeddings[not_representative])
