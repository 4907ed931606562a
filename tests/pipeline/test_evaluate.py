"""The evaluator end to end: a synthetic archive, the real HDL-32E pair, and a corrupt scan."""

import json

import numpy as np
import pytest

from pipeline.archives import open_archive
from pipeline.evaluate import EvalConfig, format_recall_table, run_evaluation, write_report
from pipeline.metrics import DISTANCE_BINS
from pipeline.pairs import attach_ground_truth, pairs_of_archive, read_pairs_csv, with_ground_truth
from pipeline.registration import RansacConfig

QUICK = EvalConfig(ransac=RansacConfig(max_iterations=200_000), max_pairs_per_bin=2)  # all 200k iterations
PAIR = EvalConfig(sampler="list", ransac=RansacConfig(max_iterations=400_000))  # all iterations, fewer of them


@pytest.fixture(scope="module")
def synthetic_report(synthetic_archive):
    archive = open_archive("kitti", synthetic_archive / "kitti")
    pairs = pairs_of_archive(archive, ["08"], "eval", seed=0)
    return run_evaluation(archive, pairs, QUICK, progress=False)


def test_synthetic_report_is_consistent(synthetic_report, tmp_path):
    rows, summary = synthetic_report.pairs, synthetic_report.summary
    assert synthetic_report.n_errors == 0
    assert len(rows) == summary.n_pairs and 2 <= len(rows) <= 2 * len(DISTANCE_BINS)
    assert synthetic_report.config["sampler"] == "eyoc" and synthetic_report.config["ransac"]["confidence"] == 1.0
    # the summary agrees with the rows it was made from; EYOC's pairs count in the bin they were sampled for
    assert summary.rr == pytest.approx(np.mean([r.success for r in rows]))
    for b in summary.per_bin:
        in_bin = [r.success for r in rows if r.bin == b.label]
        assert b.n_pairs == len(in_bin) and (b.rr is None or b.rr == pytest.approx(np.mean(in_bin)))
    bounds = dict(zip(_bin_labels(), DISTANCE_BINS, strict=True))
    off = [r for r in rows if not bounds[r.bin][0] <= r.distance_m < bounds[r.bin][1]]
    assert summary.n_off_bin == len(off)
    # FPFH + RANSAC registers the first short pair of the synthetic street (the second one is a sharp turn)
    assert rows[0].bin == "[5,10)" and rows[0].success
    assert all(r.rre_deg < 5 and r.rte_m < 2 for r in rows if r.success)
    path = tmp_path / "report.json"
    write_report(synthetic_report, path)
    saved = json.loads(path.read_text())
    assert set(saved["summary"]) >= {"rr", "mrr", "per_bin", "n_errors"}
    assert set(saved["pairs"][0]) >= {
        "sequence",
        "source",
        "target",
        "distance_m",
        "rre_deg",
        "rte_m",
        "success",
        "seconds",
    }
    table = format_recall_table(synthetic_report.summary)
    assert "mRR" in table and "EYOC's mean RRE" in table and "over successful pairs" in table


def _bin_labels() -> list[str]:
    return [f"[{low:g},{high:g})" for low, high in DISTANCE_BINS]


def test_pairs_outside_every_bin_are_counted_apart(koide_folder):
    """A user's list: the 0.5 m pair lies in no bin, so RR, mRR and the means leave it out and say so."""
    archive = open_archive("folder", koide_folder)
    report = run_evaluation(archive, [with_ground_truth(archive.index("koide"), 0, 1)], PAIR, progress=False)
    (row,) = report.pairs
    assert row.success and row.bin is None
    summary = report.summary
    assert summary.n_pairs == 0 and summary.n_outside_bins == 1
    assert summary.rr is None and summary.mean_rre_deg is None and summary.eyoc_mean_rre_deg is None
    assert "1 pair(s) outside every bin, left out of RR, mRR and the means" in format_recall_table(summary)


def test_real_pair_registers(koide_folder):
    archive = open_archive("folder", koide_folder)
    report = run_evaluation(archive, [with_ground_truth(archive.index("koide"), 0, 1)], PAIR, progress=False)
    (row,) = report.pairs
    assert row.success and row.rre_deg < 2.5 and row.rte_m < 0.3, row
    assert row.distance_m == pytest.approx(0.50, abs=0.01)


def test_a_corrupt_scan_becomes_an_error_row(koide_folder, tmp_path):
    folder = tmp_path / "broken"
    folder.mkdir()
    for name in ("0_source.ply", "1_target.ply", "poses.txt"):
        (folder / name).symlink_to(koide_folder / name)
    (folder / "2_corrupt.ply").write_bytes(b"ply\nformat binary_little_endian 1.0\nelement vertex 10\n")
    (folder / "poses.txt").unlink()
    (folder / "poses.txt").write_text((koide_folder / "poses.txt").read_text() + "1 0 0 0 0 1 0 0 0 0 1 0\n")
    pairs_csv = tmp_path / "pairs.csv"
    pairs_csv.write_text("sequence,source,target\nbroken,0,1\nbroken,2,1\n")
    archive = open_archive("folder", folder)
    report = run_evaluation(archive, attach_ground_truth(archive, read_pairs_csv(pairs_csv)), PAIR, False)
    good, bad = report.pairs
    assert good.success and good.error is None
    assert bad.success is None and "2_corrupt.ply" in bad.error
    assert report.n_errors == 1 and report.summary.n_pairs + report.summary.n_outside_bins == 1
