"""benchmarks/render.py: blocks filled from result files, --check on stale blocks, clear errors on bad references."""

from __future__ import annotations

import importlib.util
import json
import sys
from pathlib import Path

import pytest

REPO_ROOT = Path(__file__).resolve().parents[2]
_spec = importlib.util.spec_from_file_location("render", REPO_ROOT / "benchmarks" / "render.py")
assert _spec is not None and _spec.loader is not None
render = importlib.util.module_from_spec(_spec)
sys.modules["render"] = render  # dataclasses look their module up while the class is made
_spec.loader.exec_module(render)

RECORD = {
    "benchmark": "bench_x",
    "command": "python3.11 benchmarks/bench_x.py --repeats 3 --json /tmp/elsewhere/bench_x.json",
    "date": "2026-12-24T03:00:00+00:00",
    "code": {"commit": "0123456789abcdef0123456789abcdef01234567", "dirty": False},
    "machine": {"cpu": "Some CPU 9000", "cores": 2, "load_before": [1.5, 1.0, 0.5], "load_after": [2.25, 1.0, 0.5]},
    "settings": {"repeats": 3},
    "figures": {
        "per_size": [
            {"size": 10, "wall s": 1.25, "note": None, "ok": True},
            {"size": 20, "wall s": 2.5, "note": "a|b", "ok": False},
            {"size": 30, "wall s": float("nan"), "note": ["x", 1], "ok": True},
        ],
        "scalar": 3.0,
    },
}
PAGE = "# Page\n\nBefore.\n\n<!-- render: results/bench_x.json#per_size -->\n<!-- /render -->\n\nAfter.\n"


@pytest.fixture
def repo(tmp_path: Path) -> Path:
    (tmp_path / "results").mkdir()
    (tmp_path / "results" / "bench_x.json").write_text(json.dumps(RECORD))
    (tmp_path / "docs").mkdir()
    (tmp_path / "docs" / "page.md").write_text(PAGE)
    (tmp_path / "README.md").write_text("# Readme\n")
    return tmp_path


def test_render_fills_the_table_and_footer(repo: Path) -> None:
    assert render.main(["--root", str(repo)]) == 0
    text = (repo / "docs" / "page.md").read_text()
    assert text.startswith("# Page\n\nBefore.\n\n<!-- render: results/bench_x.json#per_size -->\n")
    assert text.endswith("<!-- /render -->\n\nAfter.\n")
    table = "| size | wall s | note | ok |\n|---|---|---|---|\n| 10 | 1.25 | - | yes |\n| 20 | 2.5 | a\\|b | no |"
    assert table + "\n| 30 | - | x, 1 | yes |" in text
    footer = text.split("<sub>")[1].split("</sub>")[0]
    assert "2026-12-24" in footer and "commit 0123456" in footer and "Some CPU 9000, 2 cores" in footer
    assert "load 1.5 before, 2.25 after" in footer
    assert "`python benchmarks/bench_x.py --repeats 3`" in footer  # the --json path of the run's machine is left out


def test_round_trip_is_stable_and_check_passes(repo: Path) -> None:
    assert render.main(["--root", str(repo)]) == 0
    once = (repo / "docs" / "page.md").read_text()
    assert render.main(["--root", str(repo)]) == 0
    assert (repo / "docs" / "page.md").read_text() == once
    assert render.main(["--root", str(repo), "--check"]) == 0


def test_check_names_the_block_that_drifted(repo: Path, capsys: pytest.CaptureFixture[str]) -> None:
    assert render.main(["--root", str(repo)]) == 0
    changed = json.loads(json.dumps(RECORD))
    changed["figures"]["per_size"][1]["wall s"] = 2.75
    (repo / "results" / "bench_x.json").write_text(json.dumps(changed))
    before = (repo / "docs" / "page.md").read_text()
    assert render.main(["--root", str(repo), "--check"]) == 1
    assert "docs/page.md:5: block results/bench_x.json#per_size differs" in capsys.readouterr().err
    assert (repo / "docs" / "page.md").read_text() == before  # --check changes nothing


def test_an_unrendered_block_fails_the_check(repo: Path) -> None:
    assert render.main(["--root", str(repo), "--check"]) == 1


def test_columns_and_rows_options(repo: Path) -> None:
    (repo / "docs" / "page.md").write_text(
        "<!-- render: results/bench_x.json#per_size | columns: size; wall s=seconds | rows: 20 -->\n<!-- /render -->\n"
    )
    assert render.main(["--root", str(repo)]) == 0
    text = (repo / "docs" / "page.md").read_text()
    assert "| size | seconds |\n|---|---|\n| 20 | 2.5 |\n\n<sub>" in text


@pytest.mark.parametrize(
    ("block", "message"),
    [
        ("results/missing.json#per_size", "docs/page.md:1: result file results/missing.json does not exist"),
        ("results/bench_x.json#nope", "has no figures key 'nope' (keys: per_size, scalar)"),
        ("results/bench_x.json#scalar", "results/bench_x.json#scalar is not a non-empty list of rows"),
        ("results/bench_x.json", "is not PATH#KEY"),
        ("results/bench_x.json#per_size | columns: size; speed", "has no columns ['speed']"),
        ("results/bench_x.json#per_size | rows: 40", "has no rows ['40'] in column 'size'"),
        ("results/bench_x.json#per_size | sort: size", "unknown option 'sort'"),
    ],
)
def test_bad_references_are_clear_errors(
    repo: Path, capsys: pytest.CaptureFixture[str], block: str, message: str
) -> None:
    (repo / "docs" / "page.md").write_text(f"<!-- render: {block} -->\n<!-- /render -->\n")
    assert render.main(["--root", str(repo)]) == 2
    assert message in capsys.readouterr().err
    assert (repo / "docs" / "page.md").read_text() == f"<!-- render: {block} -->\n<!-- /render -->\n"


def test_a_block_without_its_closing_line_is_an_error(repo: Path, capsys: pytest.CaptureFixture[str]) -> None:
    (repo / "docs" / "page.md").write_text("<!-- render: results/bench_x.json#per_size -->\nno end\n")
    assert render.main(["--root", str(repo)]) == 2
    assert "without their <!-- /render --> line" in capsys.readouterr().err


def test_blocks_inside_fenced_code_are_examples(repo: Path) -> None:
    page = "Syntax:\n\n```markdown\n<!-- render: results/missing.json#rows -->\n<!-- /render -->\n```\n"
    (repo / "docs" / "page.md").write_text(page)
    assert render.main(["--root", str(repo), "--check"]) == 0
    assert (repo / "docs" / "page.md").read_text() == page


def test_the_repository_pages_are_rendered() -> None:
    """Every block in README.md and docs/ matches its committed result file."""
    assert render.main(["--check"]) == 0
