"""docs/hooks/reference.py: the generated reference pages cover the CLI, the REST API, the settings and configs."""

from __future__ import annotations

import importlib.util
import sys
from pathlib import Path

import pytest

REPO_ROOT = Path(__file__).resolve().parents[2]
_spec = importlib.util.spec_from_file_location("reference_hook", REPO_ROOT / "docs" / "hooks" / "reference.py")
assert _spec is not None and _spec.loader is not None
reference = importlib.util.module_from_spec(_spec)
sys.modules["reference_hook"] = reference
_spec.loader.exec_module(reference)


def test_every_command_and_option_is_in_the_cli_reference() -> None:
    text = reference.fill("<!-- generated: cli -->", "cli.md")
    for name, command in reference.cli_commands():
        if name == "caesar":
            continue
        assert f"## `{name}`" in text
        for param in command.params:
            for opt in getattr(param, "opts", []):
                if opt.startswith("--") and not getattr(param, "hidden", False) and opt != "--help":
                    assert f"`{opt}" in text, (name, opt)


def test_the_rest_reference_lists_every_route_and_schema() -> None:
    document = reference.openapi_document()
    text = reference.fill("<!-- generated: rest-api -->", "rest-api.md")
    for path, operations in document["paths"].items():
        for method in operations:
            assert f"## {method.upper()} `{path}`" in text
    assert "### JobSpec" in text and "`labeler_options`" in text


def test_settings_and_configs() -> None:
    settings = reference.fill("<!-- generated: settings -->", "settings.md")
    assert "`CAESAR_TOKEN`" in settings and "`CAESAR_READ_AUTH`" in settings
    labelers = reference.fill("<!-- generated: labelers -->", "configs.md")
    assert "`satr.enabled=false`" in labelers  # the 'w/o SATR' ablation row
    assert "## Labeler `caesar`" in labelers and "## Labeler `eyoc`" in labelers and "## Labeler `nn`" in labelers
    trainer = reference.fill("<!-- generated: trainer -->", "configs.md")
    assert "`student.spd.weight`" in trainer


def test_an_unknown_marker_is_an_error() -> None:
    with pytest.raises(ValueError, match="unknown generated block 'nope'"):
        reference.fill("<!-- generated: nope -->", "page.md")
