"""Segmenters: the frozen 3-D semantic model F_sem behind one protocol, its checked output, and the registry.

A segmenter maps a scan to, for every raw point, a semantic embedding (d_sem floats) and C class logits in the
model's own label space, with a declared mapping of its C classes to the SemanticKITTI training ids (0..19,
``schemas.semantics``). DCRM consumes the embeddings (cosine) and the softmax probabilities (JSD, entropy).

Writing a plugin
----------------
A third-party segmenter is three things:

1. A class with the attributes ``name`` (str), ``num_classes`` (C) and ``embedding_dim`` (d_sem), whose
   ``__call__(scan)`` returns a ``SegmenterOutput`` with one row per raw point of the scan
   (``N == scan.num_points``): ``embeddings`` (N, d_sem) float32, ``logits`` (N, C) float32, ``class_names``
   (C names) and ``to_semantickitti`` (C,) ints, the SemanticKITTI training id of each model class (0 for a
   class SemanticKITTI does not train on). Run the model on the ``device`` you were given; never assume CUDA.
2. A factory ``load_my_segmenter(checkpoint: str | Path | None, device: str = "cpu", **options) -> Segmenter``
   that loads real weights from the path the user gives. Keyword options are yours (unknown ones are refused
   before your factory is called, with the list of the ones it accepts).
3. An entry point in the group ``caesar.segmenters`` of your package's ``pyproject.toml``::

       [project.entry-points."caesar.segmenters"]
       my_model = "my_package.caesar_plugin:load_my_segmenter"

After ``pip install my_package``, ``make_segmenter("my_model", checkpoint="weights.pt", device="cuda:0")`` and
``caesar seg eval --segmenter my_model --checkpoint weights.pt ...`` find it. Every call's output is checked
(shapes, class counts, finite values) and a mistake is reported with what was expected.

The built-in sparse-conv UNet is the worked example: ``pipeline.segmentation.unet.UNetSegmenter`` is the class,
``pipeline.segmentation.unet.load_unet_segmenter`` the factory, and this project's own ``pyproject.toml``
registers it as ``unet = "pipeline.segmentation.unet:load_unet_segmenter"``. Built-ins are also registered in
``SEGMENTERS`` with ``@register_segmenter(name)``, which wins over an entry point of the same name.
"""

from __future__ import annotations

import inspect
from collections.abc import Callable
from dataclasses import dataclass
from importlib.metadata import EntryPoint
from pathlib import Path
from typing import Any, Protocol, TypeVar, runtime_checkable

import numpy as np

from pipeline.plugins import entry_points_by_name
from schemas.scan import Scan
from schemas.semantics import NUM_TRAIN_CLASSES

ENTRY_POINT_GROUP = "caesar.segmenters"


class SegmenterError(ValueError):
    """A segmenter that cannot be built or an output that breaks the contract; the message says what was expected."""


@dataclass(frozen=True)
class SegmenterOutput:
    """Per-point outputs of a segmenter for one scan, in the model's own label space."""

    embeddings: np.ndarray  # (N, d_sem) float32 semantic embeddings
    logits: np.ndarray  # (N, C) float32 class logits
    class_names: tuple[str, ...]  # (C,) names of the model's classes
    to_semantickitti: np.ndarray  # (C,) int64 SemanticKITTI training id (0..19) of each model class

    def __post_init__(self) -> None:
        _check_matrix("embeddings", self.embeddings)
        _check_matrix("logits", self.logits)
        num_points, num_classes = self.logits.shape
        if self.embeddings.shape[0] != num_points:
            raise SegmenterError(
                f"embeddings must have one row per point like logits ({num_points}), got {self.embeddings.shape[0]}"
            )
        if len(self.class_names) != num_classes:
            raise SegmenterError(f"class_names must name the {num_classes} logit columns, got {len(self.class_names)}")
        mapping = self.to_semantickitti
        if mapping.shape != (num_classes,) or not np.issubdtype(mapping.dtype, np.integer):
            raise SegmenterError(
                f"to_semantickitti must be ({num_classes},) integers, got {mapping.shape} {mapping.dtype}"
            )
        if num_classes and (mapping.min() < 0 or mapping.max() > NUM_TRAIN_CLASSES):
            raise SegmenterError(
                f"to_semantickitti values must be SemanticKITTI training ids 0..{NUM_TRAIN_CLASSES}, "
                f"got {sorted(set(mapping.tolist()))}"
            )

    @property
    def num_points(self) -> int:
        return int(self.logits.shape[0])

    @property
    def num_classes(self) -> int:
        return int(self.logits.shape[1])

    @property
    def embedding_dim(self) -> int:
        return int(self.embeddings.shape[1])

    def probabilities(self) -> np.ndarray:
        """(N, C) float32 softmax of the logits over the model's classes; rows sum to 1."""
        shifted = self.logits - self.logits.max(axis=1, keepdims=True)  # for a stable exp
        exp = np.exp(shifted)
        return (exp / exp.sum(axis=1, keepdims=True)).astype(np.float32)

    def predicted_classes(self) -> np.ndarray:
        """(N,) int64 index of the most likely model class of every point."""
        return np.argmax(self.logits, axis=1).astype(np.int64)

    def semantickitti_ids(self) -> np.ndarray:
        """(N,) uint8 SemanticKITTI training id of every point's most likely class."""
        return self.to_semantickitti[self.predicted_classes()].astype(np.uint8)


def _check_matrix(field: str, values: np.ndarray) -> None:
    if not isinstance(values, np.ndarray) or values.ndim != 2 or values.dtype != np.float32:
        shape = getattr(values, "shape", None)
        dtype = getattr(values, "dtype", type(values).__name__)
        raise SegmenterError(f"{field} must be a 2-D float32 numpy array, got shape {shape} dtype {dtype}")
    if not np.isfinite(values).all():
        bad_rows = np.flatnonzero(~np.isfinite(values).all(axis=1))
        raise SegmenterError(f"{field} must be finite; {len(bad_rows)} rows are not, first row {bad_rows[0]}")


@runtime_checkable
class Segmenter(Protocol):
    """A frozen per-point semantic model: scan -> embeddings (N, embedding_dim) and logits (N, num_classes)."""

    name: str
    num_classes: int
    embedding_dim: int

    def __call__(self, scan: Scan) -> SegmenterOutput: ...


def check_output(output: object, scan: Scan, segmenter: Segmenter) -> SegmenterOutput:
    """The output if it fits the scan and the segmenter's declared sizes, else a SegmenterError saying what would."""
    source = f"segmenter {segmenter.name!r} on {scan.scan_id}"
    if not isinstance(output, SegmenterOutput):
        raise SegmenterError(f"{source} returned a {type(output).__name__}, expected a SegmenterOutput")
    if output.num_points != scan.num_points:
        raise SegmenterError(f"{source}: {output.num_points} output rows, expected one per point ({scan.num_points})")
    if output.num_classes != segmenter.num_classes:
        raise SegmenterError(f"{source}: {output.num_classes} classes, but it declares {segmenter.num_classes}")
    if output.embedding_dim != segmenter.embedding_dim:
        raise SegmenterError(
            f"{source}: embeddings of width {output.embedding_dim}, but it declares {segmenter.embedding_dim}"
        )
    return output


class CheckedSegmenter:
    """Any segmenter, with every output checked by ``check_output``; ``make_segmenter`` returns one."""

    def __init__(self, inner: Segmenter) -> None:
        self.inner = inner
        self.name = inner.name
        self.num_classes = inner.num_classes
        self.embedding_dim = inner.embedding_dim

    def __call__(self, scan: Scan) -> SegmenterOutput:
        return check_output(self.inner(scan), scan, self.inner)


SegmenterFactory = Callable[..., Segmenter]  # (checkpoint, device="cpu", **options) -> Segmenter
F = TypeVar("F", bound=SegmenterFactory)
SEGMENTERS: dict[str, SegmenterFactory] = {}


def register_segmenter(name: str) -> Callable[[F], F]:
    """Register a built-in factory under ``name``."""

    def add(factory: F) -> F:
        if name in SEGMENTERS:
            raise ValueError(f"segmenter {name!r} is already registered (by {SEGMENTERS[name].__module__})")
        SEGMENTERS[name] = factory
        return factory

    return add


def plugin_entry_points() -> dict[str, EntryPoint]:
    """The installed entry points of the group ``caesar.segmenters``, by name (the first one wins)."""
    return entry_points_by_name(ENTRY_POINT_GROUP)


def segmenter_names() -> list[str]:
    """Every name ``make_segmenter`` accepts: built-ins and installed plugins."""
    return sorted(set(SEGMENTERS) | set(plugin_entry_points()))


def make_segmenter(
    name: str, checkpoint: str | Path | None = None, device: str = "cpu", **options: Any
) -> CheckedSegmenter:
    """Build segmenter ``name`` (built-in or plugin) from ``checkpoint`` on ``device``, its outputs checked."""
    factory = _factory(name)
    _check_options(name, factory, options)
    segmenter = factory(checkpoint=checkpoint, device=device, **options)
    if not isinstance(segmenter, Segmenter):
        raise SegmenterError(
            f"segmenter factory {name!r} returned a {type(segmenter).__name__}, expected an object with name, "
            "num_classes, embedding_dim and __call__(scan) -> SegmenterOutput"
        )
    return CheckedSegmenter(segmenter)


def _factory(name: str) -> SegmenterFactory:
    if name in SEGMENTERS:
        return SEGMENTERS[name]
    plugins = plugin_entry_points()
    if name not in plugins:
        raise SegmenterError(f"unknown segmenter {name!r}; valid: {', '.join(segmenter_names())}")
    try:
        factory: SegmenterFactory = plugins[name].load()
    except Exception as error:  # a broken plugin must not hide behind a bare ImportError
        raise SegmenterError(
            f"segmenter plugin {name!r} ({plugins[name].value}) failed to load: {type(error).__name__}: {error}"
        ) from error
    return factory


def _check_options(name: str, factory: SegmenterFactory, options: dict[str, Any]) -> None:
    """Refuse keyword options the factory does not take, listing the ones it does."""
    parameters = inspect.signature(factory).parameters
    if any(p.kind is inspect.Parameter.VAR_KEYWORD for p in parameters.values()):
        return
    accepted = [p for p in parameters if p not in ("checkpoint", "device")]
    unknown = sorted(set(options) - set(accepted))
    if unknown:
        raise SegmenterError(
            f"segmenter {name!r} does not take the options {unknown}; valid: {', '.join(accepted) or 'none'}"
        )
