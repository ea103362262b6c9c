"""Writing a LeRobotDataset so that a crash or Ctrl-C never leaves half of one: the plugin's one dataset writer.

The dataset is written into a hidden staging directory beside its target (``.<name>.partial-*``, on the same
file system) and renamed to the target only once it is complete, so nothing at the target ever looks finished
before it is. An existing target is refused unless ``overwrite``, which replaces it only at that last rename.
Any error, ``KeyboardInterrupt`` included, removes the staging directory (and the replaced dataset) before it
propagates::

    with StagedDataset(root, overwrite=overwrite) as staged:
        dataset = staged.create(repo_id=repo_id, fps=fps, features=features)
        ...  # dataset.add_frame(...), dataset.save_episode()
        staged.finalize()  # the files are complete: extra metadata may go into staged.staging now
        staged.commit()  # renamed into place

:func:`run_cli` is the console side: SIGINT and SIGTERM unwind through that cleanup (a second signal does not
cut it short), and every CLI reports errors and interrupts the same way.
"""

from __future__ import annotations

import argparse
import contextlib
import logging
import shutil
import signal
import sys
import tempfile
import threading
from collections.abc import Callable, Iterator, Sequence
from pathlib import Path
from types import TracebackType
from typing import TYPE_CHECKING, Any

if TYPE_CHECKING:
    from lerobot.datasets.lerobot_dataset import LeRobotDataset

__all__ = ["Interrupted", "StagedDataset", "add_writer_arguments", "check_target", "interrupts_unwind", "run_cli"]

logger = logging.getLogger(__name__)

INTERRUPTS = (signal.SIGINT, signal.SIGTERM)


def check_target(target: Path, overwrite: bool, option: str = "--root") -> None:
    """Refuse ``target`` if it exists and ``overwrite`` is off, or if it exists and is not a directory.

    Args:
        target: the directory a dataset is to be written to.
        overwrite: whether an existing dataset there may be replaced.
        option: the command-line option that names ``target``, for the error message.

    Raises:
        FileExistsError: naming ``target``.
    """
    if target.exists() and not target.is_dir():
        raise FileExistsError(f"{target} exists and is not a directory; choose another {option}")
    if target.exists() and not overwrite:
        raise FileExistsError(
            f"{target} already exists; choose another {option} or pass --overwrite to replace it "
            "(old and new episodes are never mixed)"
        )


class StagedDataset:
    """A LeRobotDataset written beside ``target`` and renamed to it once complete.

    Construction checks the target (:func:`check_target`). Entering the context creates the staging
    directory; :meth:`create` makes the dataset in it; :meth:`commit` finishes it and renames it into place.
    Leaving the context by an exception, or without :meth:`commit`, removes the staging directory: the target
    is then as it was before.

    Args:
        target: the directory the finished dataset will have.
        overwrite: replace an existing ``target`` (only at the final rename; until then the old one stays).
        option: the command-line option that names ``target``, for error messages (``--root``, ``--out``).
    """

    def __init__(self, target: str | Path, *, overwrite: bool = False, option: str = "--root") -> None:
        self.target = Path(target).expanduser().resolve()
        self.overwrite = overwrite
        check_target(self.target, overwrite, option)
        self.dataset: LeRobotDataset | None = None
        self._work: Path | None = None
        self._committed = False

    @property
    def staging(self) -> Path:
        """Where the dataset is written until :meth:`commit` (inside the context only)."""
        if self._work is None:
            raise RuntimeError(f"the staging directory of {self.target} exists only inside `with StagedDataset(...)`")
        return self._work / self.target.name

    def __enter__(self) -> StagedDataset:
        self.target.parent.mkdir(parents=True, exist_ok=True)
        self._work = Path(tempfile.mkdtemp(prefix=f".{self.target.name}.partial-", dir=self.target.parent))
        return self

    def create(self, **kwargs: Any) -> LeRobotDataset:
        """``LeRobotDataset.create(root=<staging>, **kwargs)``: the dataset being written."""
        from lerobot.datasets.lerobot_dataset import LeRobotDataset

        if self.dataset is not None:
            raise RuntimeError(f"the dataset for {self.target} was already created")
        if "root" in kwargs:
            raise TypeError(f"the staged dataset's root is its staging directory, got root={kwargs['root']!r}")
        self.dataset = LeRobotDataset.create(root=self.staging, **kwargs)
        return self.dataset

    def finalize(self) -> Path:
        """Flush the dataset's writers (parquet footers, episode metadata); returns the staging directory.

        The dataset's files are complete afterwards: a caller may add its own files under the returned
        directory, or read the dataset back from it, before :meth:`commit`.
        """
        if self.dataset is None:
            raise RuntimeError(f"no dataset was created for {self.target}; call create() first")
        self.dataset.finalize()
        return self.staging

    def commit(self) -> Path:
        """Finalize and rename the dataset to ``target`` (replacing an old one with ``overwrite``); returns it.

        SIGINT and SIGTERM are held off during the renames only: between them neither the old nor the new
        dataset is at ``target``. A signal that arrives then is delivered once both are done.
        """
        self.finalize()
        with _interrupts_held():
            if self.target.exists():
                if not self.overwrite:  # appeared while the dataset was being written
                    raise FileExistsError(f"{self.target} appeared while the dataset was being written")
                self.target.rename(self._work / f"{self.target.name}.replaced")  # removed with the staging
            self.staging.rename(self.target)
            self._committed = True
        logger.info("wrote %s", self.target)
        return self.target

    def __exit__(
        self, exc_type: type[BaseException] | None, exc: BaseException | None, tb: TracebackType | None
    ) -> None:
        try:
            if self.dataset is not None:
                # Stop the image writer and flush buffered metadata now: left to the garbage collector, they
                # would write into the staging directory after it has been removed.
                with contextlib.suppress(Exception):
                    self.dataset.finalize()
            if exc_type is None and not self._committed:
                logger.warning("the dataset for %s was not committed; its staging directory is removed", self.target)
        finally:
            _remove(self._work)
            self._work = None


def _remove(path: Path | None) -> None:
    """Remove ``path`` entirely; an interrupt during the removal is raised once it is done."""
    if path is None:
        return
    interrupt: KeyboardInterrupt | None = None
    while True:
        try:
            shutil.rmtree(path, ignore_errors=True)
            break
        except KeyboardInterrupt as err:
            interrupt = err
    if interrupt is not None:
        raise interrupt


@contextlib.contextmanager
def _interrupts_held() -> Iterator[None]:
    """Defer SIGINT and SIGTERM until the block is done, then deliver the first that came to the usual handler.

    Python-level handlers, not a signal mask: a mask of the main thread would not hold back a signal sent to
    the process, which the kernel then hands to another thread (LeRobot's image writer, torch's workers).
    Outside the main thread, where no handler can be set, this does nothing.
    """
    previous = {sig: signal.getsignal(sig) for sig in INTERRUPTS}
    if threading.current_thread() is not threading.main_thread() or None in previous.values():
        yield
        return
    arrived: list[int] = []
    for sig in INTERRUPTS:
        signal.signal(sig, lambda signum, frame: arrived.append(signum))
    try:
        yield
    finally:
        for sig, handler in previous.items():
            signal.signal(sig, handler)
        if arrived:
            signal.raise_signal(arrived[0])


class Interrupted(KeyboardInterrupt):
    """Raised by :func:`interrupts_unwind`'s handler: ``signum`` is the signal that arrived."""

    def __init__(self, signum: int) -> None:
        super().__init__(signal.Signals(signum).name)
        self.signum = signum


@contextlib.contextmanager
def interrupts_unwind() -> Iterator[list[int]]:
    """Within the block SIGINT and SIGTERM raise :class:`Interrupted`, and later ones are ignored.

    Without a handler SIGTERM (``kill``, a job scheduler) ends the process at once, skipping every cleanup.
    Yields the list of the signals that arrived (the first one raised): a library that catches the raised
    exception and raises its own instead (pyarrow does, when the signal lands in one of its Python callbacks) still
    leaves the signal there. The previous handlers are restored on leaving the block. Outside the main thread this
    does nothing.
    """
    arrived: list[int] = []
    if threading.current_thread() is not threading.main_thread():
        yield arrived
        return

    def raise_interrupted(signum: int, frame: object) -> None:
        for sig in INTERRUPTS:  # the cleanup that now unwinds is not cut short by a second signal
            signal.signal(sig, signal.SIG_IGN)
        arrived.append(signum)
        raise Interrupted(signum)

    previous = {sig: signal.getsignal(sig) for sig in INTERRUPTS}
    for sig in INTERRUPTS:
        signal.signal(sig, raise_interrupted)
    try:
        yield arrived
    finally:
        for sig, handler in previous.items():
            signal.signal(sig, handler)


def add_writer_arguments(parser: argparse.ArgumentParser, target_option: str = "--root") -> None:
    """Add the options every dataset-writing command has: ``--overwrite`` and ``--no-progress`` (``progress``)."""
    parser.add_argument("--overwrite", action="store_true", help=f"replace {target_option} if it exists")
    parser.add_argument("--no-progress", dest="progress", action="store_false", help="no progress bar")


def run_cli(
    parser: argparse.ArgumentParser,
    argv: Sequence[str] | None,
    write: Callable[[argparse.Namespace], str],
    *,
    target: str = "root",
    errors: tuple[type[BaseException], ...] = (ValueError, FileExistsError),
) -> int:
    """Parse ``argv`` and run ``write(args)`` as a dataset-writing console command; returns its exit status.

    Sets up INFO logging and silences the per-episode progress bars of ``datasets``. On success prints the
    summary ``write`` returns and gives 0; an exception of ``errors`` prints ``<prog>: error: <message>`` and
    gives 2; SIGINT, SIGTERM or Ctrl-C print that nothing partial was left at the target (the option
    ``args.<target>``) and give 128 + the signal's number.
    """
    args = parser.parse_args(argv)
    logging.basicConfig(level=logging.INFO, format="%(levelname)s %(name)s: %(message)s")
    import datasets

    datasets.disable_progress_bars()  # one "Map" bar per saved episode would bury ours
    with interrupts_unwind() as arrived:
        try:
            summary = write(args)
        except BaseException as err:
            if arrived:  # whatever the raised Interrupted became on its way up
                signum = arrived[0]
            elif isinstance(err, KeyboardInterrupt):
                signum = signal.SIGINT
            elif isinstance(err, errors):
                print(f"{parser.prog}: error: {err}", file=sys.stderr)
                return 2
            else:
                raise
            print(
                f"{parser.prog}: interrupted by {signal.Signals(signum).name}; no partial dataset was left at "
                f"{getattr(args, target)}",
                file=sys.stderr,
            )
            return 128 + int(signum)
    print(summary)
    return 0
