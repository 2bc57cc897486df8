"""requirements.lock pins what the project runs on: every dependency, at the version installed here."""

from __future__ import annotations

import importlib.metadata
import re

from packaging.requirements import Requirement
from packaging.utils import canonicalize_name

from tests.conftest import REPO

#: What a virtual environment brings itself; pip freeze leaves them out.
BOOTSTRAP = {"pip", "setuptools", "wheel"}


def _locked() -> dict[str, str]:
    pins = {}
    for line in (REPO / "requirements.lock").read_text().splitlines():
        if line and not line.startswith("#"):
            name, version = re.fullmatch(r"([A-Za-z0-9_.-]+)==(\S+)", line).groups()
            pins[canonicalize_name(name)] = version
    return pins


def _needed(distribution: str, extras: frozenset[str] = frozenset()) -> set[str]:
    """``distribution``'s requirements with the given extras, and theirs, as installed here."""
    seen, todo = set(), [(distribution, extras)]
    while todo:
        name, wanted = todo.pop()
        for text in importlib.metadata.requires(name) or []:
            requirement = Requirement(text)
            if requirement.marker and not any(
                requirement.marker.evaluate({"extra": extra}) for extra in (wanted or {""})
            ):
                continue
            key = canonicalize_name(requirement.name)
            if key not in seen:
                seen.add(key)
                todo.append((requirement.name, frozenset(requirement.extras)))
    return seen


def test_every_dependency_of_the_project_and_its_tests_is_locked_at_the_installed_version():
    pins = _locked()
    needed = _needed("platoon-observer", frozenset({"dev"})) - BOOTSTRAP
    assert needed - set(pins) == set(), "run scripts/lock.sh"
    for name in needed:
        assert importlib.metadata.version(name) == pins[name], name
