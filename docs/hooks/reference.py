"""MkDocs hook: the reference pages' tables, generated from the code each time the site is built.

A page holds a marker line ``<!-- generated: NAME -->``; the hook replaces it with the Markdown of ``NAME``:
``cli`` (the Typer app ``service.cli:app``), ``rest-api`` (the FastAPI app's OpenAPI document), ``settings``
(``service.settings.Settings`` and its ``CAESAR_*`` variables), ``labelers`` (every registered labeler's config
and the ablation rows), ``trainer`` (the loop's and the student's configs). Run it alone to print one:
``python docs/hooks/reference.py cli``.
"""

from __future__ import annotations

import re
import sys
import tempfile
from collections.abc import Callable, Iterator
from pathlib import Path
from typing import Any

from pydantic import BaseModel
from pydantic.fields import FieldInfo
from pydantic_core import PydanticUndefined

MARKER = re.compile(r"^<!-- generated: (?P<name>[a-z-]+) -->$", re.MULTILINE)


def _cell(text: object) -> str:
    return " ".join(str(text).split()).replace("|", "\\|")


def _code(text: object) -> str:
    return f"`{text}`" if str(text) else ""


# --- the command line ---------------------------------------------------------------------------------------


def cli_commands() -> Iterator[tuple[str, Any]]:
    """Every command of ``caesar`` as (full name, click command), groups and their subcommands included."""
    import typer.main

    from service.cli import app

    def walk(prefix: str, command: Any) -> Iterator[tuple[str, Any]]:
        yield prefix, command
        if hasattr(command, "commands"):  # a group (Typer ships its own click, so no isinstance)
            for name in sorted(command.commands):
                yield from walk(f"{prefix} {name}", command.commands[name])

    yield from walk("caesar", typer.main.get_command(app))


def _is_option(param: Any) -> bool:
    return param.param_type_name == "option"


def _param_type(param: Any, ctx: Any) -> str:
    """The parameter's type as ``--help`` shows it (TEXT, INTEGER, a choice list)."""
    if hasattr(param, "display_type"):  # Typer's parameters
        return str(param.display_type(ctx))
    return str(param.type.name).upper()


def _default(param: Any) -> str:
    default = param.default
    if default is None or default == () or callable(default) or not _is_option(param):
        return ""
    if param.is_flag:
        return _code(param.opts[0] if default and not param.secondary_opts else (param.secondary_opts or [""])[0])
    return _code(default)


def cli_markdown() -> str:
    lines = []
    for name, command in cli_commands():
        if name == "caesar":
            continue
        lines += [f"## `{name}`", ""]
        if command.help:
            lines += [" ".join(command.help.split()), ""]
        if hasattr(command, "commands"):
            lines += ["Subcommands: " + ", ".join(f"`{name} {sub}`" for sub in sorted(command.commands)) + ".", ""]
            continue
        ctx = command.context_class(command, info_name=name)
        lines += ["```text", " ".join([name, *command.collect_usage_pieces(ctx)]), "```", ""]
        params = [p for p in command.params if not getattr(p, "hidden", False) and p.name != "help"]
        if params:
            lines += ["| option | type | default | what |", "|---|---|---|---|"]
            for param in params:
                names = param.opts + param.secondary_opts if _is_option(param) else [(param.name or "").upper()]
                opts = " / ".join(names)
                kind = "flag" if _is_option(param) and param.is_flag else _param_type(param, ctx)
                default = "required" if param.required else _default(param)
                help_text = getattr(param, "help", None) or ""
                lines.append(f"| `{opts}` | `{kind}` | {default} | {_cell(help_text)} |")
            lines.append("")
    return "\n".join(lines)


# --- the REST API ---------------------------------------------------------------------------------------------


def openapi_document() -> dict[str, Any]:
    """The service's OpenAPI document, from an app built with the default settings and a token."""
    from service.app import create_app
    from service.settings import Settings

    with tempfile.TemporaryDirectory() as tmp:
        root = Path(tmp)
        settings = Settings(data_roots=(root,), store_roots=(root,), job_db=root / "jobs.duckdb", token="t" * 16)
        app = create_app(settings)
        try:
            return app.openapi()
        finally:
            app.state.caesar.table.close()


def _schema_type(schema: dict[str, Any]) -> str:
    if "$ref" in schema:
        return schema["$ref"].rsplit("/", 1)[-1]
    if "anyOf" in schema:
        return " or ".join(_schema_type(s) for s in schema["anyOf"])
    if "enum" in schema:
        return " / ".join(str(v) for v in schema["enum"])
    if schema.get("type") == "array":
        return f"list of {_schema_type(schema.get('items', {}))}"
    return str(schema.get("type", "object"))


def api_markdown() -> str:
    doc = openapi_document()
    info = doc["info"]
    lines = [f"OpenAPI {doc['openapi']}, API version {info['version']}: {info.get('description', '')}", ""]
    lines += ["| method | path | what | answers |", "|---|---|---|---|"]
    for path, operations in doc["paths"].items():
        for method, op in operations.items():
            answers = ", ".join(sorted(op.get("responses", {})))
            lines.append(f"| {method.upper()} | `{path}` | {_cell(op.get('summary', ''))} | {answers} |")
    for path, operations in doc["paths"].items():
        for method, op in operations.items():
            lines += ["", f"## {method.upper()} `{path}`", ""]
            if op.get("description"):
                lines += [" ".join(op["description"].split()), ""]
            if op.get("security"):
                lines += ["Needs the bearer token (`Authorization: Bearer $CAESAR_TOKEN`).", ""]
            params = op.get("parameters", [])
            if params:
                lines += ["| parameter | in | type | required | what |", "|---|---|---|---|---|"]
                for p in params:
                    lines.append(
                        f"| `{p['name']}` | {p['in']} | {_cell(_schema_type(p.get('schema', {})))} | "
                        f"{'yes' if p.get('required') else 'no'} | {_cell(p.get('description', ''))} |"
                    )
                lines.append("")
            body = op.get("requestBody", {}).get("content", {}).get("application/json", {}).get("schema")
            if body:
                lines += [f"Body: {_schema_link(_schema_type(body))}.", ""]
            lines += ["| status | what |", "|---|---|"]
            for status, answer in sorted(op.get("responses", {}).items()):
                content = answer.get("content", {}).get("application/json", {}).get("schema")
                what = _cell(answer.get("description", ""))
                if content:
                    what += f" ({_schema_link(_schema_type(content))})"
                lines.append(f"| {status} | {what} |")
    lines += ["", "## Schemas"]
    for name, schema in doc.get("components", {}).get("schemas", {}).items():
        if "properties" not in schema:
            continue
        lines += ["", f"### {name}", ""]
        if schema.get("description"):
            lines += [" ".join(schema["description"].split()), ""]
        required = set(schema.get("required", []))
        lines += ["| field | type | required | default | what |", "|---|---|---|---|---|"]
        for field, prop in schema["properties"].items():
            default = _code(prop["default"]) if "default" in prop else ""
            lines.append(
                f"| `{field}` | {_cell(_schema_type(prop))} | {'yes' if field in required else 'no'} | "
                f"{_cell(default)} | {_cell(prop.get('description', ''))} |"
            )
    return "\n".join(lines)


def _schema_link(name: str) -> str:
    return f"[{name}](#{name.lower()})" if re.fullmatch(r"[A-Za-z]+", name) else name


# --- settings and configs --------------------------------------------------------------------------------------


def _type_name(info: FieldInfo) -> str:
    annotation = info.annotation
    text = getattr(annotation, "__name__", None) if getattr(annotation, "__args__", None) is None else None
    return text or str(annotation).replace("typing.", "").replace("pathlib.", "")


def _field_default(info: FieldInfo) -> str:
    if info.default is PydanticUndefined:
        return "required" if info.default_factory is None else ""
    if isinstance(info.default, BaseModel):
        return ""
    return _code(info.default)


def settings_markdown() -> str:
    from service.settings import ENV_VARS, Settings

    lines = ["| variable | field | type | default | what |", "|---|---|---|---|---|"]
    for name, variable in ENV_VARS.items():
        info = Settings.model_fields[name]
        lines.append(
            f"| `{variable}` | `{name}` | {_cell(_type_name(info))} | {_cell(_field_default(info))} | "
            f"{_cell(info.description or '')} |"
        )
    return "\n".join(lines)


def config_rows(model: type[BaseModel], prefix: str = "") -> Iterator[str]:
    """Table rows of a pydantic config, nested configs flattened into dotted names (``satr.enabled``)."""
    for name, info in model.model_fields.items():
        annotation = info.annotation
        if isinstance(annotation, type) and issubclass(annotation, BaseModel):
            yield from config_rows(annotation, f"{prefix}{name}.")
            continue
        yield (
            f"| `{prefix}{name}` | {_cell(_type_name(info))} | {_cell(_field_default(info))} | "
            f"{_cell(info.description or '')} |"
        )


def config_table(model: type[BaseModel]) -> str:
    return "\n".join(["| field | type | default | what |", "|---|---|---|---|", *config_rows(model)])


def _options(overrides: dict[str, Any], prefix: str = "") -> Iterator[str]:
    for key, value in overrides.items():
        if isinstance(value, dict):
            yield from _options(value, f"{prefix}{key}.")
        else:
            yield f"{prefix}{key}={str(value).lower() if isinstance(value, bool) else value}"


def labelers_markdown() -> str:
    from pipeline.labeler.base import LABELERS, labeler_config
    from pipeline.labeler.caesar import ABLATIONS

    labeler_config("caesar")  # loads the built-in labelers into the registry
    lines = ["## Ablation switches", "", "Each row of the paper's Table 3 is one change of the `caesar` labeler's "
             "config (`caesar label-pair --option KEY=VALUE`, a job's `labeler_options`):", "",
             "| row | options |", "|---|---|"]  # fmt: skip
    for row, overrides in ABLATIONS.items():
        options = ", ".join(f"`{option}`" for option in _options(overrides)) or "(the defaults)"
        lines.append(f"| {_cell(row)} | {options} |")
    for name, factory in sorted(LABELERS.items()):
        config_type = factory.config_type
        lines += ["", f"## Labeler `{name}` ({config_type.__name__})", ""]
        if config_type.__doc__:
            lines += [" ".join(config_type.__doc__.split()), ""]
        lines.append(config_table(config_type))
    return "\n".join(lines)


def trainer_markdown() -> str:
    from pipeline.student.loop import LoopConfig

    doc = " ".join((LoopConfig.__doc__ or "").split())
    lines = ["## The loop and the student (LoopConfig)", ""] + ([doc, ""] if doc else [])
    lines.append(config_table(LoopConfig))
    return "\n".join(lines)


GENERATORS: dict[str, Callable[[], str]] = {
    "cli": cli_markdown,
    "rest-api": api_markdown,
    "settings": settings_markdown,
    "labelers": labelers_markdown,
    "trainer": trainer_markdown,
}


def fill(markdown: str, where: str) -> str:
    """``markdown`` with each marker replaced by its generated text."""

    def generated(match: re.Match[str]) -> str:
        name = match["name"]
        if name not in GENERATORS:
            raise ValueError(f"{where}: unknown generated block {name!r} (known: {', '.join(GENERATORS)})")
        return GENERATORS[name]()

    return MARKER.sub(generated, markdown)


def on_page_markdown(markdown: str, page: Any, **_: Any) -> str:
    """MkDocs' event: fill the page's markers."""
    return fill(markdown, page.file.src_uri)


if __name__ == "__main__":
    print(GENERATORS[sys.argv[1]]())
