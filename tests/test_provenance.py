"""The code version stored with every result: the commit, and "-dirty" only for code changes."""

from __future__ import annotations

import subprocess

from asabench.provenance import git_version


def test_git_version_is_dirty_only_when_the_code_differs_from_the_commit(tmp_path):
    def git(*args):
        subprocess.run(["git", *args], cwd=tmp_path, check=True, capture_output=True)

    git("init", "-q")
    (tmp_path / "asabench").mkdir()
    (tmp_path / "asabench" / "ppo.py").write_text("x = 1\n")
    (tmp_path / "README.md").write_text("notes\n")
    git("add", "-A")
    git("-c", "user.name=t", "-c", "user.email=t@t", "commit", "-q", "-m", "one")
    commit = subprocess.run(["git", "rev-parse", "--short=10", "HEAD"], cwd=tmp_path, capture_output=True,
                            text=True).stdout.strip()
    assert git_version(tmp_path) == commit
    (tmp_path / "README.md").write_text("more notes\n")  # documentation and shipped reports are not code
    (tmp_path / "results").mkdir()
    (tmp_path / "results" / "index.md").write_text("a report\n")
    assert git_version(tmp_path) == commit
    (tmp_path / "asabench" / "ppo.py").write_text("x = 2\n")
    assert git_version(tmp_path) == commit + "-dirty"
    git("checkout", "-q", "asabench/ppo.py")
    (tmp_path / "tools").mkdir()
    (tmp_path / "tools" / "new.sh").write_text("echo\n")  # a new, uncommitted code file
    assert git_version(tmp_path) == commit + "-dirty"


def test_git_version_without_a_repository_is_none(tmp_path):
    assert git_version(tmp_path) is None
