"""Fill the docs' figure blocks from the benchmarks' result files; ``--check`` fails where a block is stale.

A block names a result file (relative to the repository root) and a key of its ``figures`` that holds a table, a
list of rows with the same keys in column order:

    <!-- render: benchmarks/results/bench_scan_cache.json#scans -->
    <!-- /render -->

Options follow the reference after `` | ``, each ``name: value`` with ``;`` between list items:

    <!-- render: benchmarks/results/bench_labeler.json#rows | columns: row; tIR %; s/pair=s per pair | rows: CAESAR -->

``columns`` picks and orders columns (``key=label`` renames one), ``rows`` keeps the rows whose first column is
listed. The renderer writes the Markdown table between the markers and a footer naming the file, the command,
the date, the commit and the machine (CPU, cores, load average before and after the run).

    python benchmarks/render.py            # README.md and docs/**/*.md, in place
    python benchmarks/render.py --check    # exit 1 naming each block that differs from its file
"""

from __future__ import annotations

import argparse
import json
import re
import shlex
import sys
from dataclasses import dataclass
from pathlib import Path
from typing import Any

REPO_ROOT = Path(__file__).resolve().parents[1]
BLOCK = re.compile(r"<!-- render: (?P<spec>.*?) -->\n(?P<body>.*?)<!-- /render -->", re.DOTALL)
OPENING = re.compile(r"<!-- render: ")
FENCE = re.compile(r"^(```|~~~).*?^\1", re.DOTALL | re.MULTILINE)  # blocks shown as examples inside code


class RenderError(Exception):
    """A block that cannot be rendered: where it is and why."""


@dataclass(frozen=True)
class Block:
    """A parsed block reference: the result file, the figures key and the options."""

    path: str
    key: str
    columns: tuple[tuple[str, str], ...] | None = None
    rows: tuple[str, ...] | None = None

    @classmethod
    def parse(cls, spec: str, where: str) -> Block:
        reference, *options = (part.strip() for part in spec.split(" | "))
        path, sep, key = reference.partition("#")
        if not sep or not path or not key:
            raise RenderError(f"{where}: block reference {reference!r} is not PATH#KEY")
        columns: tuple[tuple[str, str], ...] | None = None
        rows: tuple[str, ...] | None = None
        for option in options:
            name, sep, value = option.partition(":")
            items = tuple(item.strip() for item in value.split(";") if item.strip())
            if not sep or not items:
                raise RenderError(f"{where}: option {option!r} is not 'name: value; value'")
            if name.strip() == "columns":
                pairs = [item.partition("=") for item in items]
                columns = tuple((key.strip(), label.strip() or key.strip()) for key, _, label in pairs)
            elif name.strip() == "rows":
                rows = items
            else:
                raise RenderError(f"{where}: unknown option {name.strip()!r} (known: columns, rows)")
        return cls(path, key, columns, rows)

    @property
    def name(self) -> str:
        return f"{self.path}#{self.key}"


def _cell(value: Any) -> str:
    if value is None or (isinstance(value, float) and value != value):  # no value, or NaN (not measured)
        return "-"
    if isinstance(value, bool):
        return "yes" if value else "no"
    if isinstance(value, list):
        return ", ".join(_cell(item) for item in value)
    return str(value).replace("|", "\\|")


def _command(record: dict[str, Any]) -> str:
    """The run's command without its ``--json PATH`` (a path on the machine that ran it)."""
    words = shlex.split(record.get("command", ""))
    kept = []
    skip = False
    for word in words:
        if skip:
            skip = False
            continue
        if word == "--json":
            skip = True
            continue
        if word.startswith("--json="):
            continue
        kept.append(word)
    if kept and Path(kept[0]).name.startswith("python"):
        kept[0] = "python"
    return shlex.join(kept)


def footer(record: dict[str, Any], path: str) -> str:
    """Where the table comes from: file, command, date, commit, machine and its load."""
    machine = record.get("machine", {})
    code = record.get("code", {})
    commit = (code.get("commit") or "unknown")[:7] + (", uncommitted changes" if code.get("dirty") else "")
    before, after = machine.get("load_before"), machine.get("load_after")
    load = f"load {before[0]} before, {after[0]} after" if before and after else "load not recorded"
    date = str(record.get("date", "undated"))[:10]
    return (
        f"<sub>`{path}` from `{_command(record)}` on {date}, commit {commit}; "
        f"{machine.get('cpu', 'unknown CPU')}, {machine.get('cores', '?')} cores, {load} "
        "(1-minute averages)</sub>"
    )


def table(block: Block, record: dict[str, Any], where: str) -> str:
    """The Markdown table of ``block`` from its result file's record."""
    figures = record.get("figures", {})
    if block.key not in figures:
        raise RenderError(f"{where}: {block.path} has no figures key {block.key!r} (keys: {', '.join(figures)})")
    rows = figures[block.key]
    if not isinstance(rows, list) or not rows or not all(isinstance(row, dict) for row in rows):
        raise RenderError(f"{where}: {block.name} is not a non-empty list of rows")
    keys = list(rows[0])
    if block.rows is not None:
        wanted = set(block.rows)
        missing = wanted - {str(row[keys[0]]) for row in rows}
        if missing:
            raise RenderError(f"{where}: {block.name} has no rows {sorted(missing)} in column {keys[0]!r}")
        rows = [row for row in rows if str(row[keys[0]]) in wanted]
    columns = block.columns or tuple((key, key) for key in keys)
    unknown = [key for key, _ in columns if key not in keys]
    if unknown:
        raise RenderError(f"{where}: {block.name} has no columns {unknown} (columns: {', '.join(keys)})")
    lines = ["| " + " | ".join(_cell(label) for _, label in columns) + " |", "|" + "---|" * len(columns)]
    lines += ["| " + " | ".join(_cell(row.get(key)) for key, _ in columns) + " |" for row in rows]
    return "\n".join(lines)


def blocks(text: str) -> list[re.Match[str]]:
    """The render blocks of a page, leaving out those inside fenced code."""
    fences = [match.span() for match in FENCE.finditer(text)]
    return [m for m in BLOCK.finditer(text) if not any(start <= m.start() < end for start, end in fences)]


def render_text(text: str, source: str, root: Path) -> str:
    """``text`` with every block filled from its result file; ``source`` names the file in errors."""
    out, last = [], 0
    found = blocks(text)
    for match in found:
        line = text.count("\n", 0, match.start()) + 1
        where = f"{source}:{line}"
        block = Block.parse(match["spec"], where)
        result_path = root / block.path
        if not result_path.is_file():
            raise RenderError(f"{where}: result file {block.path} does not exist")
        try:
            record = json.loads(result_path.read_text())
        except json.JSONDecodeError as error:
            raise RenderError(f"{where}: result file {block.path} is not JSON ({error})") from error
        body = f"{table(block, record, where)}\n\n{footer(record, block.path)}\n"
        out += [text[last : match.start("body")], body]
        last = match.end("body")
    unclosed = len(OPENING.findall(FENCE.sub("", text))) - len(found)
    if unclosed:
        raise RenderError(f"{source}: {unclosed} render block(s) without their <!-- /render --> line")
    return "".join(out) + text[last:]


def pages(root: Path) -> list[Path]:
    """README.md and every Markdown page under docs/."""
    found = [root / "README.md"] if (root / "README.md").is_file() else []
    return found + sorted((root / "docs").rglob("*.md"))


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--check", action="store_true", help="change nothing; exit 1 naming each stale block")
    parser.add_argument("--root", type=Path, default=REPO_ROOT, help="repository root (default: this one)")
    parser.add_argument("files", nargs="*", type=Path, help="pages to render (default: README.md and docs/**/*.md)")
    args = parser.parse_args(argv)
    root = args.root.resolve()
    stale = []
    try:
        for page in [path.resolve() for path in args.files] or pages(root):
            source = str(page.relative_to(root)) if page.is_relative_to(root) else str(page)
            text = page.read_text()
            rendered = render_text(text, source, root)
            if rendered == text:
                continue
            if args.check:
                for old, new in zip(blocks(text), blocks(rendered), strict=True):
                    if old["body"] != new["body"]:
                        line = text.count("\n", 0, old.start()) + 1
                        stale.append(f"{source}:{line}: block {Block.parse(old['spec'], source).name} differs")
            else:
                page.write_text(rendered)
                print(f"rendered {source}")
    except RenderError as error:
        print(f"render: {error}", file=sys.stderr)
        return 2
    for message in stale:
        print(f"render --check: {message} from its result file (run python benchmarks/render.py)", file=sys.stderr)
    return 1 if stale else 0


if __name__ == "__main__":
    sys.exit(main())
