"""Metric logs and progress lines of a training run.

`MetricsLogger` appends each record to ``metrics.jsonl`` (the source of truth), ``metrics.csv``
and TensorBoard ``tb/``; `read_metrics` reads the records back (also gzipped, as stored results
keep them); `ProgressTracker` and `format_progress` make the terminal's lines.
"""

from __future__ import annotations

import csv
import gzip
import io
import json
import logging
import math
import os
import time
import warnings
from collections.abc import Iterable, Mapping
from pathlib import Path
from typing import Any

import jax
import numpy as np

from faultquad.training.atomic_files import _atomic_write_bytes

__all__ = [
    "MetricsLogger",
    "ProgressTracker",
    "format_progress",
    "read_metrics",
    "PER_SEED_METRICS",
    "seed_mean_metrics",
    "seed_return_keys",
]

METRICS_FILE = "metrics.jsonl"
SEED_RETURN_PREFIX = "episode_return/seed"  # + k: seed k's return in a vmapped run's records


def _parse_records(text: str, source: Path) -> tuple[list[dict[str, Any]], bool, bool]:
    """(records, blank_lines, torn_last) of a metrics log's text: blank lines and a last line
    that is not valid JSON (a torn write of a killed process, or a record a live run is
    writing) are left out; any other invalid line is a ValueError naming ``source`` and the
    line."""
    lines = text.splitlines()
    records: list[dict[str, Any]] = []
    blank = torn = False
    for i, line in enumerate(lines):
        if not line.strip():
            blank = True
            continue
        try:
            records.append(json.loads(line))
        except ValueError:
            if i < len(lines) - 1:
                raise ValueError(f"{source}: line {i + 1} is not valid JSON") from None
            torn = True
    return records, blank, torn


def read_metrics(run_or_file: str | Path) -> list[dict[str, Any]]:
    """The records of a run's metrics log, oldest first.

    ``run_or_file``: a run directory (its ``metrics.jsonl``, else the gzipped copy
    ``metrics.jsonl.gz`` that stored results keep) or either file itself (``.gz``: gzipped).
    A last line that is not valid JSON (a record being written by a live run) is left out; any
    other is a ValueError. FileNotFoundError names the paths tried."""
    path = Path(run_or_file)
    tried = [path / METRICS_FILE, path / f"{METRICS_FILE}.gz"] if path.is_dir() else [path]
    for candidate in tried:
        if candidate.is_file():
            raw = candidate.read_bytes()
            text = gzip.decompress(raw) if candidate.suffix == ".gz" else raw
            return _parse_records(text.decode("utf-8"), candidate)[0]
    raise FileNotFoundError(f"no metrics log: none of {[str(t) for t in tried]} exists")


def seed_return_keys(records: Iterable[Mapping[str, Any]]) -> list[str]:
    """The keys of each seed's training return in a run's records, in seed order
    (``episode_return/seed0``, ``.../seed1``, ...); ``["episode_return"]`` for a single-seed
    run, which logs only the mean."""
    keys = {k for r in records for k in r if k.startswith(SEED_RETURN_PREFIX)}
    return sorted(keys, key=lambda k: int(k.removeprefix(SEED_RETURN_PREFIX))) or ["episode_return"]


class _TBWriter:
    """TensorBoard scalars through tensorboardX's public ``SummaryWriter`` (no TensorFlow)."""

    def __init__(self, logdir: Path, purge_step: int | None = None) -> None:
        """``purge_step``: TensorBoard drops the events of earlier files at steps >= it (a
        resumed run's steps after its checkpoint), as the writer's `SessionLog.START` at that
        step says."""
        from tensorboardX import SummaryWriter

        # a NaN metric (e.g. no episode finished yet) is written as NaN, without a log line
        logging.getLogger("tensorboardX.x2num").setLevel(logging.ERROR)
        self._writer = SummaryWriter(logdir=str(logdir), purge_step=purge_step)
        self._writer.flush()

    def scalars(self, step: int, values: Mapping[str, float], wall_time: float) -> None:
        for tag, value in values.items():
            self._writer.add_scalar(tag, value, global_step=step, walltime=wall_time)
        self._writer.flush()

    def close(self) -> None:
        self._writer.close()


#: Metrics a vmapped run also logs per seed, as ``<metric>/seed<k>``: a seed that learns apart
#: from the others (one that takes off late or never) shows in its own return, falls, entropy
#: temperature, policy entropy and log-std, critic TD error and residual size, not in their
#: means.
PER_SEED_METRICS = (
    "episode_return", "fall_rate", "alpha", "policy/entropy", "policy/policy_log_std",
    "critic/td_abs", "policy/action_abs",
)  # fmt: skip


def seed_mean_metrics(metrics: Mapping[str, Any]) -> dict[str, float]:
    """One iteration's metrics on the host: each the NaN-ignoring mean over the seeds (a leading
    axis of vmapped seeds, or a scalar for one), plus ``<metric>/seed<k>`` per seed for the
    :data:`PER_SEED_METRICS` (``episode_return/seed<k>``, ...)."""
    out: dict[str, float] = {}
    for k, v in metrics.items():
        v = np.asarray(v, np.float64)
        out[k] = float(np.nanmean(v)) if np.any(np.isfinite(v)) else float("nan")
        if k in PER_SEED_METRICS and v.ndim == 1 and v.size > 1:
            for i, x in enumerate(v):
                out[f"{k}/seed{i}"] = float(x)
    return out


def _scalar(key: str, value: Any) -> int | float | bool | str:
    if isinstance(value, bool | int | float | str):
        return value
    if isinstance(value, np.generic | np.ndarray | jax.Array) and np.size(value) == 1:
        return np.asarray(value).reshape(()).item()
    raise TypeError(
        f"metric '{key}': expected a number or a size-1 array, got {type(value).__name__}"
    )


class MetricsLogger:
    """Append metrics to `metrics.jsonl` (source of truth), `metrics.csv` and TensorBoard `tb/`.

    Every `log` call writes one JSON record `{"step", "time", **metrics}` and flushes. The CSV
    header is the union of keys in first-seen order; a record with new keys rewrites the CSV
    (atomically) with the wider header, missing cells stay empty. On reopening an existing log,
    a torn last line (from a kill) is dropped and `truncate_after=step` drops records newer than
    the checkpoint being resumed (TensorBoard too: its viewer purges the old events at steps >
    `step`). `last_record` is the newest record kept. NaN/inf are written as Python's json does
    (`NaN`, `Infinity`). TensorBoard is optional: if it cannot be imported a warning is issued
    and it is skipped.
    """

    def __init__(
        self,
        directory: str | os.PathLike,
        *,
        tensorboard: bool = True,
        truncate_after: int | None = None,
    ) -> None:
        self.dir = Path(directory)
        self.dir.mkdir(parents=True, exist_ok=True)
        self.jsonl_path = self.dir / METRICS_FILE
        self.csv_path = self.dir / "metrics.csv"
        records = self._load_existing(truncate_after)
        self.last_record: dict[str, Any] | None = records[-1] if records else None
        self._fields: list[str] = []
        for r in records:
            self._add_fields(r)
        if records or self.csv_path.exists():
            self._rewrite_csv(records)
        self._jsonl = open(self.jsonl_path, "a", encoding="utf-8")  # noqa: SIM115
        self._csv = open(self.csv_path, "a", encoding="utf-8", newline="")  # noqa: SIM115
        self._tb: _TBWriter | None = None
        if tensorboard:
            try:
                purge = None if truncate_after is None else truncate_after + 1
                self._tb = _TBWriter(self.dir / "tb", purge_step=purge)
            except ImportError as e:
                warnings.warn(
                    f"TensorBoard event writer unavailable ({e}); logging JSONL/CSV only",
                    RuntimeWarning,
                    stacklevel=2,
                )

    def _load_existing(self, truncate_after: int | None) -> list[dict[str, Any]]:
        if not self.jsonl_path.exists():
            return []
        records, changed, torn = _parse_records(
            self.jsonl_path.read_text(encoding="utf-8"), self.jsonl_path
        )
        if torn:  # a killed process's last write
            warnings.warn(
                f"{self.jsonl_path}: dropping incomplete last line", RuntimeWarning, stacklevel=3
            )
        if truncate_after is not None:
            kept = [r for r in records if r.get("step", -1) <= truncate_after]
            changed = changed or len(kept) < len(records)
            records = kept
        if changed or torn:
            text = "".join(json.dumps(r) + "\n" for r in records)
            _atomic_write_bytes(self.jsonl_path, text.encode())
        return records

    def _add_fields(self, rec: Mapping[str, Any]) -> bool:
        new = [k for k in rec if k not in self._fields]
        self._fields.extend(new)
        return bool(new)

    def _rewrite_csv(self, records: Iterable[Mapping[str, Any]]) -> None:
        buf = io.StringIO()
        w = csv.DictWriter(buf, fieldnames=self._fields, restval="", lineterminator="\n")
        w.writeheader()
        w.writerows(records)
        _atomic_write_bytes(self.csv_path, buf.getvalue().encode())

    def log(self, step: int, metrics: Mapping[str, Any]) -> dict[str, Any]:
        """Write one record; return it."""
        for reserved in ("step", "time"):
            if reserved in metrics:
                raise ValueError(f"metric name '{reserved}' is reserved")
        now = time.time()
        rec: dict[str, Any] = {"step": int(step), "time": round(now, 3)}
        rec.update({str(k): _scalar(str(k), v) for k, v in metrics.items()})
        self._jsonl.write(json.dumps(rec) + "\n")
        self._jsonl.flush()
        if self._add_fields(rec):
            self._csv.close()
            with open(self.jsonl_path, encoding="utf-8") as fh:
                self._rewrite_csv(json.loads(line) for line in fh if line.strip())
            self._csv = open(self.csv_path, "a", encoding="utf-8", newline="")  # noqa: SIM115
        else:
            csv.DictWriter(
                self._csv, fieldnames=self._fields, restval="", lineterminator="\n"
            ).writerow(rec)
            self._csv.flush()
        if self._tb is not None:
            nums = {
                k: float(v)
                for k, v in rec.items()
                if k not in ("step", "time") and isinstance(v, int | float)
            }
            if nums:
                self._tb.scalars(int(step), nums, now)
        return rec

    def close(self) -> None:
        """Flush and close all files."""
        self._jsonl.close()
        self._csv.close()
        if self._tb is not None:
            self._tb.close()
            self._tb = None

    def __enter__(self) -> MetricsLogger:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()


def _fmt_duration(seconds: float) -> str:
    if not math.isfinite(seconds) or seconds < 0:
        return "--:--:--"
    s = int(round(seconds))
    d, s = divmod(s, 86400)
    h, s = divmod(s, 3600)
    m, s = divmod(s, 60)
    return (f"{d}d " if d else "") + f"{h:02d}:{m:02d}:{s:02d}"


def _fmt_num(v: Any) -> str:
    if isinstance(v, bool) or not isinstance(v, int | float | np.number):
        return str(v)
    v = float(v)
    if not math.isfinite(v):
        return str(v)
    a = abs(v)
    if a >= 1e6:
        return f"{v / 1e6:.2f}M"
    if a >= 1e4:
        return f"{v / 1e3:.1f}k"
    if a >= 100 or v == int(v):
        return f"{v:.0f}" if v == int(v) else f"{v:.1f}"
    return f"{v:.4g}"


def format_progress(
    step: int,
    total_steps: int | None,
    *,
    steps_per_s: float,
    elapsed_s: float,
    metrics: Mapping[str, Any] | None = None,
    eta_s: float | None = None,
) -> str:
    """One terminal line: `step 12,000/1,000,000 (1.2%) | 3.4 it/s | ret 12.3 | ... | eta`.

    A step is a training iteration; ``eta_s`` (default: the remaining steps at
    ``steps_per_s``) is shown when known."""
    parts = [
        f"step {step:,}"
        + (f"/{total_steps:,} ({100 * step / total_steps:.1f}%)" if total_steps else "")
    ]
    parts.append(f"{_fmt_num(steps_per_s)} it/s")
    for k, v in (metrics or {}).items():
        parts.append(f"{k} {_fmt_num(_scalar(k, v))}")
    parts.append(f"elapsed {_fmt_duration(elapsed_s)}")
    if eta_s is None and total_steps:
        eta_s = (total_steps - step) / steps_per_s if steps_per_s > 0 else float("inf")
    if eta_s is not None:
        parts.append(f"eta {_fmt_duration(max(eta_s, 0.0))}")
    return " | ".join(parts)


class ProgressTracker:
    """Turn (step, metrics) updates into progress lines; the rate over the last interval, the
    ETA from the rate since this process started (so a resumed run does not count restored
    steps), or from ``time_left_s`` (the run's wall-clock limit, seconds left when the tracker
    starts) when that ends the run first."""

    def __init__(
        self, total_steps: int | None, start_step: int = 0, time_left_s: float | None = None
    ) -> None:
        self.total_steps = total_steps
        self.time_left_s = time_left_s
        self._t0 = self._t_last = time.perf_counter()
        self._s0 = self._s_last = start_step

    def line(self, step: int, metrics: Mapping[str, Any] | None = None) -> str:
        now = time.perf_counter()
        dt = now - self._t_last
        rate = (step - self._s_last) / dt if dt > 0 else 0.0
        self._t_last, self._s_last = now, step
        elapsed = now - self._t0
        avg = (step - self._s0) / elapsed if elapsed > 0 else 0.0
        etas = []
        if self.total_steps and avg > 0:  # from the average rate, steadier than the last dt
            etas.append((self.total_steps - step) / avg)
        if self.time_left_s is not None:
            etas.append(self.time_left_s - elapsed)
        return format_progress(
            step, self.total_steps, steps_per_s=rate, elapsed_s=elapsed, metrics=metrics,
            eta_s=min(etas) if etas else None,
        )  # fmt: skip
