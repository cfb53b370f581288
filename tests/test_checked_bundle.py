"""The stages' file checks in the checker process (issue 17, item 7): they run in another
process, never in the caller's (which must not load pycolmap and its native crash handler),
and a check that kills its process is a problem report, not a crash of the caller."""

from __future__ import annotations

import os
from pathlib import Path

import pytest

from relight.pipeline.bundle import BundleError
from relight.pipeline.checked_bundle import deep_check, open_checked_bundle, shutdown_checker
from tests.test_engine import write_toy_bundle

PLUGINS = ("tests.toy_stages", "tests.test_service_plugin")


@pytest.fixture
def marker(tmp_path: Path, monkeypatch: pytest.MonkeyPatch):
    path = tmp_path / "checked.txt"
    monkeypatch.setenv("TOY_CHECK_MARKER", str(path))  # the checker is spawned after this
    shutdown_checker()
    yield path
    shutdown_checker()


def test_checks_run_in_another_process(tmp_path: Path, marker: Path) -> None:
    bundle = write_toy_bundle(tmp_path / "b")
    opened = open_checked_bundle(bundle, plugins=PLUGINS)
    assert opened.manifest.views[0].name == "view0"
    pids = {int(p) for p in marker.read_text().split()}
    assert pids and os.getpid() not in pids


def test_a_check_that_kills_its_process_is_a_problem_and_the_next_bundle_is_checked(
    tmp_path: Path, marker: Path
) -> None:
    hostile = write_toy_bundle(tmp_path / "hostile")
    (hostile / "crash-the-checker").write_text("")
    problems = deep_check(hostile, plugins=PLUGINS)
    assert [p.where for p in problems] == ["bundle"]
    assert "crashed" in problems[0].message and str(tmp_path) not in problems[0].message
    with pytest.raises(BundleError):
        open_checked_bundle(hostile, plugins=PLUGINS)
    fine = write_toy_bundle(tmp_path / "fine")
    assert deep_check(fine, plugins=PLUGINS) == []
