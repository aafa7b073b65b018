"""The README's Python blocks run as written, in order, in one namespace (the README stays true)."""

from __future__ import annotations

import re
from pathlib import Path

README = Path(__file__).resolve().parents[1] / "README.md"


def test_readme_python_blocks_run() -> None:
    blocks = re.findall(r"```python\n(.*?)```", README.read_text(), flags=re.S)
    assert len(blocks) >= 2
    namespace: dict[str, object] = {}
    for block in blocks:
        exec(compile(block, str(README), "exec"), namespace)  # noqa: S102
    # the blocks' own assertions ran (an AssertionError would have failed the exec): the
    # README's Theorem 2 check is among them
    assert any("# Theorem 2: Q*_{J*Q} = Q" in block for block in blocks)


def test_readme_tensorboard_table_lists_every_tag() -> None:
    from lfd_torch.logging import TAGS

    text = README.read_text().replace("\\|", "|")  # pipes are escaped in the table
    for tag, meaning in TAGS.items():
        assert f"| `{tag}` | {meaning} |" in text, tag
