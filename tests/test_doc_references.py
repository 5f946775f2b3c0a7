"""The tests that SECURITY.md and docs/ cite as evidence exist: a renamed or deleted test cannot leave a claim
standing on nothing."""

from __future__ import annotations

import re

import pytest

from tests.helpers.tiny import ROOT

DOCS = sorted([ROOT / "SECURITY.md", ROOT / "README.md", *(ROOT / "docs").glob("*.md")])
CITED = re.compile(r"(?:[\w/]+/)?(test_\w+)\.py::(test_\w+)")  # [dir/]test_file.py::test_name
BARE = re.compile(r"`(test_\w+)`")  # a test named alone, in a table whose file is given once


def defined() -> dict[str, set[str]]:
    """Test module name -> the test functions it defines (plain and async)."""
    found: dict[str, set[str]] = {}
    for path in (ROOT / "tests").rglob("test_*.py"):
        names = set(re.findall(r"^(?:async )?def (test_\w+)", path.read_text(), flags=re.M))
        found.setdefault(path.stem, set()).update(names)
    return found


@pytest.mark.parametrize("doc", DOCS, ids=lambda p: p.name)
def test_every_cited_test_exists(doc):
    tests, text = defined(), doc.read_text()
    everywhere = set().union(*tests.values())
    missing = [f"{m}.py::{t}" for m, t in CITED.findall(text) if t not in tests.get(m, set())]
    missing += [t for t in BARE.findall(text) if t not in everywhere]
    assert missing == [], f"{doc.name} cites tests that do not exist: {missing}"


def test_the_check_sees_a_missing_test():
    assert CITED.findall("`test_faults.py::test_gone`") == [("test_faults", "test_gone")]
    assert "test_gone" not in defined()["test_faults"]
