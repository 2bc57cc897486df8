"""The README says what the product does now: its tables come from the committed results, no diary."""

from __future__ import annotations

import re

import pytest

from benchmarks.report import FILES, render
from tests.conftest import REPO

README = REPO / "README.md"


@pytest.mark.parametrize("path", FILES, ids=lambda path: path.name)
def test_every_generated_table_is_what_the_committed_results_give(path):
    # On a failure, after a benchmark run: python benchmarks/report.py
    assert render(path.read_text()) == path.read_text()


def test_the_readme_holds_tables_of_every_kind_it_promises():
    text = README.read_text()
    for name in ("paper", "accuracy", "scale", "monitor"):
        assert f"<!-- generated: {name} -->" in text


def test_the_readme_is_a_users_page_not_a_diary():
    text = README.read_text()
    assert len(text.splitlines()) <= 190  # the issue asked for about 180; the tables take 60
    months = "January|February|March|April|May|June|July|August|September|October|November|December"
    assert not re.search(rf"\b\d{{1,2}} ({months})\b|\b({months}) \d{{1,2}}\b|\b20\d\d-\d\d-\d\d\b", text)
    assert not re.search(r"\b(?=[0-9a-f]*\d)(?=[0-9a-f]*[a-f])[0-9a-f]{7,40}\b", text)  # no commit hashes
    assert not re.search(r"\bstop \d+\b", text)
