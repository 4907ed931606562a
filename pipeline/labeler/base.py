"""The labeler protocol and registry: ``make_labeler(name, options)`` builds any labeler from plain options."""

from __future__ import annotations

from collections.abc import Callable, Sequence
from typing import Any, Protocol

from pydantic import BaseModel, ValidationError

from pipeline.labeler.inputs import PairInput
from schemas.labels import PairLabels


class Labeler(Protocol):
    """Turns a batch of described pairs into pseudo-labels; never raises for one bad pair."""

    needs_semantics: bool  # whether the pairs must carry F_sem outputs

    def label_batch(self, batch: Sequence[PairInput]) -> list[PairLabels]: ...


class LabelerOptionsError(ValueError):
    """Unknown labeler name or options; the message names the field."""


LABELERS: dict[str, tuple[type[BaseModel], Callable[[Any], Labeler]]] = {}


def register_labeler(name: str, config_type: type[BaseModel]) -> Callable[[Callable[[Any], Labeler]], Any]:
    def add(factory: Callable[[Any], Labeler]) -> Callable[[Any], Labeler]:
        LABELERS[name] = (config_type, factory)
        return factory

    return add


def labeler_config(name: str, options: dict[str, Any] | None = None) -> BaseModel:
    """The validated config of labeler ``name``; unknown names and fields raise LabelerOptionsError."""
    _load_builtins()
    if name not in LABELERS:
        raise LabelerOptionsError(f"unknown labeler {name!r}; valid: {', '.join(sorted(LABELERS))}")
    config_type, _ = LABELERS[name]
    try:
        return config_type.model_validate(options or {})
    except ValidationError as error:
        fields = ", ".join(".".join(str(p) for p in e["loc"]) for e in error.errors())
        raise LabelerOptionsError(f"labeler {name!r}: invalid options ({fields}): {error}") from None


def make_labeler(name: str, options: dict[str, Any] | None = None) -> Labeler:
    config = labeler_config(name, options)
    return LABELERS[name][1](config)


def _load_builtins() -> None:
    """Import the modules that register the built-in labelers."""
    import pipeline.labeler.caesar
    import pipeline.labeler.nn  # noqa: F401
