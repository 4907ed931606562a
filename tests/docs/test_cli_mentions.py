"""Every `caesar` command and option that README.md and docs/ mention exists in the CLI (so docs and --help agree)."""

from __future__ import annotations

import re
import shlex
from pathlib import Path
from typing import Any

import pytest
import typer.main

from service.cli import app

REPO_ROOT = Path(__file__).resolve().parents[2]
FENCE = re.compile(r"^```[^\n]*\n(.*?)^```", re.DOTALL | re.MULTILINE)
INLINE = re.compile(r"(?<!`)`(caesar(?: [^`]*)?)`(?!`)")
SEPARATORS = re.compile(r"\s(?:\|\||&&|;|\|)\s|\$\(|`")


def pages() -> list[Path]:
    return [REPO_ROOT / "README.md", *sorted((REPO_ROOT / "docs").rglob("*.md"))]


def invocations(text: str) -> list[str]:
    """The `caesar ...` command lines of a page: in fenced code (continuation lines joined) and in inline code."""
    found = []
    for block in FENCE.findall(text):
        joined = re.sub(r"\s*\\\n\s*", " ", block)
        for line in joined.splitlines():
            line = re.sub(r"(^|\s)#.*$", "", line)  # shell comments
            for part in SEPARATORS.split(line):
                words = part.strip().removeprefix("$ ").strip()
                match = re.search(r"(?:^|\s|/)(caesar(?:\s.*)?)$", words)
                if match and not words.startswith(("import ", "from ", "pip ")):
                    found.append(match.group(1))
    prose = FENCE.sub("", text)
    found += INLINE.findall(prose)
    return found


def _command_tree() -> Any:
    return typer.main.get_command(app)


def problems_of(line: str, root: Any) -> list[str]:
    """What in one `caesar ...` line the CLI does not have: an unknown command or an unknown option."""
    try:
        words = shlex.split(line)
    except ValueError:
        words = line.split()
    command, path, rest = root, ["caesar"], words[1:]
    if rest and rest[0].endswith(":"):  # a line the CLI prints (`caesar pairs: Invalid value ...`), not a command
        return []
    while rest and hasattr(command, "commands"):
        word = rest[0]
        if word.startswith("-"):
            if word not in _options_of(command):
                break
            rest = rest[1:]  # a group's own option before its command (`caesar --debug pairs ...`)
            continue
        if word.isupper() or word in ("...", "COMMAND"):  # a placeholder (`caesar COMMAND --help`)
            return []
        if word not in command.commands:
            known = ", ".join(sorted(command.commands))
            return [f"{line!r}: `{' '.join(path)}` has no command {word!r} (has: {known})"]
        command, path, rest = command.commands[word], [*path, word], rest[1:]
    options = _options_of(command)
    out = []
    for word in rest:
        option = word.strip("[]()").split("=", 1)[0]
        if re.fullmatch(r"--?[A-Za-z][\w-]*", option) and option not in options:
            out.append(f"{line!r}: `{' '.join(path)}` has no option {option}")
    return out


def _options_of(command: Any) -> set[str]:
    options = {"--help"}
    for param in command.params:
        options.update(getattr(param, "opts", []))
        options.update(getattr(param, "secondary_opts", []))
    return options


def test_the_checker_finds_an_unknown_command_and_option() -> None:
    text = (
        "Run `caesar label --local --no-such-option 3` or\n\n```bash\ncaesar frobnicate --x\n"
        "caesar store stats runs/s \\\n  --epoch 0 --bogus   # a comment --ignored\n```\n"
    )
    lines = invocations(text)
    assert lines == ["caesar frobnicate --x", "caesar store stats runs/s --epoch 0 --bogus", "caesar label --local "
                     "--no-such-option 3"]  # fmt: skip
    found = [problem for line in lines for problem in problems_of(line, _command_tree())]
    assert len(found) == 3
    assert "has no command 'frobnicate'" in found[0]
    assert "`caesar store stats` has no option --bogus" in found[1]
    assert "`caesar label` has no option --no-such-option" in found[2]
    tree = _command_tree()
    assert problems_of("caesar --debug pairs --dataset folder --root x", tree) == []  # the root's own option
    assert "`caesar pairs` has no option --bogus" in problems_of("caesar --debug pairs --bogus", tree)[0]
    assert problems_of("caesar pairs: Invalid value for --root: no such folder", tree) == []  # printed output


@pytest.mark.parametrize("page", pages(), ids=lambda page: str(page.relative_to(REPO_ROOT)))
def test_every_mentioned_command_and_option_exists(page: Path) -> None:
    root = _command_tree()
    found = [problem for line in invocations(page.read_text()) for problem in problems_of(line, root)]
    assert not found, "\n".join(found)
