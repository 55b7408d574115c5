"""git_commit: -dirty only when tracked code differs from HEAD, not when a bench rewrites results."""

import subprocess

import pytest

from lfl_nodes.core.provenance import git_commit


def _git(root, *args):
    subprocess.run(["git", *args], cwd=root, check=True, capture_output=True)


@pytest.fixture
def repo(tmp_path, monkeypatch):
    (tmp_path / "docs" / "results").mkdir(parents=True)
    (tmp_path / "code.py").write_text("x = 1\n")
    (tmp_path / "README.md").write_text("table\n")
    (tmp_path / "docs" / "results" / "table3.md").write_text("old\n")
    _git(tmp_path, "init", "-q")
    _git(tmp_path, "add", ".")
    _git(tmp_path, "-c", "user.name=t", "-c", "user.email=t@t", "commit", "-qm", "init")
    monkeypatch.setenv("LFL_ROOT", str(tmp_path))
    return tmp_path


def test_results_and_readme_table_written_by_a_bench_do_not_make_the_tree_dirty(repo):
    head = git_commit()
    assert len(head) >= 7 and not head.endswith("-dirty")
    (repo / "docs" / "results" / "table3.md").write_text("new\n")
    (repo / "README.md").write_text("table, rebuilt\n")
    (repo / "untracked.py").write_text("y = 2\n")
    assert git_commit() == head


def test_changed_code_makes_the_tree_dirty(repo):
    head = git_commit()
    (repo / "code.py").write_text("x = 2\n")
    assert git_commit() == head + "-dirty"
