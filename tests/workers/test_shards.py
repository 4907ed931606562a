"""A job's pair selection: the evaluation sampler it names decides its pairs (no Ray needed)."""

from __future__ import annotations

from pathlib import Path

from pipeline.archives import open_archive
from pipeline.pairs import pairs_of_archive
from schemas.jobs import PairSelection
from tests.workers.conftest import make_spec
from workers.shards import select_pairs


def test_a_jobs_eval_pairs_follow_its_sampler(small_kitti: Path, tmp_path: Path) -> None:
    archive = open_archive("kitti", small_kitti)
    default = make_spec(small_kitti, tmp_path / "store", pairs=PairSelection(protocol="eval", split="test"))
    assert default.pairs.sampler == "eyoc"  # the protocol's, unless a spec says otherwise
    eyoc = select_pairs(default, archive)
    expected = list(dict.fromkeys(p.pair_id for p in pairs_of_archive(archive, ["08"], "eval", sampler="eyoc")))
    assert [p.pair_id for p in eyoc] == expected and all(p.sampled_bin is not None for p in eyoc)
    dense_spec = default.model_copy(update={"pairs": PairSelection(protocol="eval", sampler="dense", split="test")})
    dense = select_pairs(dense_spec, archive)
    assert len(dense) > len(eyoc) and all(p.sampled_bin is None for p in dense)
