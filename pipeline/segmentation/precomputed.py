"""Precomputed segmentation: per-scan predictions that an external model (SphereFormer, SPVNAS, MinkUNet...) wrote.

Two file formats, chosen by the suffix of ``layout``, a path template under the predictions folder with the fields
``{sequence}``, ``{frame}``, ``{scan_id}`` and ``{stem}`` (the scan file's name without its suffix):

* ``.label``: SemanticKITTI predictions, uint32 per point with the raw class id in the low 16 bits (the format of
  the benchmark's ``sequences/NN/predictions/XXXXXX.label``, the default layout). They become one-hot logits over
  the 20 training ids and a fixed orthonormal embedding per class, as the oracle's.
* ``.npz``: ``logits`` (N, C) and ``embeddings`` (N, d) arrays (read as float32), with optional ``class_names``
  (C,) strings and ``to_semantickitti`` (C,) SemanticKITTI training ids. Without ``to_semantickitti``, C must be 19
  (training ids 1..19 in order, as SemanticKITTI models emit) or 20 (ids 0..19). C, d and the class names are taken
  from the first ``.npz`` under the folder (in name order); every file must agree with them.
"""

from __future__ import annotations

import string
import zipfile
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from pipeline.segmentation.base import SegmenterError, SegmenterOutput, register_segmenter
from pipeline.segmentation.oracle import (
    DEFAULT_EMBEDDING_DIM,
    DEFAULT_LOGIT_SCALE,
    class_embeddings,
    one_hot_output,
)
from schemas.scan import Scan
from schemas.semantics import NUM_TRAIN_CLASSES, TRAIN_CLASSES, raw_to_train

DEFAULT_LAYOUT = "sequences/{sequence}/predictions/{frame:06d}.label"
LAYOUT_FIELDS = ("sequence", "frame", "scan_id", "stem")
LABEL_SUFFIX, NPZ_SUFFIX = ".label", ".npz"
NPZ_REQUIRED, NPZ_OPTIONAL = ("logits", "embeddings"), ("class_names", "to_semantickitti")


@dataclass(frozen=True)
class NpzClasses:
    """What every ``.npz`` of a predictions folder must share."""

    class_names: tuple[str, ...]  # (C,)
    to_semantickitti: np.ndarray  # (C,) int64
    embedding_dim: int


class PrecomputedSegmenter:
    """Reads each scan's prediction file from ``root / layout.format(...)``; see the module docstring."""

    name = "precomputed"

    def __init__(
        self,
        root: str | Path,
        layout: str = DEFAULT_LAYOUT,
        embedding_dim: int | None = None,
        logit_scale: float | None = None,
        seed: int | None = None,
    ) -> None:
        self.root = Path(root)
        if not self.root.is_dir():
            raise SegmenterError(f"{self.root}: no such predictions folder")
        self.layout = _checked_layout(layout)
        self.suffix = Path(layout).suffix
        if self.suffix == LABEL_SUFFIX:
            self.num_classes = len(TRAIN_CLASSES)
            self.embedding_dim = DEFAULT_EMBEDDING_DIM if embedding_dim is None else embedding_dim
            self.logit_scale = DEFAULT_LOGIT_SCALE if logit_scale is None else logit_scale
            self.embedding_table = class_embeddings(self.num_classes, self.embedding_dim, seed or 0)  # (20, d)
        else:
            options = {"embedding_dim": embedding_dim, "logit_scale": logit_scale, "seed": seed}
            given = sorted(key for key, value in options.items() if value is not None)
            if given:
                raise SegmenterError(f"{given} apply to .label predictions; .npz files carry their own outputs")
            self.classes = _npz_classes(_first_npz(self.root))
            self.num_classes = len(self.classes.class_names)
            self.embedding_dim = self.classes.embedding_dim

    def path_of(self, scan: Scan) -> Path:
        """The prediction file of ``scan`` under the layout."""
        relative = self.layout.format(
            sequence=scan.sequence, frame=scan.frame, scan_id=scan.scan_id, stem=_stem(scan.path)
        )
        return self.root / relative

    def __call__(self, scan: Scan) -> SegmenterOutput:
        path = self.path_of(scan)
        if not path.is_file():
            raise SegmenterError(
                f"{path}: no prediction for scan {scan.scan_id} (expected layout {self.layout!r} under {self.root})"
            )
        if self.suffix == LABEL_SUFFIX:
            return one_hot_output(_read_label_ids(path, scan), self.embedding_table, self.logit_scale)
        return self._read_npz_output(path, scan)

    def _read_npz_output(self, path: Path, scan: Scan) -> SegmenterOutput:
        arrays = _read_npz(path)
        logits, embeddings = arrays["logits"], arrays["embeddings"]
        for field, values in (("logits", logits), ("embeddings", embeddings)):
            if values.ndim != 2 or len(values) != scan.num_points:
                raise SegmenterError(
                    f"{path}: {field} has shape {values.shape}, expected ({scan.num_points}, ...) "
                    f"(one row per point of scan {scan.scan_id})"
                )
        classes = _npz_classes(path, arrays)
        expected = self.classes
        if classes.class_names != expected.class_names or classes.embedding_dim != expected.embedding_dim:
            raise SegmenterError(
                f"{path}: {len(classes.class_names)} classes {list(classes.class_names)} and embeddings of width "
                f"{classes.embedding_dim}, expected {len(expected.class_names)} classes "
                f"{list(expected.class_names)} and width {expected.embedding_dim} as in the folder's first file"
            )
        if not np.array_equal(classes.to_semantickitti, expected.to_semantickitti):
            raise SegmenterError(
                f"{path}: to_semantickitti {classes.to_semantickitti.tolist()} differs from the folder's first file "
                f"({expected.to_semantickitti.tolist()})"
            )
        return SegmenterOutput(embeddings, logits, classes.class_names, classes.to_semantickitti)


def _checked_layout(layout: str) -> str:
    fields = {name for _, name, _, _ in string.Formatter().parse(layout) if name is not None}
    unknown = sorted(fields - set(LAYOUT_FIELDS))
    if unknown:
        raise SegmenterError(f"layout {layout!r} uses unknown fields {unknown}; valid: {', '.join(LAYOUT_FIELDS)}")
    if Path(layout).suffix not in (LABEL_SUFFIX, NPZ_SUFFIX):
        raise SegmenterError(f"layout {layout!r} must end in {LABEL_SUFFIX} or {NPZ_SUFFIX}")
    return layout


def _stem(path: str) -> str:
    """The scan file's name without its suffixes (``000042.bin`` -> ``000042``, ``x.pcd.bin`` -> ``x``)."""
    return Path(path).name.split(".")[0]


def _read_label_ids(path: Path, scan: Scan) -> np.ndarray:
    """(N,) uint8 training ids of a SemanticKITTI ``.label`` prediction file."""
    data = path.read_bytes()
    if len(data) % 4:
        raise SegmenterError(f"{path}: size {len(data)} bytes is not a multiple of 4 (one uint32 per point)")
    raw = np.frombuffer(data, dtype="<u4")
    if len(raw) != scan.num_points:
        raise SegmenterError(
            f"{path}: {len(raw)} labels, expected one per point of scan {scan.scan_id} ({scan.num_points})"
        )
    return raw_to_train(raw)


def _first_npz(root: Path) -> Path:
    found = sorted(root.rglob(f"*{NPZ_SUFFIX}"))
    if not found:
        raise SegmenterError(f"{root}: no {NPZ_SUFFIX} prediction files under it")
    return found[0]


def _read_npz(path: Path) -> dict[str, np.ndarray]:
    """The arrays of a prediction ``.npz``; logits and embeddings as float32."""
    try:
        with np.load(path, allow_pickle=False) as data:
            arrays = {key: data[key] for key in data.files if key in NPZ_REQUIRED + NPZ_OPTIONAL}
            present = list(data.files)
    except (OSError, ValueError, zipfile.BadZipFile) as error:
        raise SegmenterError(f"{path}: not a readable .npz file ({error})") from error
    missing = [key for key in NPZ_REQUIRED if key not in arrays]
    if missing:
        raise SegmenterError(f"{path}: lacks the arrays {missing}; it holds {present}, expected {list(NPZ_REQUIRED)}")
    for key in NPZ_REQUIRED:
        arrays[key] = np.ascontiguousarray(arrays[key], dtype=np.float32)
    return arrays


def _npz_classes(path: Path, arrays: dict[str, np.ndarray] | None = None) -> NpzClasses:
    """Class names, mapping and embedding width of a prediction file (defaults for 19 or 20 SemanticKITTI classes)."""
    arrays = _read_npz(path) if arrays is None else arrays
    logits, embeddings = arrays["logits"], arrays["embeddings"]
    if logits.ndim != 2 or embeddings.ndim != 2 or 0 in logits.shape[1:] + embeddings.shape[1:]:
        raise SegmenterError(
            f"{path}: logits {logits.shape} and embeddings {embeddings.shape} must be (N, C) and (N, d), C, d >= 1"
        )
    num_classes = logits.shape[1]
    if "to_semantickitti" in arrays:
        mapping = np.asarray(arrays["to_semantickitti"]).astype(np.int64).reshape(-1)
    elif num_classes in (NUM_TRAIN_CLASSES, NUM_TRAIN_CLASSES + 1):
        mapping = np.arange(NUM_TRAIN_CLASSES + 1 - num_classes, NUM_TRAIN_CLASSES + 1, dtype=np.int64)
    else:
        raise SegmenterError(
            f"{path}: {num_classes} classes without a to_semantickitti array; add one ({num_classes},) of "
            f"SemanticKITTI training ids, or use 19 classes (ids 1..19) or 20 (ids 0..19)"
        )
    if len(mapping) != num_classes:
        raise SegmenterError(
            f"{path}: to_semantickitti has {len(mapping)} entries, expected one per class ({num_classes})"
        )
    if mapping.min() < 0 or mapping.max() > NUM_TRAIN_CLASSES:
        raise SegmenterError(
            f"{path}: to_semantickitti must hold training ids 0..{NUM_TRAIN_CLASSES}, "
            f"got {sorted(set(mapping.tolist()))}"
        )
    names = _class_names(path, arrays, mapping)
    return NpzClasses(names, mapping, int(embeddings.shape[1]))


def _class_names(path: Path, arrays: dict[str, np.ndarray], mapping: np.ndarray) -> tuple[str, ...]:
    if "class_names" not in arrays:
        return tuple(TRAIN_CLASSES[i] for i in mapping)
    names = tuple(str(n) for n in np.asarray(arrays["class_names"]).reshape(-1))
    if len(names) != len(mapping):
        raise SegmenterError(f"{path}: class_names has {len(names)} entries, expected one per class ({len(mapping)})")
    return names


@register_segmenter("precomputed")
def load_precomputed_segmenter(
    checkpoint: str | Path | None = None,
    device: str = "cpu",
    *,
    layout: str = DEFAULT_LAYOUT,
    embedding_dim: int | None = None,
    logit_scale: float | None = None,
    seed: int | None = None,
) -> PrecomputedSegmenter:
    """Predictions read from the folder ``checkpoint`` (an offline model's output is its checkpoint).

    ``device`` is unused (files are read in numpy); ``embedding_dim`` (default 32), ``logit_scale`` (default 10) and
    ``seed`` (default 0) shape the one-hot outputs of ``.label`` predictions only.
    """
    if checkpoint is None:
        raise SegmenterError("the precomputed segmenter needs the predictions folder as its checkpoint, got None")
    return PrecomputedSegmenter(checkpoint, layout, embedding_dim, logit_scale, seed)
