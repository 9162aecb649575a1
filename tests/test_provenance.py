"""Provenance names the code that ran: its own checkout's commit, an explicit one for an unpacked tree, and
never the commit of a repository that merely encloses the tree."""

from __future__ import annotations

import shutil
import subprocess

import pytest

from jaxnav import provenance

pytestmark = pytest.mark.skipif(shutil.which("git") is None, reason="needs git")


def _repo(path):
    run = lambda *args: subprocess.run(["git", *args], cwd=path, check=True, capture_output=True)  # noqa: E731
    run("init", "-q")
    (path / "tracked.txt").write_text("one\n")
    run("add", "tracked.txt")
    run("-c", "user.name=t", "-c", "user.email=t@t", "commit", "-q", "-m", "first")
    return subprocess.run(
        ["git", "rev-parse", "--short", "HEAD"], cwd=path, check=True, capture_output=True, text=True
    ).stdout.strip()


@pytest.fixture(autouse=True)
def _fresh_cache(monkeypatch):
    monkeypatch.delenv("JAXNAV_COMMIT", raising=False)
    provenance.git_commit.cache_clear()
    yield
    provenance.git_commit.cache_clear()


def test_a_checkout_root_gives_its_commit_and_dirty_state(tmp_path):
    commit = _repo(tmp_path)
    assert provenance.git_commit(tmp_path) == commit
    (tmp_path / "tracked.txt").write_text("two\n")
    provenance.git_commit.cache_clear()
    assert provenance.git_commit(tmp_path) == commit + "+dirty"


def test_a_tree_unpacked_inside_another_repository_is_unknown(tmp_path):
    _repo(tmp_path)
    inner = tmp_path / "archived_tree"
    inner.mkdir()
    assert provenance.git_commit(inner) == "unknown"


def test_jaxnav_commit_names_an_unpacked_tree(tmp_path, monkeypatch):
    monkeypatch.setenv("JAXNAV_COMMIT", "b3f5450 (git archive)")
    assert provenance.git_commit(tmp_path) == "b3f5450 (git archive)"
    provenance.git_commit.cache_clear()
    assert provenance.provenance()["commit"] == "b3f5450 (git archive)"
