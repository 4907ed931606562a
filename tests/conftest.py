"""Shared fixtures: where the real LiDAR samples are, and small helpers every test module uses."""

from __future__ import annotations

import os
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import pytest

from tests import s3_server
from tests.samples import SAMPLES, missing

s3_server.configure_environment()  # before any Ray starts: its workers inherit the test S3 endpoint


@pytest.fixture(scope="session")
def shared_data() -> Path:
    """The real LiDAR samples' root (tests/data, part of the clone); fails when any sample file is absent."""
    if absent := missing():
        pytest.fail(f"real LiDAR samples missing under {SAMPLES}: {', '.join(absent)}")
    return SAMPLES


@pytest.fixture(scope="session")
def synthetic_archive(tmp_path_factory: pytest.TempPathFactory) -> Path:
    """A small synthetic archive: test sequence 08 (70 frames, ~70 m) in both layouts, written once per run."""
    from pipeline.synth.archive import SynthConfig, SynthSequence, synthesize

    out = tmp_path_factory.mktemp("synth")
    synthesize(out, SynthConfig(seed=7, sequences=(SynthSequence(name="08", split="test", frames=70),)))
    return out


@pytest.fixture(scope="session")
def koide_folder(shared_data: Path, tmp_path_factory: pytest.TempPathFactory) -> Path:
    """The real HDL-32E pair as a folder archive: frame 0 = source, frame 1 = target, poses in the target frame."""
    import numpy as np

    folder = tmp_path_factory.mktemp("koide") / "koide"
    folder.mkdir()
    sample = shared_data / "hdl32e_pair_koide" / "small_gicp"
    (folder / "0_source.ply").symlink_to(sample / "source.ply")
    (folder / "1_target.ply").symlink_to(sample / "target.ply")
    T_target_source = np.loadtxt(sample / "T_target_source.txt")
    rows = [T_target_source[:3].ravel(), np.eye(4)[:3].ravel()]
    (folder / "poses.txt").write_text("".join(" ".join(f"{v:.9g}" for v in row) + "\n" for row in rows))
    return folder


@pytest.fixture(scope="session")
def koide_pair(shared_data: Path) -> tuple[Any, Any, Any]:
    """The real HDL-32E pair: source points (N, 3), target points (M, 3) and T_target_source (4, 4)."""
    import numpy as np

    from pipeline.archives.formats import read_ply

    folder = shared_data / "hdl32e_pair_koide" / "small_gicp"
    source, _ = read_ply(folder / "source.ply")
    target, _ = read_ply(folder / "target.ply")
    return source, target, np.loadtxt(folder / "T_target_source.txt")


@pytest.fixture(scope="session")
def ray_local() -> Iterator[None]:
    """One private 2-CPU Ray for the whole session (4-7 s to start); fault tests run their own in a subprocess."""
    import ray

    from workers.cluster import connect

    connect("local", num_cpus=2, object_store_memory=200 * 1024 * 1024)
    yield
    ray.shutdown()


@pytest.fixture(scope="module")
def one_torch_thread() -> Iterator[None]:
    """Run torch on one thread in a module: on a shared 2-core machine, two threads per process oversubscribe it."""
    import torch

    threads = torch.get_num_threads()
    torch.set_num_threads(1)
    yield
    torch.set_num_threads(threads)


@pytest.fixture(scope="session")
def s3_endpoint(tmp_path_factory: pytest.TempPathFactory) -> Iterator[str]:
    """moto's S3 server on 127.0.0.1 for the whole session (AWS_ENDPOINT_URL points at it); yields its URL."""
    port = int(os.environ[s3_server.PORT_ENV])
    process = s3_server.start_moto(port, tmp_path_factory.mktemp("moto") / "moto.log")
    yield os.environ["AWS_ENDPOINT_URL"]
    s3_server.stop(process)


@pytest.fixture
def s3_bucket(s3_endpoint: str) -> str:
    """A fresh, empty bucket on the test S3 server (its name)."""
    return s3_server.new_bucket()
