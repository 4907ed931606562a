"""The labeler protocol and registry: ``make_labeler(name, options)`` builds any labeler from plain options.

A labeler is a factory (``LabelerFactory``: its config type and a function from a validated config to an object
with ``needs_semantics`` and ``label_batch``) registered under a name. The built-ins register in code
(``@register_labeler(name, ConfigType)``); a plugin is an entry point of the group ``caesar.labelers`` that
names a factory made with ``@labeler_factory(ConfigType)``. A built-in wins over an entry point of the same
name. docs/development/plugins.md walks through writing one.
"""

from __future__ import annotations

from collections.abc import Callable, Sequence
from dataclasses import dataclass
from importlib.metadata import EntryPoint
from typing import Any, Protocol

from pydantic import BaseModel, ValidationError

from pipeline.labeler.inputs import PairInput
from pipeline.plugins import entry_points_by_name
from schemas.labels import PairLabels

ENTRY_POINT_GROUP = "caesar.labelers"


class Labeler(Protocol):
    """Turns a batch of described pairs into pseudo-labels; never raises for one bad pair."""

    needs_semantics: bool  # whether the pairs must carry F_sem outputs

    def label_batch(self, batch: Sequence[PairInput]) -> list[PairLabels]: ...


class LabelerOptionsError(ValueError):
    """Unknown labeler name or options; the message names the field."""


@dataclass(frozen=True)
class LabelerFactory:
    """A labeler's config type (a pydantic model its options validate into) and the function that builds it."""

    config_type: type[BaseModel]
    build: Callable[[Any], Labeler]

    def __call__(self, config: BaseModel) -> Labeler:
        return self.build(config)


def labeler_factory(config_type: type[BaseModel]) -> Callable[[Callable[[Any], Labeler]], LabelerFactory]:
    """Decorator: ``build(config)`` as the factory of a labeler whose options validate into ``config_type``."""

    def wrap(build: Callable[[Any], Labeler]) -> LabelerFactory:
        return LabelerFactory(config_type, build)

    return wrap


LABELERS: dict[str, LabelerFactory] = {}  # the built-ins


def register_labeler(name: str, config_type: type[BaseModel]) -> Callable[[Callable[[Any], Labeler]], LabelerFactory]:
    """Decorator: a built-in labeler's factory, registered under ``name``."""

    def add(build: Callable[[Any], Labeler]) -> LabelerFactory:
        LABELERS[name] = factory = LabelerFactory(config_type, build)
        return factory

    return add


def plugin_entry_points() -> dict[str, EntryPoint]:
    """The installed entry points of the group ``caesar.labelers``, by name (the first one wins)."""
    return entry_points_by_name(ENTRY_POINT_GROUP)


def labeler_names() -> list[str]:
    """Every name ``make_labeler`` accepts: built-ins and installed plugins."""
    _load_builtins()
    return sorted(set(LABELERS) | set(plugin_entry_points()))


def labeler_config(name: str, options: dict[str, Any] | None = None) -> BaseModel:
    """The validated config of labeler ``name``; unknown names and fields raise LabelerOptionsError."""
    config_type = _factory(name).config_type
    try:
        return config_type.model_validate(options or {})
    except ValidationError as error:
        fields = ", ".join(".".join(str(p) for p in e["loc"]) for e in error.errors())
        raise LabelerOptionsError(f"labeler {name!r}: invalid options ({fields}): {error}") from None


def make_labeler(name: str, options: dict[str, Any] | None = None) -> Labeler:
    return _factory(name)(labeler_config(name, options))


def _factory(name: str) -> LabelerFactory:
    """The built-in of this name, else the plugin's; LabelerOptionsError names the valid ones."""
    _load_builtins()
    if name in LABELERS:
        return LABELERS[name]
    plugins = plugin_entry_points()
    if name not in plugins:
        raise LabelerOptionsError(f"unknown labeler {name!r}; valid: {', '.join(labeler_names())}")
    try:
        factory = plugins[name].load()
    except Exception as error:  # a broken plugin must not hide behind a bare ImportError
        raise LabelerOptionsError(
            f"labeler plugin {name!r} ({plugins[name].value}) failed to load: {type(error).__name__}: {error}"
        ) from error
    if not isinstance(factory, LabelerFactory):
        raise LabelerOptionsError(
            f"labeler plugin {name!r} ({plugins[name].value}) is a {type(factory).__name__}, expected a factory "
            "made with @pipeline.labeler.base.labeler_factory(ConfigType)"
        )
    return factory


def _load_builtins() -> None:
    """Import the modules that register the built-in labelers."""
    import pipeline.labeler.caesar
    import pipeline.labeler.nn  # noqa: F401
