"""Orbax checkpoints of whole training states, with integrity manifests.

`CheckpointStore` saves, verifies and restores steps (`latest_valid_checkpoint` and
`restore_checkpoint` for a directory); its errors derive from `CheckpointError`;
`is_reward_metric` names the leaves a checkpoint written before a reward term existed may lack
(restored as zeros where a caller passes it as ``fill_missing``). Also here: the
routing of Orbax/absl/asyncio log records to DEBUG that `training_session` writes to train.log.
"""

from __future__ import annotations

import contextlib
import gc
import hashlib
import json
import logging
import math
import os
import re
import shutil
import sys
import threading
import time
import traceback
import uuid
import warnings
from collections.abc import Callable, Iterator, Mapping
from pathlib import Path
from typing import Any, TypeVar

import jax
import jax.numpy as jnp
import numpy as np

from faultquad.training.atomic_files import _atomic_write_bytes, _fsync_dir

__all__ = [
    "CheckpointCorruptError",
    "CheckpointError",
    "CheckpointMismatchError",
    "CheckpointSaveError",
    "CheckpointStore",
    "CheckpointWarning",
    "is_reward_metric",
    "latest_valid_checkpoint",
    "restore_checkpoint",
]

T = TypeVar("T")

MANIFEST_NAME = "faultquad_manifest.json"
_FORMAT = "faultquad-ckpt/1"
_STEP_LEAF = "step"


class CheckpointError(RuntimeError):
    """Base class for checkpoint problems."""


class CheckpointCorruptError(CheckpointError):
    """A checkpoint is incomplete or its contents do not match its manifest."""


class CheckpointMismatchError(CheckpointError):
    """A valid checkpoint does not fit the target pytree (structure, shape or dtype)."""


class CheckpointSaveError(CheckpointError):
    """A checkpoint could not be written (e.g. a full disk); its partial files were removed."""


class CheckpointWarning(UserWarning):
    """Emitted when corrupt/incomplete checkpoints are skipped or moved aside."""


_log = logging.getLogger("faultquad.runs")
# Libraries whose log records (Orbax logs through absl) are not for the terminal: while
# `_library_logs_to_debug` is active they are re-logged at DEBUG on `faultquad.runs`, which a
# `training_session` writes to the run's train.log (and which is silent otherwise).
_LIBRARY_LOGGERS = ("absl", "orbax", "asyncio")
_routing = threading.Lock()
_routing_depth = 0


class _ToDebugHandler(logging.Handler):
    def emit(self, record: logging.LogRecord) -> None:
        try:
            msg = record.getMessage()
        except Exception:  # a library's malformed record must not break a checkpoint
            msg = str(record.msg)
        _log.debug("[%s %s] %s", record.name, record.levelname, msg, exc_info=record.exc_info)


_TO_DEBUG = _ToDebugHandler()


@contextlib.contextmanager
def _library_logs_to_debug() -> Iterator[None]:
    """Route the `_LIBRARY_LOGGERS` to DEBUG records of `faultquad.runs` (reentrant)."""
    global _routing_depth
    with _routing:
        _routing_depth += 1
        saved = None
        if _routing_depth == 1:
            saved = {}
            for name in _LIBRARY_LOGGERS:
                lg = logging.getLogger(name)
                saved[name] = lg.propagate
                lg.propagate = False
                lg.addHandler(_TO_DEBUG)
    try:
        yield
    finally:
        with _routing:
            _routing_depth -= 1
            if saved is not None:
                for name, propagate in saved.items():
                    lg = logging.getLogger(name)
                    lg.removeHandler(_TO_DEBUG)
                    lg.propagate = propagate


def _is_closed_loop_noise(u: Any) -> bool:
    """tensorstore's completion callbacks calling into an asyncio loop that Orbax has already
    closed (after a failed read): one unraisable `RuntimeError('Event loop is closed')` each."""
    if not isinstance(u.exc_value, RuntimeError) or str(u.exc_value) != "Event loop is closed":
        return False
    frames = traceback.extract_tb(u.exc_traceback) if u.exc_traceback is not None else []
    return any(Path(f.filename).parts[-2:] == ("asyncio", "base_events.py") for f in frames)


_STORE_PATHS: set[str] = set()  # the directories of the CheckpointStores of this process


_NEVER_RETRIEVED = ("Task exception was never retrieved", "Future exception was never retrieved")


class _AbandonedReadFilter(logging.Filter):
    """On the ``asyncio`` logger: "Task/Future exception was never retrieved" of the reads
    Orbax abandons in a damaged checkpoint of ours (the error names its path) go to DEBUG on
    `faultquad.runs`; every other record passes. (Which of the two asyncio reports depends on
    timing: under load the reads' futures outlive their tasks.)"""

    def filter(self, record: logging.LogRecord) -> bool:
        exc = record.exc_info[1] if record.exc_info else None
        if (
            exc is not None
            and str(record.msg).startswith(_NEVER_RETRIEVED)
            and any(p in str(exc) for p in _STORE_PATHS)
        ):
            _log.debug("asyncio: %s", record.getMessage(), exc_info=record.exc_info)
            return False
        return True


_ABANDONED_READS = _AbandonedReadFilter()


def _install_unraisable_filter() -> None:
    """Send `_is_closed_loop_noise` to DEBUG on `faultquad.runs`; every other unraisable
    exception goes to the previous hook unchanged."""
    if getattr(sys.unraisablehook, "_faultquad_filter", False):
        return
    previous = sys.unraisablehook

    def hook(u: Any) -> None:
        if _is_closed_loop_noise(u):
            _log.debug(
                "asyncio after an Orbax read: %s",
                u.exc_value,
                exc_info=(u.exc_type, u.exc_value, u.exc_traceback),
            )
            return
        previous(u)

    hook._faultquad_filter = True  # type: ignore[attr-defined]
    sys.unraisablehook = hook


def _error_reason(e: BaseException) -> str:
    """One line for a failed write: the OS error if there is one (Orbax wraps it in text)."""
    if isinstance(e, OSError) and e.strerror:
        return e.strerror
    m = re.search(r"os_error_code='(\d+)'", str(e))
    if m:
        return os.strerror(int(m.group(1)))
    return f"{type(e).__name__}: {str(e).splitlines()[0][:300] if str(e) else ''}"


def _is_key(x: Any) -> bool:
    dt = getattr(x, "dtype", None)
    return dt is not None and jax.dtypes.issubdtype(dt, jax.dtypes.prng_key)


def _leaf_spec(x: Any) -> tuple[tuple[int, ...], str]:
    if hasattr(x, "shape") and hasattr(x, "dtype"):
        return tuple(int(d) for d in x.shape), str(x.dtype)
    a = np.asarray(x)
    return tuple(a.shape), str(a.dtype)


def _sha256(a: np.ndarray) -> str:
    return hashlib.sha256(np.ascontiguousarray(a).reshape(-1).view(np.uint8).data).hexdigest()


def _canonical(obj: Any) -> bytes:
    return json.dumps(obj, sort_keys=True, separators=(",", ":")).encode()


def _leaf_name(i: int) -> str:
    return f"{i:06d}"


#: Which target leaves (``jax.tree_util.keystr`` paths) a checkpoint may lack: restored as zeros.
FillMissing = Callable[[str], bool]

_REWARD_METRIC = re.compile(r"(?:\.metrics|\['metrics'\])\['reward/[^']+'\]$")


def is_reward_metric(path: str) -> bool:
    """Whether ``path`` is an env state's per-episode sum of one reward term
    (``...metrics['reward/<term>']``). A run stored before a term was added lacks its leaf; as
    a ``fill_missing`` it restores as zero (only the logged episode sums in flight at the
    checkpoint miss that term; nothing the policy or the learning reads)."""
    return _REWARD_METRIC.search(path) is not None


class CheckpointStore:
    """Orbax-backed store of whole-training-state pytrees with integrity manifests.

    Layout: `<path>/<step>/` is an Orbax step directory (items `state`: the pytree leaves as a
    flat dict `{"000000": array, ...}`; `extra`: JSON) plus `faultquad_manifest.json`, written
    atomically *after* Orbax finalised the step. The manifest holds the step, a structure
    signature, per-leaf key path / shape / dtype / sha256 and the sha256 of `extra`; it is the
    commit marker: a step without a manifest that verifies is incomplete and never loaded.
    Typed PRNG keys are stored as key data and re-wrapped; zero-size leaves live only in the
    manifest. Old steps are deleted only after the new manifest is durable, so at least one
    complete checkpoint survives a kill at any moment (also with `max_to_keep=1`).
    Single-process only.
    """

    def __init__(
        self, path: str | os.PathLike, max_to_keep: int | None = 3, *, create: bool = True
    ) -> None:
        import orbax.checkpoint as ocp

        if max_to_keep is not None and (
            not isinstance(max_to_keep, int) or isinstance(max_to_keep, bool) or max_to_keep < 1
        ):
            raise ValueError(f"max_to_keep must be a positive int or None, got {max_to_keep!r}")
        self.path = Path(path).absolute()
        if not create and not self.path.is_dir():
            raise FileNotFoundError(f"checkpoint directory '{self.path}' does not exist")
        self.path.mkdir(parents=True, exist_ok=True)
        self.max_to_keep = max_to_keep
        for trash in self.path.glob(".trash-*"):  # leftovers of an interrupted delete
            shutil.rmtree(trash, ignore_errors=True)
        self._ocp = ocp
        _install_unraisable_filter()
        _STORE_PATHS.add(str(self.path))
        logging.getLogger("asyncio").addFilter(_ABANDONED_READS)  # once: filters are a set
        options = ocp.CheckpointManagerOptions(
            max_to_keep=None,  # we delete old steps ourselves, after the new manifest is durable
            create=True,
            enable_async_checkpointing=False,
            cleanup_tmp_directories=True,
        )
        self._mgr = ocp.CheckpointManager(self.path, options=options, item_names=("state", "extra"))

    # -- listing -------------------------------------------------------------------------------
    def steps(self) -> list[int]:
        """Steps of all finalised Orbax step directories (valid or not), ascending."""
        self._mgr.reload()
        return sorted(int(s) for s in self._mgr.all_steps())

    def _dir(self, step: int) -> Path:
        return self.path / str(step)

    # -- save ----------------------------------------------------------------------------------
    def save(self, step: int, tree: Any, extra_json: Mapping[str, Any] | None = None) -> Path:
        """Synchronously save `tree` (any pytree of arrays/numbers) and JSON `extra_json`.

        Steps must increase. Existing steps >= `step` that do not verify (left by a killed run)
        are moved to `<path>/quarantine/`; a valid one raises `CheckpointError`.
        """
        if not isinstance(step, int | np.integer) or isinstance(step, bool) or step < 0:
            raise ValueError(f"step must be a non-negative int, got {step!r}")
        step = int(step)
        extra = dict(extra_json or {})
        try:
            extra_bytes = _canonical(extra)
        except (TypeError, ValueError) as e:
            raise TypeError(f"extra_json must be JSON-serialisable: {e}") from None
        flat, treedef = jax.tree_util.tree_flatten_with_path(tree)
        paths = [jax.tree_util.keystr(p) for p, _ in flat]
        raw = [jax.random.key_data(x) if _is_key(x) else x for _, x in flat]
        host = [np.asarray(x) for x in jax.device_get(raw)]
        entries, stored = [], {_STEP_LEAF: np.asarray(step, np.int64)}
        for i, ((_, x), path, a) in enumerate(zip(flat, paths, host, strict=True)):
            if a.dtype.kind in "OUSMm":
                raise TypeError(
                    f"checkpoint leaf {path}: unsupported type {type(x).__name__} ({a.dtype}); "
                    "leaves must be numeric arrays or numbers (put strings in extra_json)"
                )
            shape, dtype = _leaf_spec(x)
            entries.append(
                {
                    "path": path,
                    "shape": list(shape),
                    "dtype": dtype,
                    "key_impl": str(jax.random.key_impl(x)) if _is_key(x) else None,
                    "data_shape": list(a.shape),
                    "data_dtype": str(a.dtype),
                    "sha256": _sha256(a),
                }
            )
            if a.size:
                stored[_leaf_name(i)] = a
        manifest: dict[str, Any] = {
            "format": _FORMAT,
            "step": step,
            "num_leaves": len(entries),
            "structure": hashlib.sha256(
                _canonical([[e["path"], e["shape"], e["dtype"]] for e in entries])
            ).hexdigest(),
            "treedef": str(treedef),
            "leaves": entries,
            "extra_sha256": hashlib.sha256(extra_bytes).hexdigest(),
            "time": time.time(),
        }
        manifest["manifest_sha256"] = hashlib.sha256(_canonical(manifest)).hexdigest()

        self._clear_from(step)
        ocp = self._ocp
        with _library_logs_to_debug():
            try:
                ok = self._mgr.save(
                    step,
                    args=ocp.args.Composite(
                        state=ocp.args.PyTreeSave(stored), extra=ocp.args.JsonSave(extra)
                    ),
                    force=True,
                )
                self._mgr.wait_until_finished()
                if not ok or not self._dir(step).is_dir():
                    raise CheckpointError(f"Orbax did not save step {step} in '{self.path}'")
                self._write_manifest(self._dir(step), manifest)
            except Exception as e:  # a kill or Ctrl-C leaves it to the next start's cleanup
                raise self._save_failed(step, e) from e
        self._collect_garbage()
        return self._dir(step)

    def _save_failed(self, step: int, e: Exception) -> CheckpointSaveError:
        """Remove what a failed save of `step` left (Orbax's temporary directory, a step
        directory without manifest) once Orbax's writer threads have ended (a failed item
        does not stop the others); the error names the cause and the checkpoints kept."""
        _log.debug("saving checkpoint step %d in '%s' failed", step, self.path, exc_info=e)
        for t in threading.enumerate():
            if t is not threading.current_thread() and type(t).__module__.startswith("orbax."):
                threading.Thread.join(t, timeout=60)  # the base join: Orbax's re-raises
        for tmp in self.path.glob(f"{step}.orbax-checkpoint-tmp*"):
            shutil.rmtree(tmp, ignore_errors=True)
        partial = self._dir(step)
        if partial.is_dir() and not (partial / MANIFEST_NAME).is_file():
            shutil.rmtree(partial, ignore_errors=True)
        with contextlib.suppress(Exception):
            self._mgr.reload()
        kept = sorted(
            int(d.name)
            for d in self.path.iterdir()
            if d.name.isdigit() and (d / MANIFEST_NAME).is_file()
        )
        what = (
            f"kept the checkpoint(s) at step {', '.join(map(str, kept))}"
            if kept
            else "no earlier checkpoint exists"
        )
        return CheckpointSaveError(
            f"could not write checkpoint step {step} in '{self.path}' ({_error_reason(e)}); "
            f"removed its partial files, {what}"
        )

    def _write_manifest(self, step_dir: Path, manifest: dict[str, Any]) -> None:
        _atomic_write_bytes(step_dir / MANIFEST_NAME, json.dumps(manifest, indent=1).encode())

    def _clear_from(self, step: int) -> None:
        for s in [s for s in self.steps() if s >= step]:
            try:
                self._read_manifest(s)  # cheap check first; full verify only if it looks valid
                self.verify(s)
            except CheckpointCorruptError as e:
                stamp = f"{time.strftime('%Y%m%dT%H%M%S')}-{uuid.uuid4().hex[:6]}"
                dest = self.path / "quarantine" / f"{s}-{stamp}"
                dest.parent.mkdir(exist_ok=True)
                os.replace(self._dir(s), dest)
                _fsync_dir(self.path)
                self._mgr.reload()
                warnings.warn(
                    f"moved invalid checkpoint step {s} to '{dest}' before saving step {step}: {e}",
                    CheckpointWarning,
                    stacklevel=3,
                )
                continue
            raise CheckpointError(
                f"cannot save step {step} in '{self.path}': a valid checkpoint at step {s} "
                "already exists (steps must increase; move newer checkpoints away to roll back)"
            )

    def _collect_garbage(self) -> None:
        if self.max_to_keep is None:
            return
        steps = self.steps()
        committed = [s for s in steps if (self._dir(s) / MANIFEST_NAME).is_file()]
        keep = committed[-self.max_to_keep :]
        if not keep:
            return
        for s in steps:
            if s < keep[0]:
                trash = self.path / f".trash-{s}-{uuid.uuid4().hex[:6]}"
                os.replace(self._dir(s), trash)  # atomic: no half-deleted step dir is visible
                shutil.rmtree(trash, ignore_errors=True)
        _fsync_dir(self.path)
        self._mgr.reload()

    # -- verify / restore ----------------------------------------------------------------------
    def _read_manifest(self, step: int) -> dict[str, Any]:
        d = self._dir(step)
        if not d.is_dir():
            raise CheckpointCorruptError(f"step {step}: no directory '{d}'")
        mpath = d / MANIFEST_NAME
        if not mpath.is_file():
            raise CheckpointCorruptError(f"step {step}: no manifest (save did not complete)")
        try:
            manifest = json.loads(mpath.read_bytes())
            claimed = manifest.pop("manifest_sha256")
        except (ValueError, KeyError, AttributeError, TypeError):
            raise CheckpointCorruptError(f"step {step}: manifest is unreadable") from None
        if hashlib.sha256(_canonical(manifest)).hexdigest() != claimed:
            raise CheckpointCorruptError(f"step {step}: manifest checksum mismatch")
        if manifest.get("format") != _FORMAT or manifest.get("step") != step:
            raise CheckpointCorruptError(
                f"step {step}: manifest is for format {manifest.get('format')!r} step "
                f"{manifest.get('step')!r}"
            )
        return manifest

    def _check_target(
        self, step: int, manifest: dict[str, Any], target: Any, fill_missing: FillMissing | None
    ) -> None:
        flat, _ = jax.tree_util.tree_flatten_with_path(target)
        want = {jax.tree_util.keystr(p): _leaf_spec(x) for p, x in flat}
        have = {e["path"]: (tuple(e["shape"]), e["dtype"]) for e in manifest["leaves"]}
        if fill_missing is not None:
            want = {p: v for p, v in want.items() if p in have or not fill_missing(p)}
        problems = [f"missing in checkpoint: {p}" for p in want if p not in have]
        problems += [f"in checkpoint but not in target: {p}" for p in have if p not in want]
        problems += [
            f"{p}: checkpoint {have[p][0]} {have[p][1]} vs target {want[p][0]} {want[p][1]}"
            for p in want
            if p in have and have[p] != want[p]
        ]
        if not problems and list(want) != list(have):
            problems.append("leaf order differs (different container types?)")
        if problems:
            more = f" (+{len(problems) - 10} more)" if len(problems) > 10 else ""
            raise CheckpointMismatchError(
                f"checkpoint step {step} in '{self.path}' does not match the target pytree: "
                + "; ".join(problems[:10])
                + more
            )

    def _load(
        self, step: int, target: Any = None, fill_missing: FillMissing | None = None
    ) -> tuple[list[np.ndarray], dict, dict]:
        """Read and fully verify a step; returns (leaf arrays, extra, manifest)."""
        manifest = self._read_manifest(step)
        if target is not None:
            self._check_target(step, manifest, target, fill_missing)
        ocp = self._ocp
        names = [_STEP_LEAF] + [
            _leaf_name(i) for i, e in enumerate(manifest["leaves"]) if math.prod(e["data_shape"])
        ]
        rargs = {n: ocp.RestoreArgs(restore_type=np.ndarray) for n in names}
        failure = None
        try:
            with warnings.catch_warnings(), _library_logs_to_debug():
                warnings.simplefilter("ignore")
                r = self._mgr.restore(
                    step,
                    args=ocp.args.Composite(
                        state=ocp.args.PyTreeRestore(restore_args=rargs),
                        extra=ocp.args.JsonRestore(),
                    ),
                )
            state, extra = dict(r["state"]), r["extra"]
        except Exception as e:  # Orbax/tensorstore raise many types on damaged files
            _log.debug("Orbax could not read step %d in '%s'", step, self.path, exc_info=e)
            failure = f"step {step}: Orbax could not read it ({type(e).__name__}: {str(e)[:300]})"
        if failure is not None:
            # Not chained to Orbax's error: once it is gone, the read tasks Orbax abandoned
            # are collected here and asyncio's "Task exception was never retrieved" for each
            # goes to the debug log, not the terminal.
            with _library_logs_to_debug():
                gc.collect()
            raise CheckpointCorruptError(failure)
        if set(state) != set(names):
            raise CheckpointCorruptError(f"step {step}: stored leaves differ from the manifest")
        if int(np.asarray(state[_STEP_LEAF])) != step:
            raise CheckpointCorruptError(f"step {step}: stored step is {state[_STEP_LEAF]}")
        arrays = []
        for i, e in enumerate(manifest["leaves"]):
            dtype = jnp.dtype(e["data_dtype"])
            a = (
                np.asarray(state[_leaf_name(i)])
                if math.prod(e["data_shape"])
                else np.zeros(e["data_shape"], dtype)
            )
            if list(a.shape) != e["data_shape"] or a.dtype != dtype or _sha256(a) != e["sha256"]:
                raise CheckpointCorruptError(f"step {step}: leaf {e['path']} fails its checksum")
            arrays.append(a)
        if (
            not isinstance(extra, dict)
            or hashlib.sha256(_canonical(extra)).hexdigest() != manifest["extra_sha256"]
        ):
            raise CheckpointCorruptError(f"step {step}: extra_json fails its checksum")
        return arrays, extra, manifest

    def verify(self, step: int) -> None:
        """Fully read and check step `step`; raise `CheckpointCorruptError` naming the problem."""
        self._load(step)

    @staticmethod
    def _rebuild(target: Any, manifest: dict[str, Any], arrays: list[np.ndarray]) -> Any:
        """``target``'s structure filled from the stored leaves; a target leaf the checkpoint
        lacks (only those ``fill_missing`` allowed, see :meth:`_check_target`) becomes zeros."""
        flat, treedef = jax.tree_util.tree_flatten_with_path(target)
        stored = {e["path"]: (e, a) for e, a in zip(manifest["leaves"], arrays, strict=True)}
        out = []
        for path, t in flat:
            key = jax.tree_util.keystr(path)
            if key in stored:
                e, a = stored[key]
            else:
                shape, dtype = _leaf_spec(t)
                e, a = {"key_impl": None}, np.zeros(shape, dtype)
            sharding = getattr(t, "sharding", None)
            if e["key_impl"] is not None:
                v = jax.random.wrap_key_data(jnp.asarray(a), impl=e["key_impl"])
                v = jax.device_put(v, sharding) if sharding is not None else v
            elif isinstance(t, jax.Array | jax.ShapeDtypeStruct):
                v = jax.device_put(a, sharding) if sharding is not None else jnp.asarray(a)
            elif isinstance(t, np.ndarray):
                v = a
            elif isinstance(t, np.generic):
                v = a[()]
            elif isinstance(t, bool | int | float | complex):
                v = type(t)(a.item())
            else:
                v = jnp.asarray(a)
            out.append(v)
        return jax.tree_util.tree_unflatten(treedef, out)

    def restore(
        self, step: int, target: T, fill_missing: FillMissing | None = None
    ) -> tuple[T, dict[str, Any]]:
        """Restore step `step` into the structure of `target` (arrays or ShapeDtypeStructs).

        Raises `CheckpointCorruptError` if the step does not verify and
        `CheckpointMismatchError` if it does not fit `target`; a target leaf the step lacks is
        a mismatch unless ``fill_missing(path)`` is true for it (then it restores as zeros).
        """
        arrays, extra, manifest = self._load(step, target, fill_missing)
        return self._rebuild(target, manifest, arrays), extra

    def latest_valid_step(self) -> int | None:
        """Newest step that verifies (skipped ones are warned about), or None."""
        skipped: list[str] = []
        for s in reversed(self.steps()):
            try:
                self.verify(s)
            except CheckpointCorruptError as e:
                skipped.append(str(e))
                continue
            self._warn_skipped(skipped, s)
            return s
        self._warn_skipped(skipped, None)
        return None

    def _warn_skipped(self, skipped: list[str], chosen: int | None) -> None:
        if skipped:
            what = f"using step {chosen}" if chosen is not None else "no valid checkpoint left"
            warnings.warn(
                f"SKIPPED {len(skipped)} corrupt/incomplete checkpoint(s) in '{self.path}' "
                f"({what}): " + " | ".join(skipped),
                CheckpointWarning,
                stacklevel=3,
            )

    def restore_latest(
        self, target: T, fill_missing: FillMissing | None = None
    ) -> tuple[int, T, dict[str, Any]] | None:
        """Restore the newest checkpoint that verifies: `(step, tree, extra)`.

        Returns None if there are no checkpoints at all; raises `CheckpointCorruptError` if there
        are some but none verifies (never silently starts fresh), and `CheckpointMismatchError`
        at once if a verifying checkpoint does not fit `target` (not a reason to fall back;
        ``fill_missing`` as in :meth:`restore`).
        """
        steps = self.steps()
        if not steps:
            return None
        skipped: list[str] = []
        for s in reversed(steps):
            try:
                arrays, extra, manifest = self._load(s, target, fill_missing)
            except CheckpointCorruptError as e:
                skipped.append(str(e))
                continue
            self._warn_skipped(skipped, s)
            return s, self._rebuild(target, manifest, arrays), extra
        raise CheckpointCorruptError(
            f"no checkpoint in '{self.path}' verifies: " + " | ".join(skipped)
        )


def latest_valid_checkpoint(directory: str | os.PathLike) -> int | None:
    """Newest step in `directory` whose checkpoint verifies, or None (warns about skipped)."""
    if not Path(directory).is_dir():
        return None
    return CheckpointStore(directory, max_to_keep=None, create=False).latest_valid_step()


def restore_checkpoint(
    directory: str | os.PathLike, step: int, target: T
) -> tuple[T, dict[str, Any]]:
    """Restore and verify `step` from `directory` into `target`'s structure: `(tree, extra)`."""
    return CheckpointStore(directory, max_to_keep=None, create=False).restore(step, target)


def checkpoint_steps(directory: str | os.PathLike) -> list[int]:
    """Steps of the finalised checkpoints in `directory`, ascending ([] if it does not exist)."""
    if not Path(directory).is_dir():
        return []
    return CheckpointStore(directory, max_to_keep=None, create=False).steps()


def restore_run_checkpoint(
    directory: str | os.PathLike, target: T, step: int | None = None
) -> tuple[int, T]:
    """`(step, tree)` of a run's checkpoint `step`, or of its newest verified one (None); the
    reward-term sums a run stored before the term existed lacks restore as zeros
    (:func:`is_reward_metric`).

    Raises FileNotFoundError when `directory` holds no checkpoint or not `step` (naming the
    steps it holds), and CheckpointError when the checkpoint does not verify or fit `target`.
    """
    store = CheckpointStore(directory, max_to_keep=None, create=False)
    if step is None:
        restored = store.restore_latest(target, is_reward_metric)
        if restored is None:
            raise FileNotFoundError(f"no checkpoint in {directory}")
        return restored[0], restored[1]
    steps = store.steps()
    if step not in steps:
        held = ", ".join(map(str, steps)) or "none"
        raise FileNotFoundError(f"no checkpoint {step} in {directory} (it holds: {held})")
    return step, store.restore(step, target, is_reward_metric)[0]
