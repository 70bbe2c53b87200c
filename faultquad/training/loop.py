"""The outer training loop both trainers run: new run or ``--resume``, the run directory (lock,
config, manifest, metrics), the ahead-of-time compile, the iterations with their metrics and
progress lines, the time limit, checkpoints and Ctrl-C, and multi-process runs.

A trainer describes itself by a :class:`TrainerSpec`; :func:`train` does the rest.
"""

from __future__ import annotations

import dataclasses
import time
from collections.abc import Callable
from pathlib import Path
from typing import Any, Protocol

import jax
import numpy as np
from jax.experimental import multihost_utils

from faultquad import __version__
from faultquad.training import distributed
from faultquad.training.atomic_files import atomic_write_json
from faultquad.training.checkpoints import CheckpointStore, is_reward_metric
from faultquad.training.config import config_to_dict
from faultquad.training.metrics_log import MetricsLogger, ProgressTracker
from faultquad.training.rundir import (
    RunDir,
    TrainingInterrupted,
    TrainingSession,
    check_resume_iterations,
    check_run_root,
    print_compile_time,
    training_session,
)

Step = Callable[[Any, int], tuple[Any, dict[str, float]]]


class TrainerSpec(Protocol):
    """What a trainer gives :func:`train`.

    ``config`` is the run's config, an instance of ``config_class`` with the bookkeeping fields
    ``method``, ``seed``, ``name``, ``run_root``, ``iterations``, ``checkpoint_every``,
    ``keep_checkpoints``, ``tensorboard`` and ``time_limit_s``; ``trainer`` and ``state`` are
    the trainer's own objects.
    """

    config_class: type
    # True: in a multi-process run process 0 writes the run directory and the others compute
    # as workers; False: every process runs as the writer.
    multi_process: bool
    # True: a fresh state is built before the resume checks and config.json; False: after.
    init_early: bool

    def validate(self, config: Any) -> Any:
        """The trainer of ``config``, every derived check done (raises ValueError)."""

    def init(self, config: Any, trainer: Any) -> Any:
        """A fresh training state."""

    def abstract_state(self, trainer: Any) -> Any:
        """The state's shapes and dtypes (the target of a checkpoint restore)."""

    def place(self, trainer: Any, state: Any) -> Any:
        """A restored (host) state on the run's devices."""

    def manifest(self, config: Any) -> dict[str, Any]:
        """``manifest.json`` of the run (the loop adds ``version``)."""

    def compile_ahead(
        self, config: Any, trainer: Any, state: Any, start: int
    ) -> tuple[str, Callable[[], object]] | None:
        """(what, compile function) for the iterations ``start..config.iterations``; None:
        nothing to compile."""

    def iteration(self, config: Any, trainer: Any) -> Step:
        """``step(state, it) -> (state, metrics)``: iteration ``it`` (0-based) and its host
        metrics, with at least ``env_steps`` (total so far) and ``env_steps_per_s``."""

    def late_metrics(self, config: Any, trainer: Any, state: Any, it: int) -> dict[str, float]:
        """Metrics measured after iteration ``it``'s ``wall_s`` is read (not counted in it)."""

    def progress_keys(self, config: Any) -> tuple[str, ...]:
        """Metrics shown on the progress line (after the env steps/s), where present."""


def train(
    spec: TrainerSpec,
    config: Any | None,
    resume: str | None = None,
    quiet: bool = False,
    iterations: int | None = None,
) -> Path:
    """Run a new training (``config``) or continue one (``resume`` = its run directory).

    A resumed run takes its stored config; ``iterations`` may extend it (not shorten it below
    the checkpointed steps). Every check runs before anything is written; the run directory
    has one writer (:class:`faultquad.training.rundir.RunLock`); Ctrl-C checkpoints and raises
    :class:`faultquad.training.rundir.TrainingInterrupted`. Multi-process runs of a
    ``spec.multi_process`` trainer
    (:func:`faultquad.training.distributed.maybe_initialize_distributed`): every process
    computes, only process 0 writes the run directory (give ``--name`` so all processes agree on
    it).
    """
    main = distributed.is_main_process() if spec.multi_process else True
    if resume:
        path = Path(resume)
        if not (path / "config.json").is_file():
            raise FileNotFoundError(f"--resume {path}: not a run directory (no config.json)")
        run_dir = RunDir(path.parent, path.name, resume=True)
    else:
        if config is None:
            raise ValueError("train() needs a config for a new run")
        spec.validate(config)
        name = config.name or f"{config.method}-s{config.seed}-{time.strftime('%Y%m%d-%H%M%S')}"
        if not main:  # process 0 alone creates and writes the run directory
            return _train_worker(spec, config, None, Path(config.run_root) / name)
        check_run_root(config.run_root)
        run_dir = RunDir(config.run_root, name)
    if not main:
        config = run_dir.load_config(spec.config_class)
        if iterations is not None:
            config = dataclasses.replace(config, iterations=iterations)
        return _train_worker(spec, config, run_dir.path / "checkpoints", run_dir.path)
    with training_session(run_dir, quiet) as session:
        if resume:
            stored = run_dir.load_config(spec.config_class)
            config = stored
            if iterations is not None:
                config = dataclasses.replace(config, iterations=iterations)
        session.say(f"run directory: {run_dir.path}")
        trainer = spec.validate(config)
        store = run_dir.checkpoints(max_to_keep=config.keep_checkpoints)
        start, state, extra = _restore(spec, trainer, store if resume else None)
        if state is None and spec.init_early:
            state = spec.init(config, trainer)
        if resume:
            check_resume_iterations(config.iterations, start, run_dir.path)
            if config != stored:  # the stored config, with more iterations
                atomic_write_json(run_dir.config_path, config_to_dict(config))
            session.say(
                f"resumed from step {start} (of {config.iterations})"
                if start
                else "no checkpoint yet: starting from step 0"
            )
        else:
            run_dir.write_config(config)
        if state is None:
            state = spec.init(config, trainer)
        logger = run_dir.metrics(
            tensorboard=config.tensorboard, truncate_after=start if resume else None
        )
        try:
            run_dir.write_json("manifest.json", {**spec.manifest(config), "version": __version__})
            wall0 = _resumed_wall_s(extra, logger, start)
            stop, step = _loop(spec, config, trainer, state, start, store, logger, session, wall0)
        finally:
            logger.close()
        if stop == "interrupted":
            raise TrainingInterrupted(step, run_dir.path)
    return run_dir.path


def _resumed_wall_s(extra: dict[str, Any], logger: Any, start: int) -> float:
    """Wall-clock seconds a resumed run had spent up to its checkpoint (0 for a new run): the
    checkpoint's ``wall_s``, else (older checkpoints) that of the metrics record at its step."""
    if start == 0:
        return 0.0
    if isinstance(extra.get("wall_s"), int | float):
        return float(extra["wall_s"])
    last = logger.last_record if logger is not None else None
    if last is not None and last.get("step") == start and "wall_s" in last:
        return float(last["wall_s"])
    return 0.0


def _restore(
    spec: TrainerSpec, trainer: Any, store: CheckpointStore | None
) -> tuple[int, Any, dict[str, Any]]:
    """(start iteration, state on the run's devices, the checkpoint's extra JSON) of the newest
    checkpoint in ``store``; (0, None, {}) without one. A run stored before a reward term
    existed resumes with that term's episode sums at zero."""
    if store is not None:
        restored = store.restore_latest(spec.abstract_state(trainer), is_reward_metric)
        if restored is not None:
            start, state, extra = restored
            return start, spec.place(trainer, state), extra
    return 0, None, {}


def _train_worker(spec: TrainerSpec, config: Any, checkpoints: Path | None, path: Path) -> Path:
    """A non-zero process of a multi-process run: same computation, writes nothing."""
    trainer = spec.validate(config)
    store = None
    if checkpoints is not None and checkpoints.is_dir():
        store = CheckpointStore(checkpoints, max_to_keep=None, create=False)
    start, state, _ = _restore(spec, trainer, store)
    if state is None:
        state = spec.init(config, trainer)
    with training_session(None, quiet=True) as session:
        _loop(spec, config, trainer, state, start, None, None, session, 0.0)
    return path


def _loop(
    spec: TrainerSpec,
    config: Any,
    trainer: Any,
    state: Any,
    start: int,
    store: CheckpointStore | None,
    logger: MetricsLogger | None,
    session: TrainingSession,
    wall0: float,
) -> tuple[str, int]:
    """Iterations ``start..config.iterations``; ``store`` / ``logger`` None on other processes
    than 0 (they still take part in the collective gather of a checkpoint). Returns why it
    stopped (``"done"``, ``"time"``: the time limit, ``"interrupted"``: Ctrl-C; the last two
    after a checkpoint) and the last step. ``wall0``: wall-clock seconds of the run before
    ``start``. Ctrl-C before the first iteration raises KeyboardInterrupt."""
    processes = jax.process_count() if spec.multi_process else 1
    step_fn = spec.iteration(config, trainer)
    t_start = time.time()  # wall_s and the time limit count the compilation
    compile_ahead = spec.compile_ahead(config, trainer, state, start)
    if compile_ahead is not None:
        print_compile_time(session.say, *compile_ahead)
    if session.stop_requested and processes == 1:
        raise KeyboardInterrupt
    progress = ProgressTracker(
        config.iterations, start_step=start,
        time_left_s=config.time_limit_s - (time.time() - t_start) if config.time_limit_s > 0
        else None,
    )  # fmt: skip
    shown_keys = spec.progress_keys(config)
    stop, step = "done", start
    for it in range(start, config.iterations):
        state, host = step_fn(state, it)
        host["wall_s"] = wall0 + time.time() - t_start
        host.update(spec.late_metrics(config, trainer, state, it))
        if logger is not None:
            logger.log(it + 1, host)
        if not session.quiet:
            shown = {k: host[k] for k in shown_keys if k in host}
            line = progress.line(it + 1, {"env steps/s": host["env_steps_per_s"], **shown})
            print(line, flush=True)
        out_of_time = config.time_limit_s > 0 and time.time() - t_start > config.time_limit_s
        flags = np.asarray([out_of_time, session.stop_requested])
        if processes > 1:  # every process must stop at the same iteration
            flags = np.asarray(multihost_utils.broadcast_one_to_all(flags))
        out_of_time, interrupted = bool(flags[0]), bool(flags[1])
        step = it + 1
        last = step == config.iterations
        if step % config.checkpoint_every == 0 or last or out_of_time or interrupted:
            # collective when multi-process
            saved = distributed.to_host(state) if spec.multi_process else state
            if store is not None:
                extra = {
                    "iteration": step,
                    "env_steps": host["env_steps"],
                    "wall_s": host["wall_s"],  # a resumed run's wall clock goes on from here
                }
                store.save(step, saved, extra)
        if interrupted and not last:
            stop = "interrupted"
            break
        if out_of_time:
            session.say(f"time limit {config.time_limit_s} s reached after {step} iterations")
            stop = "time"
            break
    return stop, step
