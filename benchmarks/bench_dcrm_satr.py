"""Timings of DCRM and SATR on a synthetic KITTI-like pair at about 20k voxels per scan, CPU.

Input: frames 0 and 3 of a synthetic HDL-64E sequence (``runs/synth/kitti`` when it exists, else 6 frames
generated with ``pipeline.synth`` into a temporary folder), voxelised at ``--voxel`` (0.2 m gives about 20k voxels
per synthetic scan; the real KITTI scan has 28.7k at 0.3 m). Semantics: the oracle segmenter at the paper's
d_sem = 512. Teacher features: a stand-in with the true match inside the top-5 at a random place (clusters of 5
target voxels of similar saliency share a code; each source voxel carries its true match's code plus noise), so
that DCRM and SATR do their real work. DCRM parts are the median of ``--repeats`` runs after a warm-up; SATR runs
once with the default config. Peak memory is the process's peak resident set size.

    .venv/bin/python benchmarks/bench_dcrm_satr.py [--threads 2] [--repeats 3] [--voxel 0.2]
"""

from __future__ import annotations

import argparse
import resource
import statistics
import tempfile
import time
from pathlib import Path

import numpy as np
import torch
import torch.nn.functional as F
from bench_sparse_conv import median_seconds  # benchmarks/ is on sys.path when a script runs from there
from results import ResultFile, add_json_argument
from scipy.spatial import cKDTree

from pipeline.archives import open_archive
from pipeline.geometry import relative_pose, transform_points
from pipeline.labeler.dcrm import (
    DcrmConfig,
    average_rank_gt,
    candidate_scores,
    candidate_sets,
    cloud_cues,
    geometric_saliency,
    inlier_ratio,
    pair_cues,
)
from pipeline.labeler.inputs import CloudInput, PairInput
from pipeline.labeler.knn import feature_topk
from pipeline.labeler.satr import SatrConfig, build_module, num_parameters, refine_batch
from pipeline.segmentation.oracle import OracleSegmenter
from pipeline.sparse import voxelize
from schemas.scan import Scan

ARCHIVE = Path(__file__).resolve().parents[1] / "runs" / "synth" / "kitti"
D_SEM = 512


def kitti_pair(root: Path | None) -> tuple[Scan, Scan, np.ndarray]:
    """Frames 0 and 3 of the first sequence and T_target_source."""
    if root is None:
        from pipeline.synth.archive import SynthConfig, SynthSequence, synthesize

        out = Path(tempfile.mkdtemp(prefix="bench_dcrm_"))
        synthesize(
            out, SynthConfig(seed=7, layouts=("kitti",), sequences=(SynthSequence(name="08", split="test", frames=6),))
        )
        root = out / "kitti"
    archive = open_archive("kitti", root)
    sequence = archive.sequences()[0]
    source, target = archive.load(sequence, 0), archive.load(sequence, 3)
    assert source.T_world_sensor is not None and target.T_world_sensor is not None
    return source, target, relative_pose(target.T_world_sensor, source.T_world_sensor)


def make_cloud(scan: Scan, voxel_m: float, segmenter: OracleSegmenter) -> CloudInput:
    voxels = voxelize(scan.points, voxel_m)
    voxel_to_point = voxels.voxel_to_point.numpy()
    semantics = segmenter(scan)
    return CloudInput(
        points=scan.points,
        voxel_coords=voxels.coords,
        voxel_to_point=voxel_to_point,
        positions=torch.from_numpy(scan.points[voxel_to_point].astype(np.float32)),
        features=torch.zeros(len(voxel_to_point), 32),
        sem_embeddings=torch.from_numpy(semantics.embeddings[voxel_to_point]),
        sem_probabilities=torch.from_numpy(semantics.probabilities()[voxel_to_point]),
    )


def stand_in_features(pair: PairInput, T_target_source: np.ndarray, voxel_m: float, seed: int = 0) -> PairInput:
    """Teacher-like features with the true match in the top-5 at a random place (see the module docstring)."""
    rng = np.random.default_rng(seed)
    rho = geometric_saliency(pair.target.positions, 48).numpy()
    order = np.lexsort((rng.random(len(rho)), rho))
    cluster = np.empty(len(rho), dtype=np.int64)
    cluster[order] = np.arange(len(rho)) // 5
    codes = rng.standard_normal((cluster.max() + 1, 32))
    codes /= np.linalg.norm(codes, axis=1, keepdims=True)
    moved = transform_points(T_target_source, pair.source.positions.numpy().astype(np.float64))
    distance, match = cKDTree(pair.target.positions.numpy()).query(moved)
    features_tgt = codes[cluster] + 0.05 * rng.standard_normal((len(rho), 32))
    features_src = np.where(
        (distance <= voxel_m)[:, None],
        codes[cluster[match]] + 0.05 * rng.standard_normal((len(match), 32)),
        rng.standard_normal((len(match), 32)),
    )

    def unit(x: np.ndarray) -> torch.Tensor:
        return F.normalize(torch.from_numpy(x).float(), dim=1)

    return PairInput(
        CloudInput(**{**pair.source.__dict__, "features": unit(features_src)}),
        CloudInput(**{**pair.target.__dict__, "features": unit(features_tgt)}),
    )


def peak_rss_mb() -> float:
    return resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--threads", type=int, default=2)
    parser.add_argument("--repeats", type=int, default=3)
    parser.add_argument("--voxel", type=float, default=0.2, help="voxel size in metres")
    add_json_argument(parser, "bench_dcrm_satr")
    args = parser.parse_args()
    result_file = ResultFile.start("bench_dcrm_satr", vars(args))
    torch.set_num_threads(args.threads)

    source, target, T_target_source = kitti_pair(ARCHIVE if ARCHIVE.is_dir() else None)
    oracle = OracleSegmenter(embedding_dim=D_SEM)
    pair = PairInput(make_cloud(source, args.voxel, oracle), make_cloud(target, args.voxel, oracle))
    pair = stand_in_features(pair, T_target_source, args.voxel)
    config = DcrmConfig()
    print(
        f"pair: {pair.source.num_voxels} + {pair.target.num_voxels} voxels at {args.voxel} m, d_geo 32, "
        f"d_sem {D_SEM}, K {config.k_candidates}, k {config.saliency_neighbours}, {args.threads} threads"
    )
    rss_start = peak_rss_mb()

    # DCRM stages
    rows: list[tuple[str, float]] = []
    rows.append(
        ("saliency, one cloud", median_seconds(lambda: geometric_saliency(pair.source.positions, 48), args.repeats))
    )
    rows.append(("cues, both clouds", median_seconds(lambda: pair_cues(pair, config), args.repeats)))
    cues = pair_cues(pair, config)
    src, tgt = pair.source.features, pair.target.features

    def candidates() -> None:
        feature_topk(src, tgt, 5)
        feature_topk(tgt, src, 5)

    rows.append(("candidates (top-5, both directions)", median_seconds(candidates, args.repeats)))
    _, forward_candidates = feature_topk(src, tgt, 5)
    _, backward_candidates = feature_topk(tgt, src, 5)

    def scoring() -> None:
        candidate_scores(cues.source, cues.target, forward_candidates)
        candidate_scores(cues.target, cues.source, backward_candidates)

    rows.append(("scoring c of all candidates, both directions", median_seconds(scoring, args.repeats)))
    rows.append(
        ("DCRM pass (cues cached)", median_seconds(lambda: candidate_sets(src, tgt, cues, config), args.repeats))
    )

    def full_dcrm() -> None:
        candidate_sets(src, tgt, pair_cues(pair, config), config)

    rows.append(("DCRM total (cues + pass)", median_seconds(full_dcrm, args.repeats)))
    assert cloud_cues(pair.source, config).saliency is not None

    # SATR, once, default config
    satr = SatrConfig()
    start = time.perf_counter()
    result = refine_batch([pair], satr, config, torch.Generator().manual_seed(0), cues=[cues])
    satr_total = time.perf_counter() - start
    m_steps = [s for name, s in result.timings if name == "satr_m_step"]
    e_steps = [s for name, s in result.timings if name == "satr_e_step"]
    rows.append((f"SATR M-step ({satr.steps_per_iteration} SGD steps), mean", statistics.mean(m_steps)))
    rows.append(("SATR E-step (DCRM on refined), mean", statistics.mean(e_steps)))
    rows.append(("SATR per EM iteration (M + E)", (sum(m_steps) + sum(e_steps[1:])) / max(result.iterations, 1)))
    rows.append((f"SATR total ({result.iterations} iterations, converged {result.converged})", satr_total))

    width = max(len(name) for name, _ in rows)
    print(f"\n| {'stage':<{width}} | seconds |\n|{'-' * (width + 2)}|---------|")
    for name, seconds in rows:
        print(f"| {name:<{width}} | {seconds:7.3f} |")
    print(f"\npeak RSS: {peak_rss_mb():.0f} MB (at start of the timings: {rss_start:.0f} MB)")
    module = build_module(32, D_SEM, satr, torch.Generator().manual_seed(0))
    print(
        f"SATR parameters at d_geo 32, d_sem {D_SEM}: {num_parameters(module):,} ({num_parameters(module) / 1e6:.3f} M)"
    )

    # what the stand-in teacher gives, before and after SATR (monitoring with the ground truth)
    (after,) = result.pairs
    before = candidate_sets(src, tgt, cues, config)
    positions = (pair.source.positions, pair.target.positions)
    print(
        f"AR {after.ar_before:.3f} -> {after.ar_after:.3f}; AR_gt "
        f"{average_rank_gt(before.forward, *positions, T_target_source, args.voxel):.3f} -> "
        f"{average_rank_gt(after.dcrm.forward, *positions, T_target_source, args.voxel):.3f}; inlier ratio "
        f"{inlier_ratio(before.forward, *positions, T_target_source, args.voxel):.3f} -> "
        f"{inlier_ratio(after.dcrm.forward, *positions, T_target_source, args.voxel):.3f}; AR history "
        f"{[round(v, 3) for v in result.ar_history]}"
    )
    stages = [{"stage": name, "seconds": round(seconds, 3)} for name, seconds in rows]
    voxels = [{"source voxels": pair.source.num_voxels, "target voxels": pair.target.num_voxels,
               "peak RSS MB": round(peak_rss_mb()), "SATR parameters": num_parameters(module)}]  # fmt: skip
    result_file.write({"stages": stages, "pair": voxels}, args.json)


if __name__ == "__main__":
    main()
