"""``caesar seg train`` and ``caesar seg eval`` end to end on tiny settings: real archives, real files."""

import csv
import json
import shutil

import pytest
import torch
import typer
from typer.testing import CliRunner

from service.cli_seg import seg_app

runner = CliRunner()
app = typer.Typer()
app.add_typer(seg_app, name="seg")
TINY = ("--voxel-size", "0.5", "--encoder-channels", "8,8,16,16", "--decoder-channels", "8,8,16")


def invoke(*args):
    return runner.invoke(app, ["seg", *(str(a) for a in args)], catch_exceptions=False)


def flat(output):
    """Typer's error box as one line of words."""
    return " ".join(output.replace("│", " ").split())


@pytest.fixture(autouse=True, scope="module")
def restore_torch_threads():
    """--threads sets torch's global thread count; put it back after this module."""
    threads = torch.get_num_threads()
    yield
    torch.set_num_threads(threads)


def train_args(archive, out, epochs):
    return ("train", "--archive", archive, "--out", out, "--sequences", "08", "--max-scans", "2", "--epochs", epochs)


@pytest.fixture(scope="module")
def tiny_checkpoint(synthetic_archive, tmp_path_factory):
    out = tmp_path_factory.mktemp("seg") / "seg.pt"
    result = invoke(*train_args(synthetic_archive / "kitti", out, 2), *TINY, "--threads", 1)
    assert result.exit_code == 0, result.output
    assert "epoch   1" in result.output and "epoch   2" in result.output
    return out


def test_train_logs_every_epoch_and_resumes(tiny_checkpoint, synthetic_archive, tmp_path):
    out = tmp_path / "seg.pt"
    shutil.copy(tiny_checkpoint, out)
    shutil.copy(tiny_checkpoint.with_suffix(".csv"), out.with_suffix(".csv"))
    result = invoke(*train_args(synthetic_archive / "kitti", out, 3), *TINY)
    assert result.exit_code == 0, result.output
    assert "epoch   3" in result.output and "epoch   2" not in result.output
    rows = list(csv.DictReader(out.with_suffix(".csv").open()))
    assert [r["epoch"] for r in rows] == ["1", "2", "3"] and all(float(r["loss"]) > 0 for r in rows)
    again = invoke(*train_args(synthetic_archive / "kitti", out, 3), *TINY)
    assert again.exit_code == 0 and "nothing to do" in again.output


def test_eval_on_synthetic_test_scans(tiny_checkpoint, synthetic_archive, tmp_path):
    out = tmp_path / "report.json"
    args = ("eval", "--checkpoint", tiny_checkpoint, "--root", synthetic_archive / "kitti", "--max-scans", "2")
    result = invoke(*args, "--out", out)
    assert result.exit_code == 0, result.output
    report = json.loads(out.read_text())
    assert report["num_scans"] == 2 and len(report["per_scan"]) == 2 and 0 <= report["miou"] <= 1
    assert "road" in report["classes"] and "mIoU" in result.output and "road" in result.output


def test_eval_on_the_real_scan(tiny_checkpoint, shared_data, tmp_path):
    scan = shared_data / "semantickitti_scan" / "000000.bin"
    labels = scan.with_suffix(".label")
    out = tmp_path / "real.json"
    result = invoke("eval", "--checkpoint", tiny_checkpoint, "--scan", scan, "--labels", labels, "--out", out)
    assert result.exit_code == 0, result.output
    report = json.loads(out.read_text())
    assert report["labelled_points"] == 123_389 - 4458 - 5 - 809 - 1652  # raw 0, 1, 52, 99 map to unlabeled
    assert set(report["classes"]) >= {"car", "road", "sidewalk", "vegetation", "terrain"}


def test_oracle_and_precomputed_predictions_score_one_on_the_real_scan(shared_data, tmp_path):
    scan = shared_data / "semantickitti_scan" / "000000.bin"
    labels = scan.with_suffix(".label")
    oracle = invoke("eval", "--segmenter", "oracle", "--scan", scan, "--labels", labels, "--out", tmp_path / "o.json")
    assert oracle.exit_code == 0, oracle.output
    assert json.loads((tmp_path / "o.json").read_text())["miou"] == 1.0
    predictions = tmp_path / "predictions"
    predictions.mkdir()
    shutil.copy(labels, predictions / "000000.label")
    args = ("--segmenter", "precomputed", "--checkpoint", predictions, "--option", "layout={stem}.label")
    result = invoke("eval", *args, "--scan", scan, "--labels", labels, "--out", tmp_path / "p.json")
    assert result.exit_code == 0, result.output
    assert json.loads((tmp_path / "p.json").read_text())["miou"] == 1.0


@pytest.mark.parametrize(
    "args, message",
    [
        (("eval", "--segmenter", "oracle"), "give either --root"),
        (("eval", "--segmenter", "sphereformer", "--root", "."), "valid: "),
        (("eval", "--segmenter", "oracle", "--option", "temperature", "--root", "."), "expected KEY=VALUE"),
        (("eval", "--segmenter", "oracle", "--option", "temperature=2", "--root", "."), "does not take the options"),
        (("train", "--archive", ".", "--out", "x.pt", "--encoder-channels", "a,b"), "comma-separated integers"),
        (("train", "--archive", ".", "--out", "x.pt", "--voxel-size", "-1"), "voxel_size"),
    ],
)
def test_bad_input_is_answered_with_exit_code_2(args, message):
    result = invoke(*args)
    assert result.exit_code == 2
    assert message in flat(result.output)


def test_a_scan_needs_its_labels(shared_data):
    scan = shared_data / "semantickitti_scan" / "000000.bin"
    result = invoke("eval", "--segmenter", "oracle", "--scan", scan)
    assert result.exit_code == 2 and "--scan needs --labels" in flat(result.output)
