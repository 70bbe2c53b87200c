"""A copy of an export with other reward weights: what a GrBAL/ReBAL planner scores.

An MPC baseline's planner scores candidate action sequences with the reward of its export's
env config (`env.reward_from_obs`), so evaluating a copy with other weights asks how the same
trained dynamics model walks under another planning objective (the evaluation's metrics do not
depend on the reward). For a PEARL/SAC export they change the logged return and, for a context
method, its encoder's context too (each context transition carries its reward).

    python experiments/export_reward.py results/jobs_matrix/rebal/export_rebal /tmp/rebal_capped \
        --set velocity_tracking=0 --set forward_velocity=1
    python -m faultquad.evaluate /tmp/rebal_capped --locks none --episodes 2 --out /tmp/e_capped

The copy's manifest records the change under ``reward_override`` (the weights before and
after), and is refused if the weights do not make a valid env config.
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import shutil
from pathlib import Path

from faultquad.envs import env as fq_env
from faultquad.training.config import config_from_dict


def parse_weight(text: str) -> tuple[str, float]:
    """``'term=weight'`` -> (term, weight); the term must be a field of `env.RewardConfig`."""
    terms = [f.name for f in dataclasses.fields(fq_env.RewardConfig)]
    name, sep, value = text.partition("=")
    if not sep or name not in terms:
        raise argparse.ArgumentTypeError(
            f"--set {text!r}: expected TERM=WEIGHT with TERM one of {', '.join(terms)}"
        )
    try:
        return name, float(value)
    except ValueError:
        raise argparse.ArgumentTypeError(
            f"--set {text!r}: the weight {value!r} is not a number"
        ) from None


def copy_with_reward(export_dir: Path, out_dir: Path, weights: dict[str, float]) -> dict:
    """Copy ``export_dir`` to ``out_dir`` (which must not exist) with ``weights`` set in its
    manifest's env reward; returns the new manifest."""
    manifest_path = export_dir / "manifest.json"
    if not manifest_path.is_file():
        raise SystemExit(f"export_dir {export_dir}: no manifest.json (not an export directory)")
    if out_dir.exists():
        raise SystemExit(f"out_dir {out_dir} exists: give a new path")
    manifest = json.loads(manifest_path.read_text())
    env = manifest.get("env") or {}
    before = config_from_dict(fq_env.EnvConfig, env, source=str(manifest_path), stored=True)
    old = dataclasses.asdict(before.reward)
    new = {**old, **weights}
    manifest["env"] = {**env, "reward": new}
    config_from_dict(fq_env.EnvConfig, manifest["env"], source="the new weights", stored=True)
    manifest["reward_override"] = {
        "source": str(export_dir),
        "before": {k: old[k] for k in weights},
        "after": dict(weights),
    }
    shutil.copytree(export_dir, out_dir)
    (out_dir / "manifest.json").write_text(json.dumps(manifest, indent=2) + "\n")
    return manifest


def main(argv: list[str] | None = None) -> None:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("export_dir", type=Path, help="an export directory (manifest.json, params)")
    p.add_argument("out_dir", type=Path, help="the copy to write (a new path)")
    p.add_argument(
        "--set",
        dest="weights",
        type=parse_weight,
        action="append",
        required=True,
        metavar="TERM=WEIGHT",
        help="a reward weight to set (repeatable)",
    )
    args = p.parse_args(argv)
    manifest = copy_with_reward(args.export_dir, args.out_dir, dict(args.weights))
    print(
        f"{args.out_dir}: reward {manifest['reward_override']['before']} -> "
        f"{manifest['reward_override']['after']}"
    )


if __name__ == "__main__":
    main()
