"""The skip predicates: a test is skipped exactly when what it needs is missing."""

from __future__ import annotations

import pytest

from tests.system import missing_window_libraries, vulkan_driver


@pytest.mark.parametrize(
    ("files", "expected"),
    [
        ([], False),  # an empty directory: no driver
        (["README"], False),  # something, but no manifest
        (["lvp_icd.x86_64.json"], True),
    ],
)
def test_a_vulkan_driver_is_a_manifest_in_an_icd_directory(tmp_path, files, expected):
    icd = tmp_path / "icd.d"
    icd.mkdir()
    for name in files:
        (icd / name).write_text("{}")
    assert vulkan_driver([icd], loader=None) is expected


def test_missing_icd_directories_mean_no_driver(tmp_path):
    assert vulkan_driver([tmp_path / "absent", tmp_path / "also-absent"], loader=None) is False


def test_no_loader_library_means_no_driver(tmp_path):
    (tmp_path / "lvp_icd.x86_64.json").write_text("{}")
    assert vulkan_driver([tmp_path], loader="no-such-vulkan-loader-anywhere") is False


def test_a_window_library_the_loader_cannot_find_is_named():
    assert missing_window_libraries(["c", "no-such-x-library"]) == ["no-such-x-library"]
