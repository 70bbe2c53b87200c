"""Does our data give the paper's ordering? Method against method, with the seed spread.

    python experiments/ordering.py results/matrix/jobs/*/eval --paper docs/paper_table3.csv \
        --out results/matrix/ordering.md

(``merge_results.py`` writes the same file as ``ordering.md``.) For every method and trained
seed, each criterion is averaged over a lock group (the test, hind-leg, locks and the training,
front-leg, locks) from the seed's per-lock means; the table gives the group's mean ± 95 % CI
over the seeds and the seed × lock cells at the walking bar. Then each ordering the paper
claims (A ahead of B) is checked per criterion, and on ``at_bar`` (each seed's share of the
group's locks where its means meet the bar): A − B with a Welch 95 % CI over the two methods'
seeds, and the verdict "A ahead" or "B ahead" only where that interval excludes zero, else
"within the spread"; cos θ and yaw are not compared where a method does not walk over the group
(x below ``WALK_MIN_X_M``), and a side farther on x whose group mean is beyond the bar's
2.75 m is said to run over the command, not to be ahead. Where the paper's Table III has both
methods, its own difference over the same locks is given beside ours. The training table
gives each run's locks, seeds, wall-clock, env and gradient steps, transitions per gradient
step and reward weights
(``--runs``: run folders, default the ``run_*`` folders beside each eval folder) and flags
rewards that differ; below it, the config settings in which the PEARL/SAC runs differ (so an
A/B shows its one change); ``--pool ARM=A,B,C`` makes single-seed runs the trained seeds of one arm,
``NAME=DIR`` loads a folder's one method (and its job's one run) as NAME and ``--join ARM=A,B``
makes two vmapped runs' seeds those of one arm, as in ``seed_table.py`` (two jobs of one method
trained from different ``--seed`` roots).
"""

from __future__ import annotations

import argparse
import json
import sys
from collections.abc import Mapping
from pathlib import Path
from typing import Any

import numpy as np

from faultquad.agents.pearl.train import TrainConfig
from faultquad.eval import metrics
from faultquad.training import metrics_log
from faultquad.training.config import config_from_dict, config_to_dict

sys.path.insert(0, str(Path(__file__).resolve().parent))
import seed_table  # noqa: E402

GROUPS = {
    "test (hind-leg) locks": ("HL_hip", "HL_knee", "HR_hip", "HR_knee"),
    "training (front-leg) locks": ("FL_hip", "FL_knee", "FR_hip", "FR_knee"),
}
# The scored criteria and the direction that is better (the paper's arrows).
BETTER = {"x_distance": 1.0, "cos_theta": 1.0, "yaw": -1.0, "fall_rate": -1.0}
HEADS = {"x_distance": "x (m) ↑", "cos_theta": "cos θ ↑", "yaw": "yaw (rad) ↓",
         "fall_rate": "falls ↓"}  # fmt: skip
# The walking bar as a criterion of its own: per trained seed, the fraction of the group's locks
# at which the seed's means meet it (seed_table.meets_bar). The group's means of x, cos θ and yaw
# can hide one seed's failures in another's margins; this counts them, with the seed spread
# (a share of 4 locks per seed takes 5 values, so its t interval is an approximation).
AT_BAR = "at_bar"
CLAIMED = {**BETTER, AT_BAR: 1.0}
DECIMALS = {**seed_table.DECIMALS, AT_BAR: 2}
# A method whose mean x-distance over a lock group is below this (m; a tenth of the 2.5 m of the
# commanded speed) does not walk there: its heading criteria say nothing of steering.
WALK_MIN_X_M = 0.25
HEADING_CRITERIA = ("cos_theta", "yaw")
# The orderings the paper claims on the test locks: Ref+MetaRL ahead of Ref+SAC, Ref+SAC ahead of
# the NoRef variants, Ref+MetaRL ahead of GrBAL and ReBAL; what the context adds (Ref+SAC
# trained on the front-leg locks only, the training set of Ref+MetaRL); and what the generator
# adds with everything else equal (NoRef+MetaRL: the same locks, context and reward).
CLAIMS = (
    ("ref_metarl", "ref_sac"),
    ("ref_metarl", "ref_sac_train"),
    ("ref_metarl", "noref_metarl"),
    ("ref_sac", "noref_sac"),
    ("ref_sac", "noref_metarl"),
    ("ref_metarl", "grbal"),
    ("ref_metarl", "rebal"),
)
# The paper's method names for ours (its Table III and the comparison table pair them); Ref+SAC
# trained on the front-leg locks only is our row, which the paper does not have.
PAPER_NAMES = {"ref_metarl": "Ref+MetaRL", "ref_sac": "Ref+SAC", "noref_sac": "NoRef+SAC",
               "noref_metarl": "NoRef+MetaRL", "grbal": "GrBAL", "rebal": "ReBAL",
               "ref_sac_train": "Ref+SAC (front-leg locks)"}  # fmt: skip

PerSeed = Mapping[str, Mapping[str, Mapping[str, np.ndarray]]]


def group_means(by_lock: Mapping[str, Mapping[str, np.ndarray]], locks: tuple[str, ...]
                ) -> dict[str, np.ndarray]:  # fmt: skip
    """``{criterion: (seeds,)}``: each seed's mean over ``locks`` of its per-lock episode means,
    and (``AT_BAR``) the fraction of ``locks`` at which the seed's means meet the bar."""
    missing = [lock for lock in locks if lock not in by_lock]
    if missing:
        raise ValueError(f"locks {missing} were not evaluated (have {sorted(by_lock)})")
    means = {
        c: np.mean([np.asarray(by_lock[lock][c]).mean(axis=1) for lock in locks], axis=0)
        for c in BETTER
    }
    return {**means, AT_BAR: seed_table.bar_met(by_lock, locks).mean(axis=0)}


def bar_cells(by_lock: Mapping[str, Mapping[str, np.ndarray]], locks: tuple[str, ...]
              ) -> tuple[int, int]:  # fmt: skip
    """(cells at the bar, cells): one cell per trained seed and lock."""
    met = seed_table.bar_met(by_lock, locks)
    return int(met.sum()), met.size


def _last_record(run: Path) -> dict[str, Any]:
    """The last record of a run's ``metrics.jsonl`` (or its gzipped copy); {} if none."""
    try:
        records = metrics_log.read_metrics(run)
    except FileNotFoundError:
        return {}
    return records[-1] if records else {}


def stored_train_config(cfg: Mapping[str, Any]) -> TrainConfig | None:
    """A PEARL/SAC run's stored ``config.json`` as the run read it (missing fields at their
    stored defaults); None for another config (the model-based baselines')."""
    if "batch_size" not in cfg.get("agent", {}):
        return None
    return config_from_dict(TrainConfig, cfg, source="config.json", stored=True)


def _grad_budget(
    cfg: Mapping[str, Any], train: TrainConfig | None, iterations: int | None
) -> tuple[float | None, int | None]:
    """(gradient steps per seed, transitions per gradient step) of a PEARL/SAC run (``train``,
    its ``cfg`` parsed): every iteration after the warm-up takes ``grad_steps_per_iteration``
    steps, each on ``batch_size`` transitions of each of ``meta_batch`` tasks (0: every
    training task). (None, None) for a config without these fields (the model-based
    baselines)."""
    keys = ("grad_steps_per_iteration", "warmup_iterations", "meta_batch")
    if train is None or iterations is None or any(k not in cfg for k in keys):
        return None, None
    grad_steps = max(0, iterations - train.warmup_iterations) * train.grad_steps_per_iteration
    return float(grad_steps), train.agent.batch_size * train.tasks_per_grad_step


# config keys that are not training settings (or are the row's identity), and those the
# training table shows in columns of their own
NOT_SETTINGS = frozenset({"method", "name", "seed", "num_seeds", "run_root", "tensorboard",
                          "checkpoint_every", "keep_checkpoints", "num_devices"})  # fmt: skip
SHOWN_APART = ("train_locks", "env.reward.", "env.yaw_torque_max", "env.lateral_force_max",
               "yaw_torque_ramp")  # fmt: skip


def training_settings(train: TrainConfig | None) -> dict[str, str] | None:
    """A PEARL/SAC run's config (:func:`stored_train_config`) as ``{dotted key: JSON value}``,
    without ``NOT_SETTINGS`` and the ``SHOWN_APART`` keys; None for another run."""
    if train is None:
        return None
    full = config_to_dict(train)
    flat: dict[str, str] = {}

    def walk(prefix: str, node: Mapping[str, Any]) -> None:
        for k, v in node.items():
            key = prefix + k
            if isinstance(v, Mapping):
                walk(key + ".", v)
            elif key not in NOT_SETTINGS and not key.startswith(SHOWN_APART):
                flat[key] = json.dumps(v)

    walk("", full)
    return flat


def job_cards(job_dir: Path) -> tuple[str, ...]:
    """The GPU model a job ran on, as a 1-tuple: the first field of the ``gpu.txt`` that
    ``experiments/gpu_job.sh`` writes (``nvidia-smi``'s name, memory, driver); ``()`` where the
    folder has none (a CPU run)."""
    f = job_dir / "gpu.txt"
    if not f.is_file():
        return ()
    lines = f.read_text(encoding="utf-8").splitlines()
    name = lines[0].split(",")[0].strip() if lines else ""
    return (name,) if name else ()


def run_budget(run: Path, job: str) -> dict[str, Any]:
    """``{job, cards, train_locks, seeds, wall_s, env_steps_per_seed, grad_steps_per_seed,
    batch_per_grad_step, reward, pushes, settings}`` of one run folder (its ``config.json``,
    the last ``metrics.jsonl`` record and the job's ``gpu.txt`` beside it)."""
    cfg = json.loads((run / "config.json").read_text(encoding="utf-8"))
    last = _last_record(run)
    seeds = int(cfg.get("num_seeds") or 1)
    steps = last.get("env_steps")
    train = stored_train_config(cfg)
    grad_steps, batch = _grad_budget(cfg, train, last.get("iteration"))
    return {
        "job": job,
        "cards": job_cards(run.parent),
        "train_locks": cfg.get("train_locks"),
        "seeds": seeds,
        "wall_s": last.get("wall_s"),
        "env_steps_per_seed": None if steps is None else float(steps) / seeds,
        "grad_steps_per_seed": grad_steps,
        "batch_per_grad_step": batch,
        "reward": cfg.get("env", {}).get("reward", {}),
        "pushes": push_label(cfg),
        "settings": training_settings(train),
    }


def push_label(cfg: Mapping[str, Any]) -> str:
    """The training-only pushes of a stored config: ``—`` (none), e.g. ``yaw ±4 N·m`` (from the
    first iteration) or ``yaw ±4 N·m, lateral ±15 N, ramped over iterations 150-400``."""
    env = cfg.get("env", {})
    torque = float(env.get("yaw_torque_max") or 0.0)
    force = float(env.get("lateral_force_max") or 0.0)
    parts = [f"yaw ±{torque:g} N·m"] if torque else []
    parts += [f"lateral ±{force:g} N"] if force else []
    if not parts:
        return "—"
    start, end = cfg.get("yaw_torque_ramp") or (0, 0)
    ramp = [f"ramped over iterations {start}-{end}"] if end > 0 else []
    return ", ".join(parts + ramp)


def training_budgets(eval_dirs: list[Path], labels: list[str | None] | None = None
                     ) -> dict[str, dict[str, Any]]:  # fmt: skip
    """``{run name: run_budget}`` of every ``<job>/run_<name>`` folder with a config.json beside
    the eval folders; ``labels[i]``, where given, names the one run of eval folder i's job (as
    ``NAME=DIR`` names its method). SystemExit where two jobs hold runs of one name."""
    budgets: dict[str, dict[str, Any]] = {}
    seen: set[tuple[Path, str | None]] = set()
    for d, label in zip(eval_dirs, labels or [None] * len(eval_dirs), strict=True):
        job = d.resolve().parent
        if (job, label) in seen:
            continue
        seen.add((job, label))
        runs = [r for r in sorted(job.glob("run_*")) if (r / "config.json").is_file()]
        if label is not None and len(runs) > 1:
            raise SystemExit(f"{label}={d}: NAME=DIR names the one run of a job; {job} holds "
                             f"{len(runs)}")  # fmt: skip
        for run in runs:
            name = label or run.name.removeprefix("run_")
            if name in budgets:
                raise SystemExit(f"two jobs hold a run {name!r} ({budgets[name]['job']} and "
                                 f"{job.name}); load one as NAME=DIR")  # fmt: skip
            budgets[name] = run_budget(run, job.name)
    return budgets


def pool_budgets(budgets: dict[str, dict[str, Any]], arm: str, runs: list[str],
                 option: str = "--pool") -> None:  # fmt: skip
    """Replace the ``runs`` (single-seed ones for ``--pool``, vmapped ones for ``--join``) in
    ``budgets`` by ``arm`` (seeds summed, wall-clock and env/gradient steps per seed the runs'
    mean); refused, naming ``option``, where their locks, rewards or transitions per gradient
    step differ, or where only some of the runs are there (an arm with none of its run folders
    keeps no training row)."""
    missing = [r for r in runs if r not in budgets]
    if len(missing) == len(runs):
        return
    if missing:
        raise SystemExit(
            f"{option} {arm}: no run folder for {missing} of {runs}; pass every run of the arm "
            "or none"
        )
    members = [budgets.pop(r) for r in runs]
    for key in ("train_locks", "reward", "batch_per_grad_step", "pushes"):
        if any(m[key] != members[0][key] for m in members):
            raise SystemExit(f"{option} {arm}: the runs {runs} differ in {key}")

    def mean(key: str) -> float | None:
        vals = [m[key] for m in members]
        return None if None in vals else float(np.mean(vals))

    settings = None
    if all(m.get("settings") is not None for m in members):
        keys = sorted(set().union(*(m["settings"] for m in members)))
        settings = {k: " / ".join(sorted({m["settings"].get(k, "—") for m in members}))
                    for k in keys}  # fmt: skip

    budgets[arm] = {**members[0], "job": ", ".join(sorted({m["job"] for m in members})),
                    "cards": tuple(sorted({c for m in members for c in m["cards"]})),
                    "seeds": sum(m["seeds"] for m in members), "wall_s": mean("wall_s"),
                    "env_steps_per_seed": mean("env_steps_per_seed"),
                    "grad_steps_per_seed": mean("grad_steps_per_seed"),
                    "settings": settings}  # fmt: skip


def _budget_lines(budgets: Mapping[str, Mapping[str, Any]]) -> list[str]:
    lines = ["", "## Training: locks, budget and reward per method", "",
             "| method | job | card | train locks | trained seeds | training wall-clock (s) | "
             "env steps per seed | gradient steps per seed | transitions per gradient step | "
             "reward weights (non-zero) | training pushes |",
             "| --- | --- | --- | --- | --- | --- | --- | --- | --- | --- | --- |"]  # fmt: skip

    def cell(value: float | None, fmt: str, missing: str = "?") -> str:
        return missing if value is None else format(value, fmt)

    for name, b in budgets.items():
        weights = ", ".join(f"{k} {v:g}" for k, v in sorted(b["reward"].items()) if v)
        card = ", ".join(b["cards"]) or "—"
        lines.append(f"| {name} | {b['job']} | {card} | {b['train_locks']} | {b['seeds']} | "
                     f"{cell(b['wall_s'], '.0f')} | {cell(b['env_steps_per_seed'], '.3g')} | "
                     f"{cell(b.get('grad_steps_per_seed'), '.4g', '—')} | "
                     f"{cell(b.get('batch_per_grad_step'), 'd', '—')} | {weights} | "
                     f"{b['pushes']} |")  # fmt: skip
    rewards = {json.dumps({k: v for k, v in sorted(b["reward"].items()) if v})
               for b in budgets.values()}  # fmt: skip
    same = (
        "the same reward weights"
        if len(rewards) == 1
        else (
            f"**{len(rewards)} different reward weightings**: the comparison is not like for like"
        )
    )
    cards = sorted({c for b in budgets.values() for c in b["cards"]})
    on_cards = ""
    if len(cards) == 1:
        on_cards = f" on one card model ({cards[0]})"
    elif cards:
        on_cards = (f" **on {len(cards)} card models** ({', '.join(cards)}): equal seconds are "
                    "not equal budgets across them")  # fmt: skip
    no_card = (" (card —: no `gpu.txt` beside the run)"
               if any(not b["cards"] for b in budgets.values()) else "")  # fmt: skip
    lines += [
        "",
        f"The methods were trained with {same}{on_cards}{no_card}. Gradient steps and "
        "transitions per "
        "gradient step (batch size × tasks per step) are given for the PEARL/SAC runs (—: "
        "a model-based baseline or a run without those fields). The training pushes are a random "
        "yaw torque and sideways force on the torso drawn per training episode (no evaluation "
        "has them).",
    ]
    return lines + _settings_lines(budgets)


def _settings_lines(budgets: Mapping[str, Mapping[str, Any]]) -> list[str]:
    """The config settings in which the PEARL/SAC runs of the table differ, one row per
    setting and one column per method (the methods' own identity, name, seed, logging and the
    table's columns left out), or a line saying there is none."""
    settings = {n: b["settings"] for n, b in budgets.items() if b.get("settings") is not None}
    if len(settings) < 2:
        return []
    keys = sorted(set().union(*settings.values()))
    differ = [k for k in keys if len({s.get(k, "—") for s in settings.values()}) > 1]
    if not differ:
        return ["", "The PEARL/SAC runs' configs differ in nothing but the table's columns "
                "(method, name, seed and logging left out)."]  # fmt: skip
    lines = ["", "Config settings in which the PEARL/SAC runs differ (beyond the table's "
             "columns; method, name, seed and logging left out):", "",
             "| setting | " + " | ".join(settings) + " |",
             "| --- |" + " --- |" * len(settings)]  # fmt: skip
    for k in differ:
        lines.append(f"| `{k}` | " + " | ".join(s.get(k, "—") for s in settings.values()) + " |")
    return lines


def verdict(diff: float, half: float, better: float, a: str, b: str) -> str:
    """Which of A, B is ahead on a criterion whose better direction is ``better`` (±1)."""
    if np.isnan(half):
        return "one seed: no interval"
    if abs(diff) <= half:
        return "within the spread"
    return f"{a} ahead" if diff * better > 0 else f"{b} ahead"


def x_verdict(said: str, group_x_m: Mapping[str, float]) -> str:
    """The x-distance verdict ``said`` ("M ahead"), restated where M's mean x over the group
    (``group_x_m``, m) is beyond the bar's upper edge: farther than the command asks is not
    better tracking of it (the paper's methods all fall short of it, so its arrow is ↑)."""
    ahead = said.removesuffix(" ahead")
    x = group_x_m[ahead]
    if x <= seed_table.BAR_X_M[1]:
        return said
    return f"{ahead} farther, over the command ({x:.2f} m > {seed_table.BAR_X_M[1]} m)"


def _paper_group(paper: Mapping[str, Mapping[str, Mapping[str, tuple[float, float]]]],
                 method: str, locks: tuple[str, ...], crit: str) -> float | None:  # fmt: skip
    by_lock = paper.get(PAPER_NAMES.get(method, method))
    if by_lock is None or any(crit not in by_lock.get(lock, {}) for lock in locks):
        return None
    return float(np.mean([by_lock[lock][crit][0] for lock in locks]))


def markdown(data: PerSeed, paper: Mapping[str, Mapping[str, Mapping[str, tuple[float, float]]]]
             | None = None, budgets: Mapping[str, Mapping[str, Any]] | None = None
             ) -> str:  # fmt: skip
    """The ordering report of ``data`` (``seed_table.load``'s layout); ``budgets``
    (``training_budgets``) adds the table of how each method was trained."""
    lines = [
        "# Does our data give the paper's ordering?",
        "",
        "Per method: each criterion averaged over the lock group per trained seed, mean ± 95 % "
        "CI over seeds; bar cells = seed × lock cells at the walking bar "
        f"({seed_table.BAR_TEXT}). Claims: A − B with a Welch 95 % CI; "
        "a side is ahead only where the interval excludes zero; at_bar is each seed's fraction "
        "of the group's locks at the bar; cos θ and yaw are not compared "
        f"where a method does not walk (x below {WALK_MIN_X_M} m over the group). In the "
        "paper's protocol Ref+SAC and NoRef+SAC train on locks drawn from all 8, so the hind-leg "
        "locks are not unseen for them; the other methods train on the front-leg locks only "
        "(the training table below gives each run's locks).",
    ]
    if budgets:  # in the tables' order, then any run the sweeps did not name
        ordered = [m for m in data if m in budgets] + [m for m in budgets if m not in data]
        lines += _budget_lines({m: budgets[m] for m in ordered})
    means: dict[str, dict[str, dict[str, np.ndarray]]] = {}
    for group, locks in GROUPS.items():
        lines += ["", f"## {group}: {', '.join(locks)}", "",
                  "| method | seeds | " + " | ".join(HEADS[c] for c in BETTER)
                  + " | bar cells |", "| --- | --- | " + " | ".join("---" for _ in BETTER)
                  + " | --- |"]  # fmt: skip
        for method, by_lock in data.items():
            if any(lock not in by_lock for lock in locks):
                continue
            g = means.setdefault(group, {})[method] = group_means(by_lock, locks)
            cells = []
            for c in BETTER:
                m, h = metrics.confidence_interval95(g[c])
                cells.append(f"{m:.{DECIMALS[c]}f} ± {h:.{DECIMALS[c]}f}")
            met, total = bar_cells(by_lock, locks)
            seeds = len(g["x_distance"])
            lines.append(f"| {method} | {seeds} | " + " | ".join(cells) + f" | {met}/{total} |")
    lines += ["", "## The paper's orderings, per criterion", "",
              "| lock group | claim (A ahead of B) | criterion | A − B (95 % CI) | ours | "
              "paper's A − B |", "| --- | --- | --- | --- | --- | --- |"]  # fmt: skip
    found = 0
    for group, locks in GROUPS.items():
        g = means.get(group, {})
        for a, b in CLAIMS:
            if a not in g or b not in g:
                continue
            found += 1
            standing = [m for m in (a, b) if float(np.mean(g[m]["x_distance"])) < WALK_MIN_X_M]
            for c, better in CLAIMED.items():
                diff, half = metrics.difference_interval95(g[a][c], g[b][c])
                said = verdict(diff, half, better, a, b)
                if standing and c in HEADING_CRITERIA:
                    said = f"not comparable: {' and '.join(standing)} does not walk"
                if c == "x_distance" and said.endswith(" ahead"):
                    said = x_verdict(said, {m: float(np.mean(g[m][c])) for m in (a, b)})
                pa = _paper_group(paper or {}, a, locks, c)
                pb = _paper_group(paper or {}, b, locks, c)
                ref = "—" if pa is None or pb is None else f"{pa - pb:+.{DECIMALS[c]}f}"
                lines.append(
                    f"| {group.split(' ')[0]} | {a} > {b} | {c} | {diff:+.{DECIMALS[c]}f} ± "
                    f"{half:.{DECIMALS[c]}f} | {said} | {ref} |"
                )
    if not found:
        lines.append("| — | no claimed pair has both methods in the data | | | | |")
    return "\n".join(lines) + "\n"


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__,
                                formatter_class=argparse.RawDescriptionHelpFormatter)  # fmt: skip
    p.add_argument("eval_dirs", nargs="+", type=seed_table.parse_eval_dir, metavar="[NAME=]DIR",
                   help="faultquad.evaluate output folders; NAME= renames a folder's one method "
                   "and its job's one run")  # fmt: skip
    p.add_argument("--out", type=Path, required=True, help="markdown file to write")
    p.add_argument("--paper", type=Path, default=None, help="the paper's Table III CSV")
    p.add_argument(
        "--runs",
        type=Path,
        nargs="+",
        default=None,
        help="training run folders (config.json, metrics.jsonl) for the training table; "
        "default: the run_* folders beside each eval folder",
    )
    seed_table.add_pool_argument(
        p, "treat the single-seed methods A, B, ... (and their runs) as trained seeds of ARM"
    )
    p.add_argument("--join", action="append", default=[], metavar="ARM=A,B,...",
                   help="make the trained seeds of the vmapped methods A, B, ... (and their "
                   "runs) those of one ARM, as in seed_table.py")  # fmt: skip
    args = p.parse_args(argv)
    eval_dirs = [d for d, _ in args.eval_dirs]
    labels = [name for _, name in args.eval_dirs]
    paper = metrics.load_paper_table3(args.paper) if args.paper else None
    if args.runs is None:
        budgets = training_budgets(eval_dirs, labels)
    else:
        missing = [str(r) for r in args.runs if not (r / "config.json").is_file()]
        if missing:
            raise SystemExit(f"--runs: no config.json in {missing}")
        budgets = {r.name.removeprefix("run_"): run_budget(r, r.parent.name) for r in args.runs}
    data = seed_table.load(eval_dirs, labels)
    for spec in args.pool:
        arm, names = seed_table.parse_pool(spec)
        seed_table.pool(data, arm, names)
        pool_budgets(budgets, arm, names)
    for spec in args.join:
        arm, names = seed_table.parse_pool(spec, "--join")
        seed_table.join(data, arm, names)
        pool_budgets(budgets, arm, names, "--join")
    seed_table.write_report(args.out, markdown(data, paper, budgets))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
