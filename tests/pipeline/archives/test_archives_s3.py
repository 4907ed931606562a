"""KITTI, nuScenes and folder archives read from a bucket of the test S3 server equal the same archives on disk."""

from __future__ import annotations

from pathlib import Path
from typing import Any

import numpy as np
import pytest

from pipeline import objstore
from pipeline.archives import ArchiveError, open_archive
from tests import s3_server


@pytest.fixture(scope="module")
def tiny_synth(tmp_path_factory: pytest.TempPathFactory) -> Path:
    from pipeline.synth.archive import SynthConfig, SynthSequence, synthesize

    out = tmp_path_factory.mktemp("tiny_synth")
    config = SynthConfig(seed=5, kitti_lidar="hdl32e", sequences=(SynthSequence(name="08", split="test", frames=12),))
    synthesize(out, config)
    return out


@pytest.fixture(scope="module")
def bucket(s3_endpoint: str, tiny_synth: Path, koide_folder: Path) -> str:
    """One bucket holding the tiny KITTI and nuScenes archives and the real-scan folder archive."""
    name = s3_server.new_bucket("archives")
    s3_server.upload_tree(tiny_synth / "kitti", name, "lidar/kitti")
    s3_server.upload_tree(tiny_synth / "nuscenes", name, "lidar/nuscenes")
    s3_server.upload_tree(koide_folder, name, "fleet/koide")
    return name


CASES = [("kitti", "kitti", "lidar/kitti"), ("nuscenes", "nuscenes", "lidar/nuscenes")]


def _local_root(dataset_dir: str, tiny_synth: Path, koide_folder: Path) -> Path:
    return koide_folder if dataset_dir == "koide" else tiny_synth / dataset_dir


@pytest.mark.parametrize(
    ("dataset", "local_dir", "prefix"),
    [*CASES, ("folder", "koide", "fleet/koide")],
    ids=["kitti", "nuscenes", "folder"],
)
def test_bucket_archive_equals_local_archive(
    dataset: str,
    local_dir: str,
    prefix: str,
    bucket: str,
    tiny_synth: Path,
    koide_folder: Path,
    monkeypatch: pytest.MonkeyPatch,
) -> None:
    local = open_archive(dataset, _local_root(local_dir, tiny_synth, koide_folder))
    remote = open_archive(dataset, f"s3://{bucket}/{prefix}/")
    assert remote.root == f"s3://{bucket}/{prefix}"
    assert remote.sequences() == local.sequences()
    sequence = local.sequences()[0]
    local_index, remote_index = local.index(sequence), remote.index(sequence)
    np.testing.assert_array_equal(remote_index.frames, local_index.frames)
    if local_index.T_world_sensor is not None:
        np.testing.assert_allclose(remote_index.T_world_sensor, local_index.T_world_sensor)

    listings: list[Any] = []
    real_list_dir = objstore.list_dir
    monkeypatch.setattr(objstore, "list_dir", lambda uri: listings.append(uri) or real_list_dir(uri))
    for frame in remote_index.frames[:3]:
        a, b = local.load(sequence, int(frame)), remote.load(sequence, int(frame))
        assert b.content_hash == a.content_hash  # the trainer's consistency check holds for scans in buckets
        np.testing.assert_array_equal(b.points, a.points)
        assert b.path.startswith(f"s3://{bucket}/{prefix}/")
    assert listings == []  # scans are read by key: the indices were built once, no listing per scan


def test_bad_bucket_input_is_an_archive_error_naming_the_uri(bucket: str, tiny_synth: Path) -> None:
    with pytest.raises(ArchiveError, match=r"s3://no-such-bucket-x/kitti/sequences: .*bucket does not exist"):
        open_archive("kitti", "s3://no-such-bucket-x/kitti")
    with pytest.raises(ArchiveError, match=rf"s3://{bucket}/nothing/sequences: no such folder"):
        open_archive("kitti", f"s3://{bucket}/nothing")
    # a truncated object and a key that is not a scan, in a copy of the archive
    copy = s3_server.upload_tree(tiny_synth / "kitti", bucket, "broken/kitti")
    velodyne = objstore.join(copy, "sequences", "08", "velodyne")
    objstore.write_bytes(
        objstore.join(velodyne, "000001.bin"), objstore.read_bytes(objstore.join(velodyne, "000001.bin"))[:-6]
    )
    archive = open_archive("kitti", copy)
    with pytest.raises(ArchiveError, match=rf"{velodyne}/000001.bin: size .* not a multiple of 16"):
        archive.load("08", 1)
    objstore.write_bytes(objstore.join(velodyne, "notes.bin"), b"not a scan")
    with pytest.raises(ArchiveError, match=rf"{velodyne}/notes.bin: KITTI scans are named by six-digit frame"):
        open_archive("kitti", copy).index("08")
    with pytest.raises(ArchiveError, match="unsupported URI scheme"):
        open_archive("kitti", "ftp://host/kitti")
