"""The plain feature-NN labeler: every source voxel's nearest target voxel in teacher feature space.

The weakest baseline of the paper's comparisons, and a real labeler for the service until the CAESAR one runs.
"""

from __future__ import annotations

from collections.abc import Sequence

import numpy as np
import torch
from pydantic import BaseModel, ConfigDict, Field

from pipeline.labeler.base import register_labeler
from pipeline.labeler.inputs import PairInput, raw_index
from pipeline.labeler.knn import feature_topk, feature_topk_both, mutual_mask
from pipeline.labeler.timing import StageTimes
from schemas.labels import PairLabels


class NearestNeighbourConfig(BaseModel):
    model_config = ConfigDict(extra="forbid", frozen=True)
    max_labels: int = Field(5000, ge=1, description="labels kept per pair, the most similar first")
    mutual: bool = Field(False, description="keep only mutual nearest neighbours")


class NearestNeighbourLabeler:
    needs_semantics = False

    def __init__(self, config: NearestNeighbourConfig) -> None:
        self.config = config

    def label_batch(self, batch: Sequence[PairInput]) -> list[PairLabels]:
        return [self.label_pair(pair) for pair in batch]

    def label_pair(self, pair: PairInput) -> PairLabels:
        src, tgt = pair.source, pair.target
        reason = pair.too_small()
        if reason:
            return PairLabels.failed(reason)
        times = StageTimes()
        with times.timed("select"):
            if self.config.mutual:  # both directions, from one pass over the similarities
                (sim, nn), (_, nn_back) = feature_topk_both(src.features, tgt.features, 1)
            else:
                sim, nn = feature_topk(src.features, tgt.features, 1)
            sim, nn = sim[:, 0], nn[:, 0]
            keep = mutual_mask(nn, nn_back[:, 0]) if self.config.mutual else torch.ones_like(sim, dtype=torch.bool)
            rows = torch.nonzero(keep).flatten()
            rows = rows[torch.argsort(sim[rows], descending=True, stable=True)][: self.config.max_labels]
            weights = ((sim[rows] + 1) / 2).clamp(0, 1).cpu().numpy().astype(np.float32)
        return PairLabels(
            status="ok",
            source_index=raw_index(src, rows),
            target_index=raw_index(tgt, nn[rows]),
            weights=weights,
            n_proposals=len(sim),
            timings=times.totals(),
        )


@register_labeler("nn", NearestNeighbourConfig)
def make_nn(config: NearestNeighbourConfig) -> NearestNeighbourLabeler:
    return NearestNeighbourLabeler(config)
