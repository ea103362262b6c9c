"""Run benchmark code against the package as it was at a git revision, in a subprocess.

A revision's ``src/`` is extracted once into ``outputs/revisions/<full sha>/src`` (``git archive`` into a staging
folder that is renamed into place when complete, so an interrupted extraction never leaves a partial tree) and a
worker process runs with that tree first on ``PYTHONPATH``, the repository root after it (for ``benchmarks``), so
``import lerobot_pocketdp3`` there is the revision's code while the measuring code is the caller's.

* :func:`call_at_revision` runs one function there and returns its JSON result;
* :class:`Worker` keeps the process for many calls (``call``) and objects that live in it (``new`` ->
  :class:`Remote`), so that a benchmark can interleave the revision's calls with another worker's.

``rev=None`` is the working tree's own ``src/`` (not extracted), so both sides of a comparison run alike. Every
failure (git missing, no history or a shallow clone, an unknown revision, a revision without ``src/``, an error in
the worker) raises :class:`RevisionError` saying what it got.
"""

from __future__ import annotations

import json
import os
import shutil
import subprocess
import sys
import tarfile
import tempfile
import traceback
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

REPO_ROOT = Path(__file__).resolve().parents[1]
CACHE_DIR = REPO_ROOT / "outputs" / "revisions"


class RevisionError(RuntimeError):
    """A revision could not be resolved, extracted or run."""


def _git(repo: Path, *args: str, binary: bool = False) -> subprocess.CompletedProcess:
    try:
        return subprocess.run(["git", *args], cwd=repo, capture_output=True, text=not binary, check=False)
    except FileNotFoundError as err:
        raise RevisionError("git was not found on PATH; running a benchmark against a revision needs git") from err


@dataclass(frozen=True)
class Revision:
    """A resolved revision: what was asked for, its full sha, short sha and subject line."""

    asked: str
    sha: str
    short: str
    subject: str

    def as_dict(self) -> dict[str, str]:
        return {"asked": self.asked, "sha": self.sha, "short": self.short, "subject": self.subject}


def resolve(rev: str, repo: Path = REPO_ROOT) -> Revision:
    """The commit `rev` names in `repo` (any form ``git rev-parse`` takes: sha, branch, ``HEAD~2``)."""
    inside = _git(repo, "rev-parse", "--is-inside-work-tree")
    if inside.returncode != 0:
        raise RevisionError(f"{repo} is not inside a git repository (git said: {inside.stderr.strip()}), got {rev=}")
    found = _git(repo, "rev-parse", "--verify", "--quiet", f"{rev}^{{commit}}")
    if found.returncode != 0:
        shallow = _git(repo, "rev-parse", "--is-shallow-repository").stdout.strip() == "true"
        hint = " The clone is shallow: `git fetch --unshallow` brings the history." if shallow else ""
        raise RevisionError(f"no commit named {rev!r} in {repo}.{hint}")
    sha = found.stdout.strip()
    info = _git(repo, "log", "-1", "--format=%h%n%s", sha).stdout.splitlines()
    return Revision(asked=rev, sha=sha, short=info[0], subject=info[1] if len(info) > 1 else "")


def materialise(rev: str, repo: Path = REPO_ROOT, cache: Path = CACHE_DIR) -> Path:
    """The folder holding `rev`'s ``src/`` (extracted on first use). Returns ``cache/<full sha>``."""
    sha = resolve(rev, repo).sha
    final = cache / sha
    if (final / "src").is_dir():
        return final
    cache.mkdir(parents=True, exist_ok=True)
    staging = Path(tempfile.mkdtemp(prefix=f".{sha}.", suffix=".partial", dir=cache))
    try:
        archive = _git(repo, "archive", "--format=tar", sha, "src", binary=True)
        if archive.returncode != 0:
            message = archive.stderr.decode(errors="replace").strip()
            raise RevisionError(f"revision {rev!r} ({sha}) has no src/ to run (git archive said: {message})")
        tar_path = staging / "src.tar"
        tar_path.write_bytes(archive.stdout)
        with tarfile.open(tar_path) as tar:
            tar.extractall(staging, filter="data")
        tar_path.unlink()
        try:
            staging.rename(final)
        except OSError:
            if not (final / "src").is_dir():  # not another process that finished the same extraction first
                raise
    finally:
        if staging.exists():
            shutil.rmtree(staging, ignore_errors=True)
    return final


def _label_working_tree(repo: Path) -> dict[str, str]:
    """The working tree's HEAD and whether its src/ has uncommitted changes ("unknown" without git)."""
    try:
        head = _git(repo, "log", "-1", "--format=%H%n%h").stdout.splitlines()
        dirty = bool(_git(repo, "status", "--porcelain", "--", "src").stdout.strip())
    except RevisionError:
        head, dirty = [], False
    short = (head[1] if len(head) > 1 else "unknown") + (" + uncommitted changes in src" if dirty else "")
    return {"asked": "working tree", "sha": head[0] if head else "", "short": short, "subject": "the working tree"}


class Remote:
    """An object living in a :class:`Worker`; ``call(method, **kwargs)`` runs one of its methods there."""

    def __init__(self, worker: Worker, handle: int, target: str):
        self.worker, self.handle, self.target = worker, handle, target

    def call(self, method: str, **kwargs: Any) -> Any:
        return self.worker._request({"op": "method", "handle": self.handle, "method": method, "kwargs": kwargs})


class Worker:
    """A Python subprocess running `rev`'s ``src/`` (or the working tree's, ``rev=None``), for many calls.

    Targets are ``"module:attribute"`` names importable there (``benchmarks.x:function``); arguments and results
    are JSON. Use as a context manager; the process ends at exit.

    Args:
        rev: a git revision, or None for the working tree.
        extra_path: folders put on ``PYTHONPATH`` after the tree, before the repository root.
        repo: the git repository (default: this one).
        cache: where revisions are extracted.
    """

    def __init__(
        self,
        rev: str | None,
        extra_path: Sequence[Path | str] = (),
        repo: Path = REPO_ROOT,
        cache: Path = CACHE_DIR,
    ):
        if rev is None:
            self.tree, self.revision = repo, _label_working_tree(repo)
        else:
            self.revision = resolve(rev, repo).as_dict()
            self.tree = materialise(rev, repo, cache)
        self.label = self.revision["short"]
        paths = [str(self.tree / "src"), *map(str, extra_path), str(REPO_ROOT)]
        if os.environ.get("PYTHONPATH"):
            paths.append(os.environ["PYTHONPATH"])
        env = dict(os.environ, PYTHONPATH=os.pathsep.join(paths))
        command = [sys.executable, "-c", "from benchmarks.revision import _serve; _serve()", str(self.tree / "src")]
        self._proc = subprocess.Popen(command, stdin=subprocess.PIPE, stdout=subprocess.PIPE, env=env, text=True)
        try:
            self._request({"op": "ping"})  # the worker's first request checks that its tree is the one imported
        except BaseException:
            self.close()
            raise

    def __enter__(self) -> Worker:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()

    def close(self) -> None:
        if self._proc.poll() is None:
            try:
                self._proc.stdin.close()
                self._proc.wait(timeout=30)
            except (OSError, subprocess.TimeoutExpired):
                self._proc.kill()
                self._proc.wait()

    def _request(self, message: dict) -> Any:
        if self._proc.poll() is not None:
            raise RevisionError(f"the worker of {self.label} has exited (code {self._proc.returncode})")
        self._proc.stdin.write(json.dumps(message) + "\n")
        self._proc.stdin.flush()
        line = self._proc.stdout.readline()
        if not line:
            code = self._proc.wait()
            raise RevisionError(
                f"the worker of {self.label} exited (code {code}) during {message.get('op')}; see its stderr"
            )
        reply = json.loads(line)
        if "error" in reply:
            raise RevisionError(
                f"at {self.label}, {message.get('target', message.get('method'))} failed:\n{reply['error']}"
            )
        return reply["result"]

    def call(self, target: str, **kwargs: Any) -> Any:
        """``module:function(**kwargs)`` in the worker; its JSON result."""
        return self._request({"op": "call", "target": target, "kwargs": kwargs})

    def new(self, target: str, **kwargs: Any) -> Remote:
        """``module:Class(**kwargs)`` built in the worker and kept there."""
        return Remote(self, self._request({"op": "new", "target": target, "kwargs": kwargs}), target)


def call_at_revision(
    rev: str | None,
    target: str,
    extra_path: Sequence[Path | str] = (),
    repo: Path = REPO_ROOT,
    cache: Path = CACHE_DIR,
    **kwargs: Any,
) -> Any:
    """``module:function(**kwargs)`` run with `rev`'s ``src/`` first on the path, in a fresh subprocess (the
    arguments as :class:`Worker`'s)."""
    with Worker(rev, extra_path=extra_path, repo=repo, cache=cache) as worker:
        return worker.call(target, **kwargs)


# --------------------------------------------------------------------------------------------------
# The worker's side
# --------------------------------------------------------------------------------------------------


def _import(target: str) -> Any:
    import importlib

    module, sep, attr = target.partition(":")
    if not sep or not attr:
        raise ValueError(f"a target is 'module:attribute', got {target=}")
    obj = importlib.import_module(module)
    for part in attr.split("."):
        obj = getattr(obj, part)
    return obj


def _check_tree_first(src: Path) -> None:
    """Every top-level package of `src` resolves to `src` (no installed copy shadows the revision's)."""
    import importlib.util

    for entry in sorted(src.iterdir()):
        if (entry / "__init__.py").is_file():
            spec = importlib.util.find_spec(entry.name)
            origin = Path(spec.origin).resolve() if spec and spec.origin else None
            if origin is None or src.resolve() not in origin.parents:
                raise RevisionError(f"{entry.name} resolves to {origin}, not to the revision's tree {src}")


def _serve() -> None:
    """Answer JSON requests, one a line, on the stdin/stdout the parent holds; the measured code's own prints go to
    stderr so they cannot break the protocol."""
    channel = os.fdopen(os.dup(sys.stdout.fileno()), "w")
    os.dup2(sys.stderr.fileno(), sys.stdout.fileno())
    objects: dict[int, Any] = {}
    checked = False
    for line in sys.stdin:
        message = json.loads(line)
        try:
            if not checked:
                _check_tree_first(Path(sys.argv[1]))
                checked = True
            op = message["op"]
            if op == "ping":
                result = None
            elif op == "call":
                result = _import(message["target"])(**message["kwargs"])
            elif op == "new":
                handle = len(objects)
                objects[handle] = _import(message["target"])(**message["kwargs"])
                result = handle
            elif op == "method":
                result = getattr(objects[message["handle"]], message["method"])(**message["kwargs"])
            else:
                raise ValueError(f"unknown request {op=}")
            text = json.dumps({"result": result})
        except Exception:  # reported to the parent, which raises RevisionError with it
            text = json.dumps({"error": traceback.format_exc()})
        channel.write(text + "\n")
        channel.flush()
