"""The labeler registry: a plugin labeler installed through a real entry point (a distribution's metadata on
sys.path) is built by name, validated by its own config and labels a real scan pair through the runner; unknown
names and broken plugins are refused with the valid names or what was expected."""

from __future__ import annotations

import importlib
import sys
from importlib.metadata import EntryPoint
from pathlib import Path

import numpy as np
import pytest
import tomllib

from pipeline.archives import open_archive
from pipeline.labeler.base import (
    ENTRY_POINT_GROUP,
    LABELERS,
    LabelerOptionsError,
    labeler_config,
    labeler_names,
    make_labeler,
)
from pipeline.labeler.runner import PairLabelingRunner, build_teacher
from schemas.scan import ScanPair

PLUGIN = '''
from pydantic import BaseModel, ConfigDict, Field

from pipeline.labeler.base import labeler_factory
from pipeline.labeler.inputs import raw_index
from schemas.labels import PairLabels


class DiagonalConfig(BaseModel):
    model_config = ConfigDict(extra="forbid", frozen=True)
    count: int = Field(10, ge=1)


class DiagonalLabeler:
    """Labels voxel i of the source with voxel i of the target, for the first ``count`` rows."""

    needs_semantics = False

    def __init__(self, config):
        self.count = config.count

    def label_batch(self, batch):
        labels = []
        for pair in batch:
            rows = list(range(min(self.count, pair.source.num_voxels, pair.target.num_voxels)))
            labels.append(PairLabels(status="ok", source_index=raw_index(pair.source, rows),
                                     target_index=raw_index(pair.target, rows),
                                     weights=__import__("numpy").ones(len(rows), dtype="float32")))
        return labels


@labeler_factory(DiagonalConfig)
def make_diagonal(config):
    return DiagonalLabeler(config)


not_a_factory = object()
'''


@pytest.fixture
def plugin_installed(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    """The module ``diagonal_labeler`` and a distribution that declares its entry points, on sys.path."""
    (tmp_path / "diagonal_labeler.py").write_text(PLUGIN)
    dist_info = tmp_path / "diagonal_labeler-0.1.dist-info"
    dist_info.mkdir()
    (dist_info / "METADATA").write_text("Metadata-Version: 2.1\nName: diagonal-labeler\nVersion: 0.1\n")
    (dist_info / "entry_points.txt").write_text(
        "[caesar.labelers]\n"
        "diagonal = diagonal_labeler:make_diagonal\n"
        "broken = diagonal_labeler:not_a_factory\n"
        "missing = diagonal_labeler_gone:make\n"
    )
    monkeypatch.syspath_prepend(str(tmp_path))
    importlib.invalidate_caches()
    yield
    sys.modules.pop("diagonal_labeler", None)


def test_a_plugin_labeler_is_built_by_name_and_labels_a_pair(plugin_installed, small_archive) -> None:
    assert {"caesar", "eyoc", "nn", "diagonal"} <= set(labeler_names())
    assert labeler_config("diagonal", {"count": 7}).count == 7  # type: ignore[attr-defined]
    with pytest.raises(LabelerOptionsError, match="count"):
        labeler_config("diagonal", {"count": 0})
    archive = open_archive("kitti", small_archive)
    runner = PairLabelingRunner(build_teacher(None, small=True), make_labeler("diagonal", {"count": 25}))
    [row] = runner.label(archive, [ScanPair("08", 0, 1)])
    labels = row.labels
    assert labels.status == "ok" and labels.num_labels == 25
    # the first 25 voxels of each scan at the teacher's voxel size, as raw points: the plugin's rule
    from pipeline.sparse import voxelize

    for frame, index in ((0, labels.source_index), (1, labels.target_index)):
        voxels = voxelize(archive.load("08", frame).points, runner.teacher.config.voxel_size)
        np.testing.assert_array_equal(index, voxels.voxel_to_point.numpy()[:25])


def test_unknown_and_broken_plugins_are_refused_with_what_was_expected(plugin_installed) -> None:
    with pytest.raises(LabelerOptionsError, match=r"unknown labeler 'sc2'; valid: .*caesar.*diagonal.*eyoc.*nn"):
        make_labeler("sc2")
    with pytest.raises(LabelerOptionsError, match=r"'broken' .* is a object, expected a factory made with"):
        make_labeler("broken")
    with pytest.raises(LabelerOptionsError, match=r"'missing' .* failed to load: ModuleNotFoundError"):
        make_labeler("missing")


def test_the_project_declares_its_builtins_as_entry_points() -> None:
    pyproject = tomllib.loads((Path(__file__).resolve().parents[3] / "pyproject.toml").read_text())
    declared = pyproject["project"]["entry-points"][ENTRY_POINT_GROUP]
    assert set(declared) == {"caesar", "eyoc", "nn"}
    for name, value in declared.items():
        assert EntryPoint(name, value, ENTRY_POINT_GROUP).load() is LABELERS[name]
