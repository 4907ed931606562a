"""The caesar CLI through Typer's runner: real archives, real files, bad input answered with exit code 2."""

import csv
import json

import pytest
from typer.testing import CliRunner

from pipeline.archives import open_archive
from service.cli import app

runner = CliRunner()


def invoke(*args: str):
    return runner.invoke(app, [str(a) for a in args], catch_exceptions=False)


def test_pairs_writes_evaluation_pairs_with_ground_truth(synthetic_archive, tmp_path):
    out = tmp_path / "pairs.csv"
    result = invoke("pairs", "--dataset", "kitti", "--root", synthetic_archive / "kitti", "--out", out, "--overlap")
    assert result.exit_code == 0, result.output
    rows = list(csv.DictReader(out.open()))
    assert rows and {r["sequence"] for r in rows} == {"08"} and "(eyoc sampler)" in result.output
    # EYOC's pairs name the bin they were drawn for; their distance is not checked against it
    assert all(len(r["T_target_source"].split()) == 16 and float(r["distance_m"]) < 50 for r in rows)
    assert {r["sampled_bin"] for r in rows} <= {"[5,10)", "[10,20)", "[20,30)", "[30,40)", "[40,50)"}
    overlaps = [float(r["overlap"]) for r in rows]
    assert all(0 <= o <= 1 for o in overlaps) and overlaps[0] > overlaps[-1]  # the nearest bin overlaps most
    dense = tmp_path / "dense.csv"
    assert invoke("pairs", "--root", synthetic_archive / "kitti", "--out", dense, "--sampler", "dense").exit_code == 0
    dense_rows = list(csv.DictReader(dense.open()))
    assert len(dense_rows) > len(rows) and all(5 <= float(r["distance_m"]) < 50 for r in dense_rows)
    assert all(r["sampled_bin"] == "" for r in dense_rows)


def test_eval_names_its_protocol(synthetic_archive, tmp_path):
    out = tmp_path / "report.json"
    args = ("--root", synthetic_archive / "kitti", "--out", out, "--max-pairs-per-bin", 1, "--max-iterations", 20000)
    result = invoke("eval", *args)
    assert result.exit_code == 0, result.output
    assert "EYOC's test pairs, RANSAC 20,000 iterations (every iteration)" in result.output
    assert "EYOC's mean RRE" in result.output
    report = json.loads(out.read_text())
    assert report["config"]["sampler"] == "eyoc" and report["config"]["ransac"]["confidence"] == 1.0
    result = invoke("eval", *args, "--sampler", "dense", "--confidence", 0.99)
    assert "dense sampler's pairs, RANSAC 20,000 iterations (early stop at confidence 0.99)" in result.output


def test_training_pairs(synthetic_archive, tmp_path):
    out = tmp_path / "train.csv"
    args = ("pairs", "--root", synthetic_archive / "kitti", "--out", out, "--protocol", "train", "--i-max", "5")
    assert invoke(*args, "--sequences", "08").exit_code == 0
    rows = list(csv.DictReader(out.open()))
    assert rows and all(1 <= int(r["target"]) - int(r["source"]) <= 5 for r in rows)


def test_eval_on_the_real_pair_writes_the_report(koide_folder, tmp_path):
    pairs = tmp_path / "pairs.csv"
    pairs.write_text("sequence,source,target\nkoide,0,1\n")
    out = tmp_path / "report.json"
    args = ("--dataset", "folder", "--root", koide_folder, "--pairs", pairs, "--max-iterations", 400_000)
    result = invoke("eval", *args, "--out", out)
    assert result.exit_code == 0, result.output
    report = json.loads(out.read_text())
    (row,) = report["pairs"]
    assert row["success"] is True and row["rre_deg"] < 2.5 and row["bin"] is None
    # the 0.5 m pair lies in no distance bin: counted apart, not in RR or the means
    assert report["summary"]["n_outside_bins"] == 1 and report["summary"]["rr"] is None
    assert "1 pair(s) outside every bin" in result.output and "listed pairs" in result.output


def test_synth_writes_a_readable_archive(tmp_path):
    result = invoke("synth", "--out", tmp_path, "--sequences", "06:val:4", "--layouts", "kitti")
    assert result.exit_code == 0, result.output
    assert "scans/s" in result.output
    assert open_archive("kitti", tmp_path / "kitti").sequences("val") == ["06"]


@pytest.mark.parametrize(
    "args, message",
    [
        (("eval", "--dataset", "folder", "--features", "sift"), "--features"),
        (("eval", "--dataset", "folder", "--estimator", "icp"), "--estimator"),
        (("eval", "--dataset", "folder", "--voxel", "0"), "--voxel"),
        (("synth", "--sequences", "08-test-5"), "NAME:SPLIT:FRAMES"),
        (("pairs", "--dataset", "lidarnet"), "--dataset"),
        (("pairs", "--dataset", "folder", "--pose-source", "kitti"), "--pose-source"),
        (("eval", "--dataset", "folder", "--sampler", "random"), "--sampler"),
        (("eval", "--dataset", "folder", "--confidence", "1.5"), "--confidence"),
    ],
)
def test_bad_options_name_the_field(koide_folder, args, message):
    result = runner.invoke(app, [*args, "--root", str(koide_folder)] if args[0] != "synth" else list(args))
    assert result.exit_code == 2
    assert message in result.output


def test_a_bad_pair_list_names_the_column(koide_folder, tmp_path):
    pairs = tmp_path / "pairs.csv"
    pairs.write_text("sequence,src,target\nkoide,0,1\n")
    result = runner.invoke(app, ["eval", "--dataset", "folder", "--root", str(koide_folder), "--pairs", str(pairs)])
    assert result.exit_code == 2 and "source" in result.output


def test_a_folder_archive_has_no_splits(koide_folder, tmp_path):
    # no --pairs: the folder's one sequence; the 0.5 m pair is in no distance bin: bad input saying what was searched
    result = runner.invoke(app, ["eval", "--dataset", "folder", "--root", str(koide_folder)])
    assert result.exit_code == 2 and "no eval pairs (distance bins 5-50 m)" in result.output
    assert "koide (2 frames)" in result.output and "--pairs" in result.output
    assert not (tmp_path / "r.json").exists()
    result = runner.invoke(app, ["eval", "--dataset", "folder", "--root", str(koide_folder), "--split", "test"])
    assert result.exit_code == 2 and "no splits" in result.output


@pytest.mark.slow
def test_demo_runs_end_to_end_on_reduced_settings(tmp_path):
    """The README's main command on a tiny archive: service, loop, evaluation, plots, all real."""
    result = invoke(
        "demo", "--out", tmp_path, "--train-frames", 40, "--val-frames", 30, "--test-frames", 60, "--seg-scans", 2,
        "--epochs", 1, "--pairs-per-epoch", 2, "--eval-pairs-per-bin", 1, "--max-iterations", 5000,
    )  # fmt: skip
    assert result.exit_code == 0, result.output
    assert result.output.count("mRR") == 3  # the student, the random init and FPFH
    lines = result.output.splitlines()
    assert [line.split("] ")[1].split(":")[0] for line in lines if "] stage " in line] == [
        f"stage {n}/5" for n in range(1, 6)
    ]  # each stage said with the time elapsed
    epoch = next(line for line in lines if "] epoch 0:" in line)  # with the elapsed time too
    assert "L_SPD" in epoch and "nan" not in epoch, epoch  # a value, or n/a where it does not apply
    run = tmp_path / "run"
    assert "val rho_5 %" in result.output  # the loop's trend table before the test split's
    plots = ("rr_per_bin.png", "average_rank.png", "label_inlier_ratio.png", "validation_recall.png")
    for name in (*plots, "epochs.csv", "report_student.json"):
        assert (run / name).is_file(), name
    report = json.loads((run / "report_FPFH.json").read_text())
    assert report["summary"]["n_pairs"] >= 1 and report["summary"]["n_errors"] == 0
    from workers.store import open_store

    assert open_store(str(run / "store")).epochs() == [0]
    from pipeline.scan_cache import cache_stats

    [cache_key] = cache_stats(run / "cache")  # the labeling job filled the scan cache the student shares
    assert cache_key.entries >= 2 and cache_key.segmenter == "unet"


def test_label_pair_prints_the_stage_table_and_the_label_quality(synthetic_archive):
    result = invoke(
        "label-pair", "08/000000", "08/000004", "--root", synthetic_archive / "kitti", "--segmenter", "oracle",
        "--small", "--option", "satr.max_iterations=1", "--option", "satr.steps_per_iteration=2",
    )  # fmt: skip
    assert result.exit_code == 0, result.output
    for expected in ("dcrm", "satr", "rls", "tIR", "AR_gt", "RRE", "confidence 0.", "(fit 0.", "margin"):
        assert expected in result.output, expected


def test_label_pair_says_what_does_not_apply_to_a_labeler():
    import numpy as np

    from schemas.labels import PairLabels
    from service.cli_label_pair import quality_line

    pairs = np.arange(3, dtype=np.int32)
    nn = PairLabels(status="ok", source_index=pairs, target_index=pairs, weights=np.ones(3, np.float32))
    line = quality_line(nn, "nn")
    assert "AR does not apply" in line and "pose score does not apply" in line and "nan" not in line
    caesar = PairLabels(
        status="ok", source_index=pairs, target_index=pairs, weights=np.ones(3, np.float32), T_target_source=np.eye(4),
        pose_score=0.5, ar_before=2.9, ar_after=2.4, satr_iterations=3,
    )  # fmt: skip
    assert "AR 2.900 -> 2.400 after 3 SATR iterations" in quality_line(caesar, "caesar")


def every_command(group, path=()):
    """(command path, click command) of every command and group of the CLI."""
    for name, command in group.commands.items():
        yield (*path, name), command
        if hasattr(command, "commands"):
            yield from every_command(command, (*path, name))


def test_help_texts_print_literally():
    import typer

    synth = invoke("synth", "--help").output
    assert synth.count("00:train:300") == 2 and "seed of the synthetic world" in synth
    for path, _ in every_command(typer.main.get_command(app)):
        output = invoke(*path, "--help").output
        assert not [c for c in output if ord(c) >= 0x2190], (path, output)  # no emoji, arrows or symbols


def test_label_pair_refuses_a_bad_scan_id_and_option(synthetic_archive):
    result = runner.invoke(app, ["label-pair", "08-000000", "08/000004", "--root", str(synthetic_archive / "kitti")])
    assert result.exit_code == 2 and "SEQUENCE/FRAME" in result.output
    result = runner.invoke(
        app, ["label-pair", "08/000000", "08/000004", "--root", str(synthetic_archive / "kitti"), "--option", "k=1"]
    )
    assert result.exit_code == 2 and "invalid options" in result.output


def test_the_loop_names_its_failed_labels_for_exit_code_3():
    from dataclasses import replace

    from pipeline.student.loop import EpochRecord
    from service.cli_train import failed_rows_line

    nan = float("nan")
    ok = EpochRecord(0, 1, "t0", "copy", False, 8, 8, 0.9, nan, nan, 0.1, 0.0, 0.5, 0.6, 1.0, 2.0)
    assert failed_rows_line([ok, replace(ok, epoch=1)], "runs/s") is None
    line = failed_rows_line([ok, replace(ok, epoch=1, pairs_ok=6), replace(ok, epoch=2, pairs_ok=7)], "runs/s")
    assert line == (
        "3 of 24 labeled pairs failed (epoch 1: 2, epoch 2: 1); their reasons: caesar store stats runs/s --epoch 1"
    )
