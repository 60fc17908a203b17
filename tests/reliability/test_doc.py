"""RELIABILITY.md names a test for every fault: each name it gives must exist."""

from __future__ import annotations

import ast
import pathlib
import re

HERE = pathlib.Path(__file__).parent
DOC = HERE.parent.parent / "RELIABILITY.md"


def _tests_in(path: pathlib.Path) -> set[str]:
    tree = ast.parse(path.read_text())
    return {
        node.name
        for node in tree.body
        if isinstance(node, ast.FunctionDef | ast.AsyncFunctionDef) and node.name.startswith("test")
    }


def test_every_test_named_in_reliability_md_exists():
    named = re.findall(r"`((?:\.\./\w+/)?test_\w+\.py)::(test_\w+)", DOC.read_text())
    assert len(named) >= 15  # the fault table
    missing = [
        f"{file}::{test}"
        for file, test in named
        if not (HERE / file).exists() or test not in _tests_in(HERE / file)
    ]
    assert not missing, missing
