"""The README stays true: each of its Python blocks runs as copied, alone, and the docs' tables
and links match the code and the files."""

from __future__ import annotations

import re
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
README = ROOT / "README.md"
CLI_DOC = ROOT / "docs" / "cli.md"
BLOCKS = re.findall(r"```python\n(.*?)```", README.read_text(), flags=re.S)


def test_the_readme_has_python_blocks() -> None:
    assert len(BLOCKS) >= 2
    # the README's Theorem 2 check is among them
    assert any("# Theorem 2: Q*_{J*Q} = Q" in block for block in BLOCKS)


@pytest.mark.parametrize("index", range(len(BLOCKS)))
def test_each_readme_python_block_runs_alone(index: int) -> None:
    # a fresh namespace per block: a reader copies one block, not the page; the blocks' own
    # assertions run (an AssertionError fails the test)
    namespace: dict[str, object] = {"__name__": "__main__"}
    exec(compile(BLOCKS[index], f"{README}:block{index}", "exec"), namespace)  # noqa: S102


def test_the_readme_is_a_short_page() -> None:
    assert len(README.read_text().splitlines()) <= 300


def test_cli_doc_tensorboard_table_lists_every_tag() -> None:
    from lfd_torch.logging import TAGS

    text = CLI_DOC.read_text().replace("\\|", "|")  # pipes are escaped in the table
    for tag, meaning in TAGS.items():
        assert f"| `{tag}` | {meaning} |" in text, tag


def _markdown_files() -> list[Path]:
    return [README, *sorted((ROOT / "docs").glob("*.md"))]


def _anchors(page: Path) -> set[str]:
    """GitHub's heading anchors: lower case, punctuation dropped, spaces to hyphens."""
    text = re.sub(r"```.*?```", "", page.read_text(), flags=re.S)
    headings = re.findall(r"^#+ (.+)$", text, flags=re.M)
    return {re.sub(r"[^\w\- ]", "", h.strip().lower()).replace(" ", "-") for h in headings}


@pytest.mark.parametrize("page", _markdown_files(), ids=lambda p: p.relative_to(ROOT).as_posix())
def test_relative_links_resolve(page: Path) -> None:
    text = re.sub(r"```.*?```", "", page.read_text(), flags=re.S)  # links in code are not links
    for target in re.findall(r"\]\(([^)\s]+)\)", text):
        if re.match(r"[a-z]+:", target):
            continue  # external
        path, _, anchor = target.partition("#")
        linked = page.parent / path if path else page
        assert linked.exists(), f"{page.name}: {target}"
        if anchor and linked.suffix == ".md":
            assert anchor in _anchors(linked), f"{page.name}: {target}"
