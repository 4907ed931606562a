"""The scan cache at KITTI size: bytes per scan, what float16 storage does to s_sem, read vs recompute time.

Scans: the real SemanticKITTI scan (``tests/data/semantickitti_scan``, 123k points) and one synthetic HDL-64E
scan, both voxelised at the labeler's 0.3 m. F_sem: the built-in UNet, from ``--segmenter-checkpoint`` or a
seeded random init (32-d embeddings, 10 classes; its outputs are not trained, but their storage error is what is
measured here). Errors: the embedding cosine and s_sem (eq. sem_score) of every DCRM candidate pair (the feature
top-5 of the small random teacher) between the real scan and a moved copy of it (yaw 10 deg, 2 m), float16
entries against float32 ones; and the CAESAR labels of that pair from each cache (their tIR under the known
motion, and how many labels the two share).
Times: a cache hit (read, verify, voxel-map check) against the recompute (segmenter + saliency), median of
``--repeats`` runs after a warm-up, on ``--threads`` threads.

    .venv/bin/python benchmarks/bench_scan_cache.py [--threads 2] [--repeats 5] [--segmenter-checkpoint CKPT]
"""

from __future__ import annotations

import argparse
import sys
import tempfile
from pathlib import Path

import numpy as np
import torch
import torch.nn.functional as F
from bench_sparse_conv import median_seconds  # benchmarks/ is on sys.path when a script runs from there
from results import ResultFile, add_json_argument

from pipeline.archives.formats import content_hash
from pipeline.geometry import transform_points
from pipeline.labeler.base import make_labeler
from pipeline.labeler.dcrm import geometric_saliency, semantic_score
from pipeline.labeler.inputs import prepare_cloud
from pipeline.labeler.knn import feature_topk
from pipeline.labeler.runner import PairLabelingRunner, build_teacher
from pipeline.scan_cache import ScanCache, segmenter_hash
from pipeline.segmentation.base import make_segmenter
from pipeline.segmentation.unet import SegUNet, UNetConfig, save_unet_checkpoint
from schemas.labels import PairLabels
from schemas.scan import Scan, ScanPair

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))  # the repository root, for the real samples
from tests.samples import SAMPLES

REAL_SCAN = SAMPLES / "semantickitti_scan" / "000000.bin"
VOXEL_M = 0.3
K_CANDIDATES = 5
INLIER_M = 0.6


def scan_of(points: np.ndarray, intensity: np.ndarray, scan_id: str) -> Scan:
    """A Scan whose content hash is that of its KITTI .bin bytes."""
    raw = np.concatenate([points, intensity[:, None]], axis=1).astype(np.float32)
    sequence, frame = scan_id.split("/")
    return Scan(scan_id, sequence, int(frame), points, intensity, None, content_hash(raw.tobytes()))


def real_scan() -> Scan:
    raw = np.fromfile(REAL_SCAN, dtype=np.float32).reshape(-1, 4)
    return scan_of(np.ascontiguousarray(raw[:, :3]), np.ascontiguousarray(raw[:, 3]), "real/000000")


def moved(scan: Scan, T_moved_scan: np.ndarray) -> Scan:
    points = transform_points(T_moved_scan, scan.points.astype(np.float64)).astype(np.float32)
    return scan_of(points, scan.intensity, "real/000001")


def synthetic_scan(tmp: Path) -> Scan:
    from pipeline.archives import open_archive
    from pipeline.synth.archive import SynthConfig, SynthSequence, synthesize

    sequence = SynthSequence(name="00", split="train", frames=2)
    synthesize(tmp, SynthConfig(seed=3, layouts=("kitti",), sequences=(sequence,)))
    return open_archive("kitti", tmp / "kitti").load("00", 0)


def yaw_pose(degrees: float, shift_m: float) -> np.ndarray:
    c, s = np.cos(np.radians(degrees)), np.sin(np.radians(degrees))
    T = np.eye(4)
    T[:2, :2] = [[c, -s], [s, c]]
    T[0, 3] = shift_m
    return T


class PairArchive:
    """The real scan and its moved copy as a two-frame archive (what PairLabelingRunner reads)."""

    def __init__(self, scans: dict[int, Scan]) -> None:
        self.scans = scans

    def load(self, sequence: str, frame: int) -> Scan:
        return self.scans[frame]


def storage_errors(caches: dict[str, ScanCache], source: Scan, target: Scan) -> dict[str, float]:
    """Max / mean |error| of the cosine and of s_sem over the DCRM candidate pairs, float16 vs float32."""
    teacher = build_teacher(None, small=True)
    cues = {p: (c.cues(source), c.cues(target)) for p, c in caches.items()}
    src_cloud = prepare_cloud(source.points, teacher, None, cues=cues["float32"][0])
    tgt_cloud = prepare_cloud(target.points, teacher, None, cues=cues["float32"][1])
    _, candidates = feature_topk(src_cloud.features, tgt_cloud.features, K_CANDIDATES)
    rows = torch.arange(len(candidates)).repeat_interleave(K_CANDIDATES)
    columns = candidates.reshape(-1)
    cosine, s_sem = {}, {}
    for precision, (src, tgt) in cues.items():
        emb_p, emb_q = torch.from_numpy(src.sem_embeddings)[rows], torch.from_numpy(tgt.sem_embeddings)[columns]
        prob_p, prob_q = torch.from_numpy(src.sem_probabilities)[rows], torch.from_numpy(tgt.sem_probabilities)[columns]
        cosine[precision] = F.cosine_similarity(emb_p, emb_q, dim=1, eps=1e-8).double()
        s_sem[precision] = semantic_score(prob_p, prob_q, emb_p, emb_q).double()
    cos_err = (cosine["float16"] - cosine["float32"]).abs()
    sem_err = (s_sem["float16"] - s_sem["float32"]).abs()
    return {
        "pairs": float(len(rows)),
        "cos_max": float(cos_err.max()),
        "cos_mean": float(cos_err.mean()),
        "sem_max": float(sem_err.max()),
        "sem_mean": float(sem_err.mean()),
        "sem_mean_value": float(s_sem["float32"].mean()),
    }


def labels_of(cache: ScanCache, source: Scan, target: Scan) -> PairLabels:
    """The CAESAR labels of the pair with F_sem (and the saliency) from ``cache``."""
    teacher = build_teacher(None, small=True)
    runner = PairLabelingRunner(teacher, make_labeler("caesar"), cache.segmenter, cache=cache)
    [row] = runner.label(PairArchive({0: source, 1: target}), [ScanPair("real", 0, 1)])  # type: ignore[arg-type]
    return row.labels


def inlier_share(labels: PairLabels, source: Scan, target: Scan, T_target_source: np.ndarray) -> float:
    moved_src = transform_points(T_target_source, source.points[labels.source_index].astype(np.float64))
    return float((np.linalg.norm(moved_src - target.points[labels.target_index], axis=1) < INLIER_M).mean())


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--threads", type=int, default=2)
    parser.add_argument("--repeats", type=int, default=5)
    parser.add_argument("--segmenter-checkpoint", default=None, help="built-in UNet checkpoint (default: random init)")
    parser.add_argument("--no-labels", action="store_true", help="skip labeling the pair with each cache")
    add_json_argument(parser, "bench_scan_cache")
    args = parser.parse_args()
    result = ResultFile.start("bench_scan_cache", vars(args))
    torch.set_num_threads(args.threads)
    tmp = Path(tempfile.mkdtemp(prefix="bench_scan_cache_"))
    checkpoint = args.segmenter_checkpoint
    if checkpoint is None:
        torch.manual_seed(0)
        checkpoint = str(tmp / "unet-random.pt")
        save_unet_checkpoint(checkpoint, SegUNet(UNetConfig()).eval())
    segmenter = make_segmenter("unet", checkpoint)
    key = segmenter_hash("unet", checkpoint)
    caches = {p: ScanCache(tmp / "cache", segmenter, key, VOXEL_M, precision=p) for p in ("float16", "float32")}

    source = real_scan()
    T_target_source = yaw_pose(10.0, 2.0)
    target = moved(source, T_target_source)
    scans = {"SemanticKITTI 000000": source, "synthetic HDL-64E": synthetic_scan(tmp / "synth")}
    weights = "random init" if args.segmenter_checkpoint is None else checkpoint
    print(f"F_sem: unet ({weights}), d_sem {segmenter.embedding_dim}, C {segmenter.num_classes}; "
          f"voxel {VOXEL_M} m; {args.threads} threads")  # fmt: skip
    print(f"\n{'scan':<22} {'points':>8} {'voxels':>7} {'float16 MB':>11} {'float32 MB':>11} "
          f"{'hit ms':>8} {'recompute ms':>13} {'ratio':>6}")  # fmt: skip
    table = []
    for name, scan in scans.items():
        sizes = {}
        for precision, cache in caches.items():
            before = cache.counters.bytes_written
            cues = cache.cues(scan)
            sizes[precision] = cache.counters.bytes_written - before

        def read(scan: Scan = scan) -> None:
            caches["float16"].cues(scan)

        def recompute(scan: Scan = scan, rows: np.ndarray = cues.voxel_to_point) -> None:
            segmenter(scan)
            geometric_saliency(torch.from_numpy(scan.points[rows]), 48)

        hit = median_seconds(read, args.repeats)
        recomputed = median_seconds(recompute, max(2, args.repeats // 2))
        print(f"{name:<22} {scan.num_points:>8} {len(cues.voxel_to_point):>7} {sizes['float16'] / 1e6:>11.2f} "
              f"{sizes['float32'] / 1e6:>11.2f} {1e3 * hit:>8.1f} {1e3 * recomputed:>13.1f} "
              f"{recomputed / hit:>5.1f}x")  # fmt: skip
        table.append({"scan": name, "points": scan.num_points, "voxels": len(cues.voxel_to_point),
                      "float16 MB": round(sizes["float16"] / 1e6, 2), "float32 MB": round(sizes["float32"] / 1e6, 2),
                      "hit ms": round(1e3 * hit, 1), "recompute ms": round(1e3 * recomputed, 1),
                      "recompute / hit": round(recomputed / hit, 1)})  # fmt: skip

    errors = storage_errors(caches, source, target)
    print(f"\nfloat16 vs float32 over {errors['pairs']:.0f} DCRM candidate pairs (real scan -> moved copy): "
          f"cosine |err| max {errors['cos_max']:.2e} mean {errors['cos_mean']:.2e}; "
          f"s_sem |err| max {errors['sem_max']:.2e} mean {errors['sem_mean']:.2e} "
          f"(mean s_sem {errors['sem_mean_value']:.3f})")  # fmt: skip
    error_row = {"candidate pairs": int(errors["pairs"]), "mean s_sem": round(errors["sem_mean_value"], 3)}
    for key, label in (("cos_max", "cosine max"), ("cos_mean", "cosine mean"), ("sem_max", "s_sem max"),
                       ("sem_mean", "s_sem mean")):  # fmt: skip
        error_row[label] = float(f"{errors[key]:.2e}")
    figures: dict[str, object] = {"scans": table, "float16_errors": [error_row]}
    if not args.no_labels:
        labels = {p: labels_of(c, source, target) for p, c in caches.items()}
        pairs = {p: set(zip(x.source_index.tolist(), x.target_index.tolist(), strict=True)) for p, x in labels.items()}
        same = len(pairs["float16"] & pairs["float32"]) / max(len(pairs["float32"]), 1)
        tir = {p: 100 * inlier_share(x, source, target, T_target_source) for p, x in labels.items()}
        print(f"CAESAR labels of the pair (random teacher): tIR {tir['float16']:.2f} % (float16 cache) vs "
              f"{tir['float32']:.2f} % (float32); {100 * same:.1f} % of the float32 labels are float16 "
              "labels too")  # fmt: skip
        figures["labels"] = [{"tIR % float16": round(tir["float16"], 2), "tIR % float32": round(tir["float32"], 2),
                              "shared labels %": round(100 * same, 1)}]  # fmt: skip
    result.write(figures, args.json)


if __name__ == "__main__":
    main()
