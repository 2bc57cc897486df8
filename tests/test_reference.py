"""The formats reference is generated from the declarations, and stays in step with them."""

from __future__ import annotations

import subprocess
import sys

import pytest

from platoon.core.config import SCHEMA, TOP_LEVEL
from platoon.deploy.reference import render
from tests.conftest import REPO

FORMATS = REPO / "docs" / "formats.md"


def test_the_committed_reference_is_what_the_declarations_give():
    # On a failure: python -m platoon.deploy.reference docs/formats.md
    assert render(FORMATS.read_text()) == FORMATS.read_text()


@pytest.mark.parametrize(("section", "keys"), [("(top)", TOP_LEVEL), *SCHEMA.items()])
def test_every_config_key_says_what_it_means(section, keys):
    assert all(key.doc for key in keys.values()), [name for name, key in keys.items() if not key.doc]


def test_a_stale_reference_is_caught_by_check(tmp_path):
    stale = tmp_path / "formats.md"
    stale.write_text(FORMATS.read_text().replace("sampling interval", "sample time"))
    command = [sys.executable, "-m", "platoon.deploy.reference", str(stale), "--check"]
    assert subprocess.run(command, check=False).returncode == 1
    subprocess.run(command[:-1], check=True)  # rewriting it makes it current again
    assert subprocess.run(command, check=False).returncode == 0


def test_markers_that_are_missing_are_a_clear_error(tmp_path):
    broken = tmp_path / "formats.md"
    broken.write_text("# no tables here\n")
    done = subprocess.run(
        [sys.executable, "-m", "platoon.deploy.reference", str(broken)],
        capture_output=True,
        text=True,
        check=False,
    )
    assert (
        done.returncode == 2
        and "no <!-- generated: config -->" in done.stderr
        and "Traceback" not in done.stderr
    )
