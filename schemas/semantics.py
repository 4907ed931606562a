"""SemanticKITTI classes: the 19 training classes and the raw-id -> training-id map.

Training ids follow semantic-kitti.yaml's ``learning_map``: 0 is "unlabeled" (ignored in losses and IoU),
1..19 are the classes below. Raw ids are the low 16 bits of a ``.label`` entry; the high 16 bits are the
instance id.
"""

from __future__ import annotations

import numpy as np

IGNORE_ID = 0

# Training id -> name, 1..19 (index 0 is the ignored "unlabeled").
TRAIN_CLASSES: tuple[str, ...] = (
    "unlabeled",
    "car",
    "bicycle",
    "motorcycle",
    "truck",
    "other-vehicle",
    "person",
    "bicyclist",
    "motorcyclist",
    "road",
    "parking",
    "sidewalk",
    "other-ground",
    "building",
    "fence",
    "vegetation",
    "trunk",
    "terrain",
    "pole",
    "traffic-sign",
)
NUM_TRAIN_CLASSES = len(TRAIN_CLASSES) - 1  # 19

# Raw SemanticKITTI id -> training id (semantic-kitti.yaml, learning_map).
RAW_TO_TRAIN: dict[int, int] = {
    0: 0, 1: 0, 10: 1, 11: 2, 13: 5, 15: 3, 16: 5, 18: 4, 20: 5, 30: 6, 31: 7, 32: 8,
    40: 9, 44: 10, 48: 11, 49: 12, 50: 13, 51: 14, 52: 0, 60: 9, 70: 15, 71: 16, 72: 17,
    80: 18, 81: 19, 99: 0, 252: 1, 253: 7, 254: 6, 255: 8, 256: 5, 257: 5, 258: 4, 259: 5,
}  # fmt: skip

# Raw ids the synthetic world emits, by name (a subset of the raw ids above).
RAW_ID: dict[str, int] = {
    "car": 10,
    "moving-car": 252,
    "road": 40,
    "sidewalk": 48,
    "building": 50,
    "fence": 51,
    "vegetation": 70,
    "trunk": 71,
    "terrain": 72,
    "pole": 80,
    "traffic-sign": 81,
}

_LUT = np.zeros(1 << 16, dtype=np.uint8)
for _raw, _train in RAW_TO_TRAIN.items():
    _LUT[_raw] = _train


def raw_to_train(raw_labels: np.ndarray) -> np.ndarray:
    """Map SemanticKITTI ``.label`` entries (uint32, instance in the high bits) to training ids (uint8).

    Raw ids outside semantic-kitti.yaml map to 0 ("unlabeled"), as the official tools do.
    """
    semantic = np.asarray(raw_labels, dtype=np.uint32) & np.uint32(0xFFFF)
    return _LUT[semantic]
