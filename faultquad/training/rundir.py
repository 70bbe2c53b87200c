"""Run directories and the session a training CLI holds while it writes one.

`RunDir` (``<root>/<name>/``: config, metrics, checkpoints, train.log), its writer lock
`RunLock`, `training_session` (lock, log routing, Ctrl-C), `run_training_cli` (exit codes) and
the checks run before anything is written (`writable_dir_problem`, `check_run_root`, ...).
"""

from __future__ import annotations

import argparse
import contextlib
import errno
import fcntl
import json
import logging
import os
import re
import signal
import socket
import sys
import threading
import time
import warnings
from collections.abc import Iterator, Sequence
from pathlib import Path
from typing import Any, TypeVar

from faultquad.training.atomic_files import atomic_write_json
from faultquad.training.checkpoints import (
    CheckpointError,
    CheckpointSaveError,
    CheckpointStore,
    _library_logs_to_debug,
    _log,
)
from faultquad.training.config import (
    _MISSING,
    ConfigError,
    config_from_dict,
    config_to_dict,
    flatten_dict,
    load_config_file,
)
from faultquad.training.metrics_log import MetricsLogger

__all__ = [
    "RunDir",
    "RunLock",
    "RunLockedError",
    "TrainingInterrupted",
    "training_session",
    "writable_dir_problem",
]

T = TypeVar("T")


def writable_dir_problem(path: str | os.PathLike) -> str | None:
    """Why ``path`` cannot be (made) a writable directory, or None if it can.

    Checks without writing anything: ``path`` is an existing directory or its nearest existing
    ancestor is one, and that directory is writable by this process.
    """
    p = Path(path)
    if p.exists() and not p.is_dir():
        return f"'{p}' exists and is not a directory"
    parent = p
    while not parent.exists() and parent != parent.parent:
        parent = parent.parent
    if not parent.is_dir():
        return f"'{parent}' is not a directory"
    if not os.access(parent, os.W_OK | os.X_OK):
        return f"'{parent}' is not writable"
    return None


_RUN_NAME = re.compile(r"^[A-Za-z0-9][A-Za-z0-9._=+-]*$")


class RunDir:
    """`<root>/<name>/` holding `config.json`, `metrics.*`, `tb/` and `checkpoints/`.

    A new run refuses an existing non-empty directory; `resume=True` requires an existing run
    (one with a `config.json`). Opening it writes nothing but the (empty) directory of a new
    run; a writer takes `lock()` first (one writer per run directory).
    """

    def __init__(self, root: str | os.PathLike, name: str, *, resume: bool = False) -> None:
        if not isinstance(name, str) or not _RUN_NAME.match(name) or name in (".", ".."):
            raise ValueError(
                f"invalid run name {name!r}: use letters, digits and . _ = + - "
                "(no path separators, not starting with '.' or '-')"
            )
        self.path = Path(root) / name
        self.resume = resume
        if resume:
            if not (self.path / "config.json").is_file():
                raise FileNotFoundError(
                    f"cannot resume run '{self.path}': no config.json there (start it without "
                    "--resume first)"
                )
        else:
            # a lock file and train.log alone are left by a start that failed before its config
            taken = self.path.exists() and (
                not self.path.is_dir()
                or any(p.name not in (LOCK_NAME, "train.log") for p in self.path.iterdir())
            )
            if taken:
                raise FileExistsError(
                    f"run directory '{self.path}' already exists and is not empty; pass --resume "
                    "to continue it or choose another run name"
                )
            self.path.mkdir(parents=True, exist_ok=True)

    @property
    def config_path(self) -> Path:
        return self.path / "config.json"

    @property
    def checkpoint_dir(self) -> Path:
        return self.path / "checkpoints"

    @property
    def log_path(self) -> Path:
        """`train.log`: library messages (Orbax, asyncio) and full tracebacks of failures."""
        return self.path / "train.log"

    def lock(self) -> RunLock:
        """Take the run's writer lock (`RunLock`; raises `RunLockedError` if it is held).

        A new run also refuses a `config.json` written meanwhile by another process."""
        lock = RunLock(self.path).acquire()
        if not self.resume and self.config_path.exists():
            lock.release()
            raise FileExistsError(
                f"run directory '{self.path}' was just started by another process; pass "
                "--resume to continue it or choose another run name"
            )
        return lock

    def write_config(self, cfg: Any) -> None:
        """Write `config.json` atomically; on resume, refuse a config that differs from it."""
        new = config_to_dict(cfg)
        if self.config_path.is_file():
            old = json.loads(self.config_path.read_text())
            if old != new:
                fo, fn = flatten_dict(old), flatten_dict(new)
                diffs = [
                    f"{k}: {fo.get(k, '<absent>')!r} -> {fn.get(k, '<absent>')!r}"
                    for k in sorted(set(fo) | set(fn))
                    if fo.get(k, _MISSING) != fn.get(k, _MISSING)
                ]
                raise ConfigError(
                    f"config differs from the one stored in '{self.config_path}': "
                    + "; ".join(diffs)
                )
            return
        atomic_write_json(self.config_path, new)

    def load_config(self, cls: type[T]) -> T:
        """Read `config.json` back into `cls` (validated)."""
        data = load_config_file(self.config_path)
        return config_from_dict(cls, data, source=f"config file '{self.config_path}'", stored=True)

    def write_json(self, name: str, obj: Any) -> Path:
        """Atomically write `obj` as `<run>/<name>` (e.g. run metadata)."""
        path = self.path / name
        atomic_write_json(path, obj)
        return path

    def checkpoints(self, max_to_keep: int | None = 3) -> CheckpointStore:
        """The run's `CheckpointStore` under `checkpoints/`."""
        return CheckpointStore(self.checkpoint_dir, max_to_keep=max_to_keep)

    def metrics(
        self, *, tensorboard: bool = True, truncate_after: int | None = None
    ) -> MetricsLogger:
        """A `MetricsLogger` writing into the run directory (see its docstring)."""
        return MetricsLogger(self.path, tensorboard=tensorboard, truncate_after=truncate_after)


# ---------------------------------------------------------------------------------------------
# Training CLIs: one writer per run directory, interrupts, library noise
# ---------------------------------------------------------------------------------------------

LOCK_NAME = ".lock"


class RunLockedError(RuntimeError):
    """Another process holds the run directory's writer lock (the message names it)."""


def _pid_alive(pid: int) -> bool:
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    except PermissionError:  # someone else's process
        return True
    return True


class RunLock:
    """Advisory writer lock of a run directory: `fcntl.flock` on `<run>/.lock`.

    The holder's pid, host and start time are written into the file (and cleared on release),
    so a refusal can name them. The kernel drops a flock when its process dies; the record a
    killed process leaves behind is taken over with a `RuntimeWarning` when its pid no longer
    runs on this host. A record of a live process on this host (a filesystem without working
    flock) or of another host (its process cannot be checked from here) is refused, naming it.
    """

    def __init__(self, directory: str | os.PathLike) -> None:
        self.directory = Path(directory)
        self.path = self.directory / LOCK_NAME
        self._fd: int | None = None

    @staticmethod
    def _read(fd: int) -> dict[str, Any]:
        try:
            data = json.loads(os.pread(fd, 4096, 0).decode() or "{}")
        except (OSError, ValueError, UnicodeDecodeError):
            return {}
        return data if isinstance(data, dict) else {}

    def _refusal(self, holder: dict[str, Any], why: str = "") -> RunLockedError:
        who = f"process {holder.get('pid', '?')} on host {holder.get('host', '?')}"
        since = f" (since {holder['since']})" if holder.get("since") else ""
        return RunLockedError(
            f"run directory '{self.directory}' is in use by {who}{since}{why}; only one "
            "process may write a run: wait for it to end or stop it, then try again"
        )

    def acquire(self) -> RunLock:
        """Take the lock (non-blocking); `RunLockedError` if another process holds it."""
        if self._fd is not None:
            raise RuntimeError(f"{self.path} is already held by this RunLock")
        fd = os.open(self.path, os.O_RDWR | os.O_CREAT, 0o666)
        try:
            try:
                fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
            except OSError as e:
                if e.errno not in (errno.EWOULDBLOCK, errno.EAGAIN, errno.EACCES):
                    raise
                raise self._refusal(self._read(fd)) from None
            host, me = socket.gethostname(), os.getpid()
            prev = self._read(fd)
            pid = prev.get("pid")
            if isinstance(pid, int) and (pid, prev.get("host")) != (me, host):
                if prev.get("host") != host:
                    raise self._refusal(
                        prev,
                        f", by its record in '{self.path}' (another host: it cannot be checked "
                        "from here; if that process has ended, delete the file)",
                    )
                if _pid_alive(pid):
                    raise self._refusal(
                        prev,
                        f", by its record in '{self.path}' (that process still runs; if it "
                        "is not a faultquad run, delete the file)",
                    )
                warnings.warn(
                    f"taking over the lock of '{self.directory}' left by process {pid} on "
                    f"{host}, which no longer runs",
                    RuntimeWarning,
                    stacklevel=3,
                )
            record = {"pid": me, "host": host, "since": time.strftime("%Y-%m-%dT%H:%M:%S%z")}
            os.ftruncate(fd, 0)
            os.pwrite(fd, (json.dumps(record) + "\n").encode(), 0)
            os.fsync(fd)
        except BaseException:
            os.close(fd)
            raise
        self._fd = fd
        return self

    def release(self) -> None:
        """Clear the record and drop the lock (the file stays: removing it would race)."""
        fd, self._fd = self._fd, None
        if fd is None:
            return
        try:
            os.ftruncate(fd, 0)
        except OSError:  # a full or read-only disk: the lock goes with the close anyway
            pass
        finally:
            os.close(fd)

    def __enter__(self) -> RunLock:
        return self if self._fd is not None else self.acquire()

    def __exit__(self, *exc: object) -> None:
        self.release()


class TrainingInterrupted(Exception):  # noqa: N818 - like KeyboardInterrupt, not an error
    """Training stopped on Ctrl-C (SIGINT) after writing a checkpoint at `step`."""

    def __init__(self, step: int, run_dir: str | os.PathLike) -> None:
        self.step, self.run_dir = step, Path(run_dir)
        super().__init__(
            f"interrupted: checkpoint at step {step} written in '{self.run_dir}'; continue "
            f"with --resume {self.run_dir}"
        )


class TrainingSession:
    """What a trainer's loop asks of its `training_session`: `say` and `stop_requested`."""

    def __init__(self, run_dir: RunDir | None, quiet: bool) -> None:
        self.run_dir = run_dir
        self.quiet = quiet
        self.interrupts = 0

    @property
    def stop_requested(self) -> bool:
        """Whether Ctrl-C was pressed: checkpoint the current step and stop."""
        return self.interrupts > 0

    def say(self, text: str) -> None:
        """A status line on stdout (unless quiet)."""
        if not self.quiet:
            print(text, flush=True)

    def _on_sigint(self, signum: int, frame: Any) -> None:
        self.interrupts += 1
        if self.interrupts > 1:
            raise KeyboardInterrupt
        print(
            "Ctrl-C: stopping after this iteration with a checkpoint (press again to stop at "
            "once, without one)",
            file=sys.stderr,
            flush=True,
        )


@contextlib.contextmanager
def training_session(run_dir: RunDir | None, quiet: bool = False) -> Iterator[TrainingSession]:
    """Everything a trainer holds while it writes `run_dir` (None: a process that writes
    nothing): the run's `RunLock`; Orbax/absl/asyncio log records and the full tracebacks of
    failures in `run_dir.log_path` instead of the terminal; Ctrl-C (SIGINT, main thread only)
    as `stop_requested` for the loop to checkpoint and stop (a second one raises
    `KeyboardInterrupt`)."""
    session = TrainingSession(run_dir, quiet)
    with contextlib.ExitStack() as stack:
        if run_dir is not None:
            stack.enter_context(run_dir.lock())
            handler = logging.FileHandler(run_dir.log_path, encoding="utf-8", delay=True)
            handler.setFormatter(
                logging.Formatter("%(asctime)s %(levelname)s %(name)s: %(message)s")
            )
            fq = logging.getLogger("faultquad")
            saved = fq.level, fq.propagate
            fq.addHandler(handler)
            fq.setLevel(logging.DEBUG)
            fq.propagate = False

            def restore() -> None:
                fq.removeHandler(handler)
                handler.close()
                fq.setLevel(saved[0])
                fq.propagate = saved[1]

            stack.callback(restore)
            stack.enter_context(_library_logs_to_debug())
        if threading.current_thread() is threading.main_thread():
            previous = signal.signal(signal.SIGINT, session._on_sigint)
            restored = signal.default_int_handler if previous is None else previous
            stack.callback(signal.signal, signal.SIGINT, restored)
        try:
            yield session
        except BaseException as e:
            if not isinstance(e, TrainingInterrupted | KeyboardInterrupt):
                _log.debug("training failed", exc_info=e)
            raise


def check_run_root(root: str | os.PathLike) -> None:
    """ConfigError unless the `run_root` field names a directory a run can be created in."""
    problem = writable_dir_problem(root)
    if problem is not None:
        raise ConfigError(
            f"field 'run_root' (--run-root {root}): {problem}; choose a directory this user "
            "can write"
        )


def check_resume_iterations(iterations: int, done: int, run_dir: str | os.PathLike) -> None:
    """ValueError unless a resumed run's `iterations` reach the `done` steps it checkpointed."""
    if iterations < done:
        raise ValueError(
            f"--iterations {iterations} is less than the {done} iterations run '{run_dir}' has "
            f"done (its checkpoint is at step {done}); give --iterations >= {done} (nothing "
            "was changed)"
        )


def print_compile_time(say: Any, what: str, compile_fn: Any) -> None:
    """`say` a line before and after `compile_fn()` (an ahead-of-time jit compile), with its
    time."""
    say(f"compiling {what} ...")
    t0 = time.perf_counter()
    compile_fn()
    say(f"compiled {what} in {time.perf_counter() - t0:.1f} s")


def run_training_cli(
    train_fn: Any, config: Any, ns: argparse.Namespace, argv: Sequence[str]
) -> int:
    """Call ``train_fn(config | None, resume=, quiet=, iterations=)`` as the CLIs do; exit code.

    Every failure ends with one line on stderr: 2 for a refused configuration or run
    directory, 1 for an I/O error while training (the full traceback is in the run's
    train.log), 130 for Ctrl-C (after the checkpoint, if training had started)."""
    given = any(a.split("=")[0] == "--iterations" for a in argv)
    iterations = config.iterations if ns.resume and given else None
    try:
        path = train_fn(
            None if ns.resume else config, resume=ns.resume, quiet=ns.quiet, iterations=iterations
        )
    except TrainingInterrupted as e:
        print(str(e), file=sys.stderr)
        return 130
    except KeyboardInterrupt:
        print("interrupted before a checkpoint was written", file=sys.stderr)
        return 130
    except CheckpointSaveError as e:
        print(f"error: {e}", file=sys.stderr)
        return 1
    except (ValueError, FileNotFoundError, FileExistsError, CheckpointError, RunLockedError) as e:
        print(f"error: {e}", file=sys.stderr)
        return 2
    except OSError as e:
        where = f" ({e.filename})" if e.filename else ""
        print(f"error: {e.strerror or e}{where}", file=sys.stderr)
        return 1
    print(f"run directory: {path}")
    return 0
