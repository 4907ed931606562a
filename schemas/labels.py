"""The labeler's output for one scan pair: the typed value the label store's rows mirror.

Indices are raw-point indices into the scans as the archive returns them (``Scan.points`` rows), so any
consumer can re-read the scans and find the labeled points without knowing the teacher's voxelisation.
Frames: ``T_target_source`` maps source points into the target's sensor frame.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Literal

import numpy as np

LabelStatus = Literal["ok", "failed"]
STAGES = ("describe", "segment", "dcrm", "satr", "rls", "select")  # the stage names ``timings`` may use
# the components of a pair's label confidence (pipeline.labeler.confidence), each in [0, 1]
CONFIDENCE_COMPONENTS = ("fit", "consensus", "support", "margin")


def _empty(dtype: type) -> np.ndarray:
    return np.zeros(0, dtype=dtype)


@dataclass(frozen=True)
class PairLabels:
    """Pseudo-labels of one pair, or the reason it could not be labeled (``status == "failed"``)."""

    status: LabelStatus
    error: str = ""  # why labeling failed; "" when ok
    source_index: np.ndarray = field(default_factory=lambda: _empty(np.int32))  # (M,) int32 raw source points
    target_index: np.ndarray = field(default_factory=lambda: _empty(np.int32))  # (M,) int32 raw target points
    weights: np.ndarray = field(default_factory=lambda: _empty(np.float32))  # (M,) float32 label confidence c
    T_target_source: np.ndarray = field(default_factory=lambda: np.full((4, 4), np.nan))  # (4, 4) float64
    pose_score: float = float("nan")  # score of the chosen hypothesis (NaN when no pose was estimated)
    spd_source_index: np.ndarray = field(default_factory=lambda: _empty(np.int32))  # (S,) int32, mutual-NN labels
    spd_target_index: np.ndarray = field(default_factory=lambda: _empty(np.int32))  # (S,) int32
    spd_weights: np.ndarray = field(default_factory=lambda: _empty(np.float32))  # (S,) float32
    n_proposals: int = 0  # correspondences that entered pose estimation / selection
    ar_before: float = float("nan")  # average rank of the teacher's features (NaN when DCRM did not run)
    ar_after: float = float("nan")  # after SATR (equal to ar_before when SATR is off)
    satr_iterations: int = 0
    timings: tuple[tuple[str, float], ...] = ()  # (stage, seconds) in the order the stages ran
    n_consensus: int = 0  # proposals within the inlier threshold under the chosen (unrefined) hypothesis
    pose_margin: float = float("nan")  # 1 - IC of the best distinct other hypothesis / IC of the chosen one
    confidence: float = 0.0  # in [0, 1], without ground truth; 0 when it cannot be computed (error says why)
    confidence_components: tuple[tuple[str, float], ...] = ()  # (CONFIDENCE_COMPONENTS name, value in [0, 1])

    def __post_init__(self) -> None:
        if self.status not in ("ok", "failed"):
            raise ValueError(f"status must be 'ok' or 'failed', got {self.status!r}")
        if self.status == "failed" and not self.error:
            raise ValueError("a failed PairLabels must say why in error")
        _check_aligned("source_index/target_index/weights", self.source_index, self.target_index, self.weights)
        _check_aligned(
            "spd_source_index/spd_target_index/spd_weights",
            self.spd_source_index,
            self.spd_target_index,
            self.spd_weights,
        )
        if self.T_target_source.shape != (4, 4):
            raise ValueError(f"T_target_source must be 4x4, got {self.T_target_source.shape}")
        if not 0.0 <= self.confidence <= 1.0:  # also refuses NaN
            raise ValueError(f"confidence must be in [0, 1], got {self.confidence}")

    @classmethod
    def failed(cls, error: str, timings: tuple[tuple[str, float], ...] = ()) -> PairLabels:
        return cls(status="failed", error=error, timings=timings)

    @property
    def num_labels(self) -> int:
        return len(self.source_index)

    def component(self, name: str) -> float | None:
        """The confidence component ``name`` (None when it was not computed)."""
        return next((value for key, value in self.confidence_components if key == name), None)

    def seconds(self, stage: str) -> float:
        """Time spent in ``stage`` (0 when it did not run)."""
        return sum(s for name, s in self.timings if name == stage)


def _check_aligned(names: str, index_a: np.ndarray, index_b: np.ndarray, weights: np.ndarray) -> None:
    n = len(index_a)
    if index_a.shape != (n,) or index_b.shape != (n,) or weights.shape != (n,):
        raise ValueError(f"{names} must be three (M,) arrays of one length, got {index_a.shape, index_b.shape}")
    if index_a.dtype != np.int32 or index_b.dtype != np.int32 or weights.dtype != np.float32:
        raise ValueError(f"{names} must be int32, int32, float32; got {index_a.dtype, index_b.dtype, weights.dtype}")
