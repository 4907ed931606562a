"""The clouds of a batch stacked into one voxel set, as SATR's adapter sees them, and the way back per pair."""

from __future__ import annotations

import itertools
from collections.abc import Iterator, Sequence
from dataclasses import dataclass

import torch

from pipeline.labeler.dcrm import DcrmMatches, DcrmResult
from pipeline.labeler.inputs import CloudInput, PairInput
from pipeline.sparse import CoordinateManager


@dataclass(frozen=True, eq=False)
class StackedBatch:
    """All clouds of a batch stacked in the order (source 0, target 0, source 1, ...)."""

    features_geo: torch.Tensor  # (N, d_geo) teacher features
    features_sem: torch.Tensor | None  # (N, d_sem)
    manager: CoordinateManager | None  # voxels of all clouds, batch column = cloud number
    offsets: tuple[int, ...]  # first row of every cloud, then N
    positions: tuple[torch.Tensor, ...]  # (M_c, 3) per cloud

    @property
    def d_geo(self) -> int:
        return int(self.features_geo.shape[1])

    @property
    def num_voxels(self) -> int:
        return self.offsets[-1]

    @property
    def d_sem(self) -> int | None:
        return None if self.features_sem is None else int(self.features_sem.shape[1])


def stack(batch: Sequence[PairInput], needs_semantics: bool) -> StackedBatch:
    clouds: list[CloudInput] = [cloud for pair in batch for cloud in (pair.source, pair.target)]
    offsets = [0]
    for cloud in clouds:
        offsets.append(offsets[-1] + cloud.num_voxels)
    features_geo = torch.cat([cloud.features for cloud in clouds])
    features_sem, manager = None, None
    if needs_semantics:
        missing = [i for i, cloud in enumerate(clouds) if cloud.sem_embeddings is None]
        if missing:
            raise ValueError(
                f"SATR's residual extractor needs F_sem, and clouds {missing} of the batch (source, target, ...) "
                "have none; give the pairs semantics or set use_residual_extractor=False"
            )
        widths = sorted({int(cloud.sem_embeddings.shape[1]) for cloud in clouds if cloud.sem_embeddings is not None})
        if len(widths) != 1:
            raise ValueError(f"all clouds of a batch need one F_sem width, got {widths}")
        features_sem = torch.cat([cloud.sem_embeddings for cloud in clouds if cloud.sem_embeddings is not None])
        coords = torch.cat(
            [
                torch.cat([torch.full_like(cloud.voxel_coords[:, :1], index), cloud.voxel_coords[:, 1:]], dim=1)
                for index, cloud in enumerate(clouds)
            ]
        )
        manager = CoordinateManager(coords)
    return StackedBatch(features_geo, features_sem, manager, tuple(offsets), tuple(cloud.positions for cloud in clouds))


def split(features: torch.Tensor, stacked: StackedBatch) -> list[tuple[torch.Tensor, torch.Tensor]]:
    """Stacked rows back to (source, target) per pair."""
    rows = [features[a:b] for a, b in zip(stacked.offsets[:-1], stacked.offsets[1:], strict=True)]
    return [(rows[2 * i], rows[2 * i + 1]) for i in range(len(rows) // 2)]


def cloud_sizes(rows: torch.Tensor, stacked: StackedBatch) -> tuple[int, ...]:
    """Per cloud, how many of ascending stacked ``rows`` lie in it."""
    bounds = torch.searchsorted(rows, torch.tensor(stacked.offsets, device=rows.device)).tolist()
    return tuple(b - a for a, b in itertools.pairwise(bounds))


def directions(stacked: StackedBatch, results: Sequence[DcrmResult]) -> Iterator[tuple[DcrmMatches, int, int]]:
    """Both directions of C_hat of every pair, as (matches, first stacked row of the query cloud, first stacked row
    of the candidate cloud)."""
    for index, result in enumerate(results):
        first_src, first_tgt = stacked.offsets[2 * index], stacked.offsets[2 * index + 1]
        yield result.forward, first_src, first_tgt
        yield result.backward, first_tgt, first_src
