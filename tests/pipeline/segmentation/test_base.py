"""The output contract, its checks, and the registry with real entry-point plugins."""

import sys
import textwrap
from importlib.metadata import EntryPoint
from pathlib import Path
from typing import Any

import numpy as np
import pytest

from pipeline.segmentation import SEGMENTERS, SegmenterError, SegmenterOutput, make_segmenter, segmenter_names
from pipeline.segmentation.base import ENTRY_POINT_GROUP
from tests.pipeline.segmentation.helpers import make_scan

PROJECT_ROOT = Path(__file__).resolve().parents[3]


def output(n=4, d=3, c=2, **changes):
    fields: dict[str, Any] = dict(
        embeddings=np.zeros((n, d), np.float32),
        logits=np.zeros((n, c), np.float32),
        class_names=("road", "car")[:c] + tuple(f"extra{k}" for k in range(c - 2)),
        to_semantickitti=np.array([9, 1, 0, 0, 0][:c]),
    )
    fields.update(changes)
    return SegmenterOutput(**fields)


def test_probabilities_and_ids_of_an_output():
    logits = np.array([[1000.0, 0.0], [0.0, 2.0]], np.float32)  # a huge logit must not overflow
    out = output(n=2, logits=logits)
    np.testing.assert_allclose(out.probabilities().sum(axis=1), 1.0)
    np.testing.assert_array_equal(out.semantickitti_ids(), [9, 1])
    assert out.probabilities().dtype == np.float32 and out.semantickitti_ids().dtype == np.uint8


@pytest.mark.parametrize(
    "changes, message",
    [
        ({"logits": np.zeros((4, 2), np.float64)}, "logits must be a 2-D float32"),
        ({"embeddings": np.zeros((3, 3), np.float32)}, "one row per point like logits"),
        ({"class_names": ("road",)}, "name the 2 logit columns"),
        ({"to_semantickitti": np.array([9])}, r"\(2,\) integers"),
        ({"to_semantickitti": np.array([9, 20])}, "training ids 0..19"),
        ({"embeddings": np.full((4, 3), np.nan, np.float32)}, "must be finite"),
    ],
)
def test_outputs_that_break_the_contract_say_what_was_expected(changes, message):
    with pytest.raises(SegmenterError, match=message):
        output(**changes)


def test_unknown_names_and_options_list_the_valid_ones():
    assert {"unet", "oracle", "precomputed"} <= set(SEGMENTERS)
    with pytest.raises(SegmenterError, match=r"unknown segmenter 'sphereformer'; valid: .*oracle, precomputed, unet"):
        make_segmenter("sphereformer")
    with pytest.raises(SegmenterError, match=r"does not take the options \['temperature'\]; valid: embedding_dim"):
        make_segmenter("oracle", temperature=2.0)


def test_the_project_registers_its_builtins_as_entry_points():
    tomllib = pytest.importorskip("tomllib")  # Python 3.11+
    pyproject = tomllib.loads((PROJECT_ROOT / "pyproject.toml").read_text())
    declared = pyproject["project"]["entry-points"][ENTRY_POINT_GROUP]
    assert "unet" in declared
    for name, value in declared.items():
        assert EntryPoint(name, value, ENTRY_POINT_GROUP).load() is SEGMENTERS[name]


PLUGIN = """
import numpy as np
from pipeline.segmentation import SegmenterOutput

class Constant:
    name = "constant"
    num_classes = 2
    embedding_dim = 3

    def __init__(self, rows_short):
        self.rows_short = rows_short

    def __call__(self, scan):
        n = scan.num_points - self.rows_short
        return SegmenterOutput(np.ones((n, 3), np.float32), np.tile(np.float32([0, 1]), (n, 1)),
                               ("road", "car"), np.array([9, 1]))

def load(checkpoint=None, device="cpu", rows_short=0):
    assert checkpoint == "weights.bin" and device == "cpu"
    return Constant(rows_short)
"""


@pytest.fixture
def plugin_on_path(tmp_path, monkeypatch):
    """A real installed distribution: a module and a dist-info with entry_points.txt on sys.path."""
    (tmp_path / "caesar_test_plugin.py").write_text(PLUGIN)
    dist_info = tmp_path / "caesar_test_plugin-0.1.dist-info"
    dist_info.mkdir()
    (dist_info / "METADATA").write_text("Metadata-Version: 2.1\nName: caesar-test-plugin\nVersion: 0.1\n")
    entry_points = f"[{ENTRY_POINT_GROUP}]\nconstant = caesar_test_plugin:load\nbroken = caesar_no_such_module:load\n"
    (dist_info / "entry_points.txt").write_text(textwrap.dedent(entry_points))
    monkeypatch.syspath_prepend(str(tmp_path))
    yield
    sys.modules.pop("caesar_test_plugin", None)


def test_an_entry_point_plugin_is_discovered_and_checked(plugin_on_path):
    assert {"constant", "broken", "unet"} <= set(segmenter_names())
    scan = make_scan(np.array([1, 9, 9]))
    segmenter = make_segmenter("constant", checkpoint="weights.bin")
    np.testing.assert_array_equal(segmenter(scan).semantickitti_ids(), [1, 1, 1])
    short = make_segmenter("constant", checkpoint="weights.bin", rows_short=1)
    with pytest.raises(SegmenterError, match=r"2 output rows, expected one per point \(3\)"):
        short(scan)
    with pytest.raises(SegmenterError, match=r"'broken' .* failed to load: ModuleNotFoundError"):
        make_segmenter("broken")
    with pytest.raises(SegmenterError, match=r"valid: .*constant"):
        make_segmenter("nothing")
