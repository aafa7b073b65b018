"""The repository's scripts as modules, for the tests that call their functions, and the
comparison key of sweep records."""

from __future__ import annotations

import importlib.util
import json
import sys
from pathlib import Path
from types import ModuleType

ROOT = Path(__file__).resolve().parents[1]


def load_script(name: str) -> ModuleType:
    """``scripts/{name}.py`` imported as the module ``name``."""
    spec = importlib.util.spec_from_file_location(name, ROOT / "scripts" / f"{name}.py")
    assert spec is not None and spec.loader is not None
    module = importlib.util.module_from_spec(spec)
    sys.modules[name] = module  # dataclasses resolve their module by name
    spec.loader.exec_module(module)
    return module


def record_rows(path: Path) -> dict:
    """A ``results.jsonl``'s records by (figure, Garnet, data set, algorithm, H_E), without
    their ``seconds`` (the one field that is not the computation's)."""
    out = {}
    for line in path.read_text().splitlines():
        r = json.loads(line)
        r.pop("seconds")
        out[(r["figure"], r["garnet"], r["dataset"], r["algo"], r["H_E"])] = r
    return out
