"""What an evaluation writes into ``--out``: the Table III markdown, results.csv / .json, the
per-episode, latent and trajectory arrays, the figures, and the checks and clean-up of the
output directory (:data:`OUTPUT_NAMES`).
"""

from __future__ import annotations

import dataclasses
import json
import math
import re
from collections.abc import Sequence
from pathlib import Path
from typing import Any

import numpy as np

from faultquad.envs import faults
from faultquad.eval import metrics
from faultquad.eval.agents import EvaluationError, MBSpec, Protocol
from faultquad.eval.sweep import SweepResult
from faultquad.training import metrics_log
from faultquad.training.rundir import writable_dir_problem

TRAJECTORY_STRIDE = 5  # control steps between the saved trajectory points (0.1 s)

# Every file evaluate writes into --out (the only ones --overwrite deletes).
OUTPUT_NAMES: tuple[str, ...] = (
    "table.md", "results.csv", "results.json", "episodes.npz", "latents.npz", "fig_latents.png",
    "latents.md", "trajectories.npz", "fig2_trajectories.png", "fig3_rewards.png",
    "fig4_snapshots.png",
)  # fmt: skip


def protocol_text(protocol: Protocol, ctrl_dt: float) -> str:
    """The context methods' adaptation, in words (the table header)."""
    if protocol.kind == "explore":
        return (
            f"context methods: exploration rollout of {protocol.explore_steps} steps "
            f"({protocol.explore_steps * ctrl_dt:g} s, z = prior "
            f"{'mean' if protocol.explore_z == 'mean' else 'sample'}, {protocol.explore_policy} "
            "policy), then the scored episode from a fresh reset with the posterior-mean z "
            "(deterministic policy)"
        )
    return (
        f"context methods: online adaptation, z = posterior mean of the episode's newest "
        f"{protocol.online_context or 'context_size'} transitions, updated every step "
        "(deterministic policy)"
    )


def adaptation_text(results: dict[str, SweepResult], protocol: Protocol, ctrl_dt: float) -> str:
    """The table header's adaptation sentence for the kinds of sources present."""
    sources = [r.source for r in results.values()]
    parts = []
    if any(s.latent_size > 0 for s in sources):
        parts.append(protocol_text(protocol, ctrl_dt))
    if any(isinstance(s.agent, MBSpec) for s in sources):
        parts.append(
            "GrBAL/ReBAL: online model adaptation before every step (GrBAL: one inner SGD step "
            "on the last M transitions; ReBAL: recurrent state), MPC, no exploration"
        )
    parts.append("non-context methods and reference: none")
    return "; ".join(parts)


def results_meta(
    results: dict[str, SweepResult],
    lock_spec: str,
    episodes: int,
    seed: int,
    protocol: Protocol,
) -> dict[str, Any]:
    """results.json's ``"_meta"``: the sweep's settings and, per method, its source, seeds and
    adaptation."""
    first = next(iter(results.values()))
    return {
        "locks": list(first.locks),
        "lock_spec": lock_spec,
        "episode_length_s": first.duration,
        "control_steps": first.n_steps,
        "ctrl_dt": first.duration / first.n_steps,
        "v_d": first.v_d,
        "episodes_per_seed": episodes,
        "eval_seed": seed,
        "protocol": dataclasses.asdict(protocol),
        "aggregation": "episodes averaged per seed; mean and population std over seeds",
        "methods": {
            name: {
                "source": r.source.kind,
                "path": r.source.path,
                "seeds": r.num_seeds,
                "seed_axis": r.seed_axis,
                "adaptation": r.source.agent.adaptation(protocol),
                "nan_resets": int(r.records["nan_reset"].sum()),
                "wall_s": round(r.wall_s, 3),
                **r.source.info,
            }
            for name, r in results.items()
        },
    }


def reward_curves(run_dir: str | Path, x: str = "env_steps") -> list[tuple[np.ndarray, np.ndarray]]:
    """Per-seed (x, episode return) curves from a run's ``metrics.jsonl`` (or the gzipped copy
    ``metrics.jsonl.gz`` of stored results); ``x`` is
    ``"env_steps"`` (that seed's env steps) or ``"wall_s"`` (the run's wall-clock seconds since
    its start, compilation included, shared by its seeds).

    The logged ``env_steps`` of a run with K vmapped seeds (``episode_return/seed<k>`` keys) is
    the total over the seeds; each seed's curve is put on its own K-th of it.
    """
    if x not in ("env_steps", "wall_s"):
        raise ValueError(f"x must be 'env_steps' or 'wall_s', got {x!r}")
    path = Path(run_dir)
    try:
        recs = metrics_log.read_metrics(path)
    except FileNotFoundError as e:
        raise EvaluationError(f"{e} (no training metrics)") from None
    keys = metrics_log.seed_return_keys(recs)
    if x == "wall_s":
        if any("wall_s" not in r for r in recs):
            raise EvaluationError(f"{path}: a record has no wall_s (no wall-clock curve)")
        steps = np.array([float(r["wall_s"]) for r in recs])
    else:
        steps = np.array([float(r.get("env_steps", r["step"])) for r in recs]) / len(keys)
    out = []
    for k in keys:
        y = np.array([float(r[k]) if r.get(k) is not None else math.nan for r in recs])
        out.append((steps, y))
    return out


def render_snapshot_strip(
    results: dict[str, SweepResult], lock: str, path: Path, frames: int = 6
) -> Path:
    """fig4: one rendered strip per method (episode 0 of seed 0 under ``lock``), stacked."""
    import matplotlib.pyplot as plt

    from faultquad.envs import robot
    from faultquad.eval import figures

    model = robot.load_model("scene.xml")
    strips = []
    for i, (name, res) in enumerate(results.items()):
        li = res.locks.index(lock)
        qpos = res.records["qpos"][li, 0, 0]
        one = path.with_name(f"{path.stem}_{i}.png")
        figures.render_snapshots(model, qpos, one, n=frames)
        strips.append((name, plt.imread(one)))
        one.unlink()
    fig, axes = plt.subplots(len(strips), 1, figsize=(12, 2.2 * len(strips)), squeeze=False)
    for ax, (name, img) in zip(axes[:, 0], strips, strict=True):
        ax.imshow(img)
        ax.set_axis_off()
        ax.set_title(f"{name} — {lock}", fontsize=9)
    fig.tight_layout()
    fig.savefig(path, dpi=150, bbox_inches="tight")
    plt.close(fig)
    return path


def _subsample_path(xy: np.ndarray) -> np.ndarray:
    """``(N, T, 2)`` -> every TRAJECTORY_STRIDE-th point along T, the last point always kept."""
    idx = np.arange(0, xy.shape[1], TRAJECTORY_STRIDE)
    if idx[-1] != xy.shape[1] - 1:
        idx = np.append(idx, xy.shape[1] - 1)
    return np.asarray(xy)[:, idx]


def latent_table(latents: dict[str, dict[str, np.ndarray]], train_locks: Sequence[str]) -> str:
    """Markdown: per method and lock, how far the lock's mean z lies from the nearest training
    lock's and how widely its episodes spread (:func:`faultquad.eval.figures.latent_separation`,
    per seed, then mean and range over seeds)."""
    from faultquad.eval import figures

    lines = [
        "# Inferred z per lock (units: mean distance between the training locks' mean z)",
        "",
        "nearest: distance of the lock's mean z to the nearest training lock's; spread: RMS "
        "distance of its episodes' z to their mean. Mean over seeds [min, max].",
        "",
        "| method | lock | nearest | spread |",
        "| --- | --- | --- | --- |",
    ]
    for method, by_lock in latents.items():
        if sum(k in train_locks for k in by_lock) < 2:
            continue
        seeds = min(np.shape(v)[0] for v in by_lock.values())
        per_seed = [
            figures.latent_separation({k: v[s] for k, v in by_lock.items()}, train_locks)
            for s in range(seeds)
        ]
        for lock in by_lock:
            cells = []
            for key in ("nearest", "spread"):
                vals = np.array([p[lock][key] for p in per_seed])
                cells.append(f"{vals.mean():.2f} [{vals.min():.2f}, {vals.max():.2f}]")
            lines.append(f"| {method} | {lock} | {cells[0]} | {cells[1]} |")
    return "\n".join(lines) + "\n"


def write_outputs(
    results: dict[str, SweepResult],
    out_dir: Path,
    protocol: Protocol,
    meta: dict[str, Any],
) -> dict[str, Path]:
    """table.md, results.csv, results.json (+ _meta), episodes.npz, latents.npz + latents.md +
    fig_latents.png (context methods), trajectories.npz, fig2_trajectories.png."""
    from faultquad.eval import figures

    first = next(iter(results.values()))
    locks = list(first.locks)
    table = {name: metrics.summarize(res.per_episode) for name, res in results.items()}
    paths = metrics.write_results(table, out_dir, locks=locks)
    ctrl_dt = first.duration / first.n_steps
    header = (
        f"# Table III — {first.duration:g} s episodes ({first.n_steps} control steps), "
        f"v_d = {first.v_d} m/s (ideal {first.v_d * first.duration:g} m)\n\n"
        f"mean ± std over seeds (episodes averaged per seed, population std); "
        + "; ".join(
            f"{n}: {r.num_seeds} × {r.episodes} episodes ({r.seed_axis})"
            for n, r in results.items()
        )
        + f".\nAdaptation: {adaptation_text(results, protocol, ctrl_dt)}.\n\n"
    )
    paths["table"].write_text(
        header + metrics.table3_markdown(table, locks=locks), encoding="utf-8"
    )
    tree = json.loads(paths["json"].read_text(encoding="utf-8"))
    tree["_meta"] = meta
    paths["json"].write_text(json.dumps(tree, indent=2) + "\n", encoding="utf-8")
    arrays = {
        f"{name}/{lock}/{crit}": v
        for name, res in results.items()
        for lock, crits in res.per_episode.items()
        for crit, v in crits.items()
    }
    paths["episodes"] = out_dir / "episodes.npz"
    np.savez(paths["episodes"], **arrays)
    by_method = {  # context methods: the z each scored episode acted with, (seeds, episodes, L)
        name: {lock: res.records["z"][i] for i, lock in enumerate(res.locks)}
        for name, res in results.items()
        if "z" in res.records
    }
    if by_method:
        paths["latents"] = out_dir / "latents.npz"
        np.savez(
            paths["latents"],
            **{f"{m}/{lock}": z for m, by_lock in by_method.items() for lock, z in by_lock.items()},
        )
        front = faults.parse_fault_set("train").names
        paths["fig_latents"] = figures.plot_latents(by_method, out_dir / "fig_latents.png", front)
        paths["latents_table"] = out_dir / "latents.md"
        paths["latents_table"].write_text(latent_table(by_method, front), encoding="utf-8")
    trajs = {
        name: {
            lock: res.records["xy"][i].reshape((-1,) + res.records["xy"].shape[-2:])
            for i, lock in enumerate(res.locks)
        }
        for name, res in results.items()
    }
    # Top-view base paths for later merging (experiments/merge_results.py): every
    # TRAJECTORY_STRIDE-th point and the last, float32, keys method/lock, (seeds x episodes, T, 2).
    paths["trajectories"] = out_dir / "trajectories.npz"
    np.savez_compressed(
        paths["trajectories"],
        **{
            f"{name}/{lock}": _subsample_path(xy).astype(np.float32)
            for name, by_lock in trajs.items()
            for lock, xy in by_lock.items()
        },
    )
    paths["fig2"] = figures.plot_trajectories(
        trajs, out_dir / "fig2_trajectories.png", locks=locks, v_d=first.v_d,
        duration=first.duration,
    )  # fmt: skip
    return paths


def check_out_dir(out: Path, overwrite: bool = False) -> None:
    """EvaluationError, before any sweep runs, unless ``out`` is (or can be made) a writable
    directory that is new or empty (or ``overwrite``)."""
    if out.exists() and not out.is_dir():
        raise EvaluationError(f"--out {out}: exists and is not a directory")
    problem = writable_dir_problem(out)
    if problem is not None:
        raise EvaluationError(f"--out {out}: {problem}")
    if out.is_dir() and any(out.iterdir()) and not overwrite:
        raise EvaluationError(
            f"--out {out}: exists and is not empty; give a new directory, or --overwrite to "
            f"replace the files of an earlier sweep there ({', '.join(OUTPUT_NAMES)}; other "
            "files are kept)"
        )


def clear_outputs(out_dir: Path) -> list[Path]:
    """Delete the :data:`OUTPUT_NAMES` files (and fig4's per-method leftovers) in ``out_dir``;
    returns the paths deleted. Nothing else there is touched."""
    names = set(OUTPUT_NAMES)
    gone = []
    for f in sorted(out_dir.iterdir()) if out_dir.is_dir() else []:
        if f.is_file() and (
            f.name in names or re.fullmatch(r"fig4_snapshots_\d+\.png", f.name) is not None
        ):
            f.unlink()
            gone.append(f)
    return gone
