"""benchmarks/revision.py on a git repository made here: a tiny package committed twice, each revision's function
run in its own subprocess; unknown revisions, shallow clones and interrupted extractions give one clear error."""

import os
import subprocess
from pathlib import Path

import pytest

from benchmarks import revision
from benchmarks.revision import RevisionError, Worker, call_at_revision, materialise, resolve

GIT_ENV = {"GIT_AUTHOR_NAME": "t", "GIT_AUTHOR_EMAIL": "t@example.com", "GIT_COMMITTER_NAME": "t"}
GIT_ENV["GIT_COMMITTER_EMAIL"] = "t@example.com"

PROBE = """
import tinypkg


def value(offset=0):
    return {"value": tinypkg.VALUE + offset, "file": tinypkg.__file__}


def fail():
    raise ValueError("the probe failed on purpose")


class Counter:
    def __init__(self, start):
        self.n = start + tinypkg.VALUE

    def bump(self, by):
        self.n += by
        return self.n
"""


def _git(repo: Path, *args: str) -> str:
    env = dict(os.environ, **GIT_ENV)
    return subprocess.run(["git", *args], cwd=repo, env=env, check=True, capture_output=True, text=True).stdout


@pytest.fixture
def repo(tmp_path) -> Path:
    """A git repository whose src/tinypkg has VALUE 1 at HEAD~1 and VALUE 2 at HEAD; probe.py beside it."""
    root = tmp_path / "repo"
    (root / "src" / "tinypkg").mkdir(parents=True)
    _git(root, "init", "-q")
    for value in (1, 2):
        (root / "src" / "tinypkg" / "__init__.py").write_text(f"VALUE = {value}\n")
        _git(root, "add", "src")
        _git(root, "commit", "-q", "-m", f"value {value}")
    (tmp_path / "probe").mkdir()
    (tmp_path / "probe" / "probe.py").write_text(PROBE)
    return root


def _worker(repo: Path, rev: str | None) -> Worker:
    return Worker(rev, extra_path=[repo.parent / "probe"], repo=repo, cache=repo.parent / "cache")


@pytest.mark.parametrize("rev,expected", [("HEAD~1", 1), ("HEAD", 2), ("master~0", 2)])
def test_each_revision_runs_its_own_code(repo, rev, expected):
    if rev.startswith("master"):
        rev = _git(repo, "branch", "--show-current").strip() + "~0"
    with _worker(repo, rev) as worker:
        got = worker.call("probe:value", offset=10)
        assert worker.revision["sha"] == resolve(rev, repo).sha
    assert got["value"] == expected + 10
    sha = resolve(rev, repo).sha
    assert Path(got["file"]).resolve() == (repo.parent / "cache" / sha / "src" / "tinypkg" / "__init__.py").resolve()
    assert sorted(p.name for p in (repo.parent / "cache").iterdir()) == [sha]  # nothing staged is left


def test_objects_live_in_the_worker_and_errors_come_back(repo):
    with _worker(repo, "HEAD~1") as worker:
        counter = worker.new("probe:Counter", start=5)
        assert counter.call("bump", by=2) == 8
        assert counter.call("bump", by=2) == 10  # the same object, kept between calls
        with pytest.raises(RevisionError, match="the probe failed on purpose"):
            worker.call("probe:fail")
        assert worker.call("probe:value")["value"] == 1  # the worker survives an error


def test_working_tree_is_rev_none(repo):
    (repo / "src" / "tinypkg" / "__init__.py").write_text("VALUE = 3\n")  # uncommitted
    with _worker(repo, None) as worker:
        assert worker.call("probe:value")["value"] == 3
        assert "uncommitted" in worker.revision["short"]


def test_call_at_revision_is_one_subprocess(repo):
    got = call_at_revision("HEAD~1", "probe:value", [repo.parent / "probe"], repo, repo.parent / "cache", offset=1)
    assert got["value"] == 2


def test_unknown_revision(repo):
    with pytest.raises(RevisionError, match="no commit named 'nope'"):
        resolve("nope", repo)
    with pytest.raises(RevisionError, match="no commit named 'HEAD~5'"):
        materialise("HEAD~5", repo, repo.parent / "cache")


def test_shallow_clone_says_so(repo, tmp_path):
    shallow = tmp_path / "shallow"
    _git(tmp_path, "clone", "-q", "--depth", "1", f"file://{repo}", str(shallow))
    assert resolve("HEAD", shallow).sha == resolve("HEAD", repo).sha
    with pytest.raises(RevisionError, match="shallow.*git fetch --unshallow"):
        resolve("HEAD~1", shallow)


def test_not_a_git_repository(tmp_path):
    (tmp_path / "plain").mkdir()
    with pytest.raises(RevisionError, match="not inside a git repository"):
        resolve("HEAD", tmp_path / "plain")


def test_revision_without_src(repo):
    (repo / "README").write_text("x\n")
    _git(repo, "rm", "-q", "-r", "src")
    _git(repo, "add", "README")
    _git(repo, "commit", "-q", "-m", "no src")
    with pytest.raises(RevisionError, match="has no src/"):
        materialise("HEAD", repo, repo.parent / "cache")
    assert list((repo.parent / "cache").iterdir()) == []


def test_interrupted_extraction_leaves_no_tree(repo, monkeypatch):
    cache = repo.parent / "cache"

    def interrupted(*args, **kwargs):
        raise KeyboardInterrupt

    monkeypatch.setattr(revision.tarfile, "open", interrupted)
    with pytest.raises(KeyboardInterrupt):
        materialise("HEAD", repo, cache)
    assert list(cache.iterdir()) == []  # neither the final folder nor the staging one
    monkeypatch.undo()
    assert (materialise("HEAD", repo, cache) / "src" / "tinypkg" / "__init__.py").read_text() == "VALUE = 2\n"
