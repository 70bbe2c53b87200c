"""``python -m faultquad.evaluate``: batched Table III sweeps of trained policies (docs/method.md).

    python -m faultquad.evaluate SOURCE [SOURCE ...] --locks test --seeds 3 --episodes 64 --out DIR

A SOURCE is a PEARL/SAC or GrBAL/ReBAL run directory, a policy or dynamics-model export, or
``reference`` (:mod:`faultquad.eval.sources`); each one's sweep is one jitted program
(:mod:`faultquad.eval.sweep`) and :mod:`faultquad.eval.report` writes ``--out``. The adaptation
protocols, keys, seeds and outputs are described in docs/architecture.md (Evaluation).
"""

from __future__ import annotations

import argparse
import sys
from collections.abc import Sequence
from pathlib import Path
from typing import Any

from faultquad.common.cli import ArgumentParser
from faultquad.envs import faults
from faultquad.eval import report
from faultquad.eval.agents import PROTOCOLS, EvaluationError, MBSpec, Protocol
from faultquad.eval.sources import PolicySource, is_run_dir, load_source, with_mpc
from faultquad.eval.sweep import SweepResult, evaluate_source
from faultquad.training import distributed
from faultquad.training.checkpoints import CheckpointError, checkpoint_steps
from faultquad.training.config import ConfigError


def _unique_names(sources: list[PolicySource], names: list[str] | None) -> list[str]:
    result = [s.name for s in sources] if names is None else names
    dup = sorted({n for n in result if result.count(n) > 1})
    if dup:
        raise EvaluationError(
            f"method name(s) {', '.join(dup)} appear more than once; give --names"
        )
    bad = [n for n in result if not n or n.startswith("_")]
    if bad:
        raise EvaluationError(f"method names must be non-empty and not start with '_': {bad}")
    return result


def evaluate(
    sources: Sequence[str | PolicySource],
    locks: str = "test",
    seeds: int = 3,
    episodes: int = 64,
    out: str | Path | None = None,
    names: list[str] | None = None,
    protocol: Protocol | None = None,
    episode_length: float | None = None,
    seed: int = 0,
    reward_curves_fig: bool = False,
    snapshots: bool = False,
    snapshot_lock: str | None = None,
    quiet: bool = True,
    num_devices: int = 1,
    mpc: dict[str, Any] | None = None,
    overwrite: bool = False,
    checkpoints: str | None = None,
) -> dict[str, SweepResult]:
    """Evaluate every source on every lock; write the outputs into ``out`` (if given; on
    process 0 only): a new or empty directory, or with ``overwrite`` one whose earlier
    outputs (:data:`faultquad.eval.report.OUTPUT_NAMES`) are deleted first. ``num_devices``
    > 1 (0: all) shards every sweep over the devices. ``mpc`` (e.g. ``{"num_candidates":
    200}``) overrides the planner of GrBAL/ReBAL sources. ``checkpoints`` (``"all"`` or
    comma-separated iterations) evaluates each run directory at those checkpoints, one method
    per checkpoint named ``NAME@STEP`` (they share one compiled sweep); other sources as
    they are."""
    protocol = protocol or Protocol()
    fault_set = faults.parse_fault_set(locks)
    if out is not None:
        report.check_out_dir(Path(out), overwrite)
    if snapshot_lock is not None and snapshot_lock not in fault_set.names:
        raise EvaluationError(f"--snapshot-lock {snapshot_lock!r} is not among {fault_set.names}")
    if snapshots:
        from faultquad.eval import figures

        try:
            figures.gl_backend()
        except RuntimeError as e:
            raise EvaluationError(f"--snapshots needs off-screen rendering: {e}") from e
    if names is not None and len(names) != len(sources):
        raise EvaluationError(f"--names gives {len(names)} names for {len(sources)} sources")
    loaded, labels = _load_sources(sources, checkpoints)
    if not loaded:
        raise EvaluationError("no source to evaluate")
    if names is not None:
        names = [names[i] + label for i, label in labels]
    elif checkpoints is not None:
        names = [src.name + label for src, (_, label) in zip(loaded, labels, strict=True)]
    if mpc:
        if not any(isinstance(s.agent, MBSpec) for s in loaded):
            raise EvaluationError("--mpc-* options apply only to GrBAL/ReBAL sources; none given")
        loaded = [with_mpc(s, **mpc) if isinstance(s.agent, MBSpec) else s for s in loaded]
    method_names = _unique_names(loaded, names)
    results: dict[str, SweepResult] = {}
    for name, src in zip(method_names, loaded, strict=True):
        if not quiet and distributed.is_main_process():
            print(f"{name}: compiling and running its sweep ...", flush=True)
        res = evaluate_source(
            src, fault_set, seeds, episodes, protocol, episode_length, seed, snapshots,
            num_devices=num_devices,
        )  # fmt: skip
        results[name] = res
        if not quiet and distributed.is_main_process():
            print(
                f"{name}: {len(res.locks)} locks × {res.num_seeds} seeds × {res.episodes} "
                f"episodes in {res.wall_s:.1f} s (incl. compile)",
                flush=True,
            )
    durations = {round(r.duration, 9) for r in results.values()}
    if len(durations) > 1:
        raise EvaluationError(
            f"sources have different episode lengths {sorted(durations)} s; pass --episode-length"
        )
    if out is None or not distributed.is_main_process():
        return results
    out_dir = Path(out)
    out_dir.mkdir(parents=True, exist_ok=True)
    report.clear_outputs(out_dir)  # only with --overwrite is there anything to clear
    meta = report.results_meta(results, locks, episodes, seed, protocol)
    report.write_outputs(results, out_dir, protocol, meta)
    if reward_curves_fig:
        from faultquad.eval import figures

        curves = {
            name: report.reward_curves(r.source.path)
            for name, r in results.items()
            if r.source.kind in ("run", "mb")
        }
        if not curves:
            raise EvaluationError("--reward-curves needs at least one run directory source")
        figures.plot_reward_curves(curves, out_dir / "fig3_rewards.png")
    if snapshots:
        first = next(iter(results.values()))
        report.render_snapshot_strip(
            results, snapshot_lock or first.locks[0], out_dir / "fig4_snapshots.png"
        )
    return results


def _parse_checkpoints(checkpoints: str) -> list[int] | None:
    """``"all"`` -> None, ``"100,200"`` -> [100, 200]; EvaluationError otherwise."""
    if checkpoints.strip() == "all":
        return None
    try:
        steps = [int(s) for s in checkpoints.split(",")]
    except ValueError:
        steps = []
    if not steps or min(steps) < 0 or len(set(steps)) != len(steps):
        raise EvaluationError(
            f"--checkpoints {checkpoints!r}: expected 'all' or distinct comma-separated "
            "checkpoint iterations (e.g. 100,200)"
        )
    return steps


def _load_sources(
    sources: Sequence[str | PolicySource], checkpoints: str | None
) -> tuple[list[PolicySource], list[tuple[int, str]]]:
    """The loaded sources and, for each, (index of its SOURCE, name suffix): a run directory
    expands into one source per checkpoint (``@STEP``) when ``checkpoints`` is given."""
    steps = _parse_checkpoints(checkpoints) if checkpoints is not None else None
    runs = [isinstance(s, str) and is_run_dir(s) for s in sources]
    if checkpoints is not None and not any(runs):
        raise EvaluationError("--checkpoints applies only to run directories; no SOURCE is one")
    loaded: list[PolicySource] = []
    labels: list[tuple[int, str]] = []
    for i, (spec, run) in enumerate(zip(sources, runs, strict=True)):
        if isinstance(spec, PolicySource):
            loaded.append(spec)
            labels.append((i, ""))
        elif checkpoints is not None and run:
            held = checkpoint_steps(Path(spec) / "checkpoints")
            for step in held if steps is None else steps:
                loaded.append(load_source(spec, step))
                labels.append((i, f"@{step}"))
            if not held:
                raise EvaluationError(f"run directory {spec} has no checkpoint to evaluate")
        else:
            loaded.append(load_source(spec))
            labels.append((i, ""))
    return loaded, labels


def parse_args(argv: Sequence[str] | None) -> argparse.Namespace:
    p = ArgumentParser(
        prog="python -m faultquad.evaluate",
        description=__doc__.split("\n\n")[0],
        epilog="See docs/architecture.md (Evaluation) for the protocol details.",
        allow_abbrev=False,
    )
    p.add_argument(
        "sources",
        nargs="+",
        metavar="SOURCE",
        help="run directory (PEARL/SAC or GrBAL/ReBAL), export directory or 'reference'",
    )
    p.add_argument("--locks", default="test", help="fault spec list (faults.py syntax)")
    p.add_argument("--seeds", type=int, default=3, help="seeds per method (docs/architecture.md)")
    p.add_argument("--episodes", type=int, default=64, help="episodes per lock and seed")
    p.add_argument("--out", required=True, help="output directory (new or empty)")
    p.add_argument(
        "--overwrite",
        action="store_true",
        help="reuse a non-empty --out: delete the files an earlier sweep wrote there first",
    )
    p.add_argument("--names", default=None, help="comma-separated method names, one per SOURCE")
    p.add_argument(
        "--checkpoints",
        default=None,
        metavar="STEPS",
        help="evaluate each run directory at these checkpoint iterations ('all' or e.g. "
        "100,200), one method NAME@STEP per checkpoint (default: the newest only)",
    )
    p.add_argument("--protocol", choices=PROTOCOLS, default="explore", help="adaptation protocol")
    p.add_argument("--explore-steps", type=int, default=50, help="exploration control steps")
    p.add_argument("--explore-z", choices=("mean", "sample"), default="mean")
    p.add_argument(
        "--explore-policy", choices=("deterministic", "stochastic"), default="deterministic"
    )
    p.add_argument(
        "--online-context", type=int, default=0, help="online buffer size (0: training's)"
    )
    p.add_argument("--episode-length", type=float, default=None, help="scored episode length (s)")
    p.add_argument("--seed", type=int, default=0, help="evaluation rng seed")
    p.add_argument("--reward-curves", action="store_true", help="write fig3_rewards.png")
    p.add_argument("--snapshots", action="store_true", help="write fig4_snapshots.png")
    p.add_argument("--snapshot-lock", default=None, help="lock of the snapshots (default first)")
    p.add_argument(
        "--devices", type=int, default=1, help="devices to shard each sweep over (0: all)"
    )
    p.add_argument(
        "--mpc-candidates", type=int, default=None, help="GrBAL/ReBAL: MPC candidates override"
    )
    p.add_argument(
        "--mpc-horizon", type=int, default=None, help="GrBAL/ReBAL: MPC horizon override"
    )
    p.add_argument("--quiet", action="store_true")
    return p.parse_args(argv)


def main(argv: Sequence[str] | None = None) -> int:
    args = parse_args(list(sys.argv[1:] if argv is None else argv))
    # multi-host launchers (faultquad.training.distributed)
    distributed.maybe_initialize_distributed()
    try:
        protocol = Protocol(
            kind=args.protocol,
            explore_steps=args.explore_steps,
            explore_z=args.explore_z,
            explore_policy=args.explore_policy,
            online_context=args.online_context,
        )
        names = [n.strip() for n in args.names.split(",")] if args.names else None
        mpc = {
            k: v
            for k, v in (("num_candidates", args.mpc_candidates), ("horizon", args.mpc_horizon))
            if v is not None
        }
        evaluate(
            args.sources,
            locks=args.locks,
            seeds=args.seeds,
            episodes=args.episodes,
            out=args.out,
            names=names,
            protocol=protocol,
            episode_length=args.episode_length,
            seed=args.seed,
            reward_curves_fig=args.reward_curves,
            snapshots=args.snapshots,
            snapshot_lock=args.snapshot_lock,
            quiet=args.quiet,
            num_devices=args.devices,
            mpc=mpc,
            overwrite=args.overwrite,
            checkpoints=args.checkpoints,
        )
    except (
        EvaluationError,
        faults.FaultSpecError,
        FileNotFoundError,
        ConfigError,
        CheckpointError,
    ) as e:
        print(f"error: {e}", file=sys.stderr)
        return 2
    except OSError as e:  # e.g. a full disk while writing --out
        print(f"error: writing the results failed: {e}", file=sys.stderr)
        return 1
    if not args.quiet and distributed.is_main_process():
        print(f"results in {args.out}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
