"""Labeling scan pairs of an archive: read, describe with the teacher, segment, label; one result per pair.

This is what a worker calls. A pair whose scans cannot be read or described becomes a failed PairLabels with
the reason, so one corrupt scan never stops a shard. Every labeled pair gets its confidence
(``pipeline.labeler.confidence``) from its labels and the scans' raw points.
"""

from __future__ import annotations

import time
from collections.abc import Sequence
from dataclasses import dataclass, replace

import numpy as np
import torch

from pipeline.archives.base import Archive, ArchiveError
from pipeline.fcgf import SMALL_FCGF, FCGFConfig, ResUNetBN2C, load_checkpoint
from pipeline.labeler.base import Labeler
from pipeline.labeler.confidence import with_confidence
from pipeline.labeler.inputs import CloudInput, PairInput, VoxelCues, prepare_cloud
from pipeline.scan_cache import ScanCache
from pipeline.segmentation.base import Segmenter, SegmenterError, SegmenterOutput
from pipeline.sparse import voxelize
from schemas.labels import PairLabels
from schemas.scan import Scan, ScanPair


@dataclass(frozen=True)
class LabeledPair:
    """A pair, its two scans' content hashes, and its labels."""

    pair: ScanPair
    source_hash: str
    target_hash: str
    labels: PairLabels


def build_teacher(
    checkpoint: str | None, random_seed: int = 0, small: bool = False, device: str = "cpu"
) -> ResUNetBN2C:
    """The teacher in eval mode: a checkpoint, or a seeded random init (the loop's epoch-0 teacher)."""
    if checkpoint is not None:
        model, _ = load_checkpoint(checkpoint, device)
        return model
    torch.manual_seed(random_seed)
    return ResUNetBN2C(SMALL_FCGF if small else FCGFConfig()).to(device).eval()


class PairLabelingRunner:
    """Owns a teacher, an optional segmenter and a labeler; ``label(archive, pairs)`` labels a shard.

    With a scan cache (``cache``, whose segmenter is F_sem), a labeler that needs semantics reads each scan's
    F_sem and saliency from it instead of running the segmenter; the "segment" stage then times the cache.
    """

    def __init__(
        self,
        teacher: ResUNetBN2C,
        labeler: Labeler,
        segmenter: Segmenter | None = None,
        device: str = "cpu",
        cache: ScanCache | None = None,
    ) -> None:
        if labeler.needs_semantics and segmenter is None and cache is None:
            raise ValueError("this labeler needs a segmenter (F_sem), none was given")
        if cache is not None and cache.voxel_size != teacher.config.voxel_size:
            raise ValueError(
                f"the scan cache holds voxels of {cache.voxel_size} m, the teacher uses {teacher.config.voxel_size} m"
            )
        self.teacher, self.labeler, self.segmenter, self.device = teacher, labeler, segmenter, device
        self.cache = cache

    def label(self, archive: Archive, pairs: Sequence[ScanPair]) -> list[LabeledPair]:
        """Label ``pairs`` as one batch (SATR adapts per batch); the result is in the order of ``pairs``."""
        prepared: list[tuple[int, PairInput, tuple[tuple[str, float], ...]]] = []
        results: list[LabeledPair | None] = [None] * len(pairs)
        hashes: list[tuple[str, str]] = [("", "")] * len(pairs)
        points: dict[int, tuple[np.ndarray, np.ndarray]] = {}  # raw points of the described pairs (confidence)
        for i, pair in enumerate(pairs):
            try:
                source, target = archive.load(pair.sequence, pair.source), archive.load(pair.sequence, pair.target)
            except (ArchiveError, OSError, KeyError, ValueError) as error:
                results[i] = LabeledPair(pair, "", "", PairLabels.failed(f"unreadable scan: {error}"))
                continue
            hashes[i] = (source.content_hash, target.content_hash)
            try:
                inputs, timings = self._prepare(source, target)
            except (SegmenterError, ValueError, RuntimeError) as error:
                results[i] = LabeledPair(pair, *hashes[i], PairLabels.failed(f"cannot describe the scans: {error}"))
                continue
            prepared.append((i, inputs, timings))
            points[i] = (source.points, target.points)
        labels = self.labeler.label_batch([inputs for _, inputs, _ in prepared]) if prepared else []
        for (i, _, timings), pair_labels in zip(prepared, labels, strict=True):
            pair_labels = with_confidence(pair_labels, *points[i])
            pair_labels = replace(pair_labels, timings=timings + pair_labels.timings)
            results[i] = LabeledPair(pairs[i], *hashes[i], pair_labels)
        return [r for r in results if r is not None]

    def _prepare(self, source: Scan, target: Scan) -> tuple[PairInput, tuple[tuple[str, float], ...]]:
        start = time.perf_counter()
        scans = (source, target)
        voxels = [voxelize(scan.points, self.teacher.config.voxel_size, device=self.device) for scan in scans]
        voxelised = time.perf_counter()
        semantics: list[SegmenterOutput | None] = [None, None]
        cues: list[VoxelCues | None] = [None, None]
        if self.labeler.needs_semantics and self.cache is not None:
            # the cache's voxels are the teacher's (checked in __init__): its entries are compared with these maps
            maps = [v.voxel_to_point.cpu().numpy() for v in voxels]
            cues = [self.cache.cues(scan, m) for scan, m in zip(scans, maps, strict=True)]
        elif self.labeler.needs_semantics and self.segmenter is not None:
            semantics = [self.segmenter(source), self.segmenter(target)]
        segmented = time.perf_counter()
        clouds: list[CloudInput] = [
            prepare_cloud(scan.points, self.teacher, sem, self.device, cues=cue, voxels=v)
            for scan, sem, cue, v in zip(scans, semantics, cues, voxels, strict=True)
        ]
        described = time.perf_counter()
        timings = (("segment", segmented - voxelised), ("describe", described - segmented + voxelised - start))
        return PairInput(clouds[0], clouds[1]), timings
