"""Frozen 3-D semantic segmentation (F_sem): the Segmenter protocol, built-ins (unet, oracle, precomputed), plugins.

Importing this package registers the built-ins; ``make_segmenter`` also finds plugins of the entry-point group
``caesar.segmenters`` (see ``pipeline.segmentation.base`` for how to write one).
"""

from pipeline.segmentation import oracle, precomputed, unet
from pipeline.segmentation.base import (
    ENTRY_POINT_GROUP,
    SEGMENTERS,
    CheckedSegmenter,
    Segmenter,
    SegmenterError,
    SegmenterOutput,
    check_output,
    make_segmenter,
    register_segmenter,
    segmenter_names,
)
from pipeline.segmentation.metrics import SegmentationScores, format_iou_table, segmentation_scores

__all__ = [
    "ENTRY_POINT_GROUP",
    "SEGMENTERS",
    "CheckedSegmenter",
    "SegmentationScores",
    "Segmenter",
    "SegmenterError",
    "SegmenterOutput",
    "check_output",
    "format_iou_table",
    "make_segmenter",
    "oracle",
    "precomputed",
    "register_segmenter",
    "segmentation_scores",
    "segmenter_names",
    "unet",
]
