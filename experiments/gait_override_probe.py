"""Is it the generator setting at test time or what the policy learnt? Evaluate trained policies
with one generator field (``GaitConfig``) as trained and overridden, e.g. the heading feedback
switched off at evaluation only; the paper's protocol, one row per source, value and lock.

    python experiments/gait_override_probe.py RUN [RUN ...] --field yaw_stride_gain \
        --values 2,0 --locks none,FL_knee,FR_knee,HL_hip,HR_hip --out OUT.md

``--with FIELD=VALUE`` (repeatable) sets further fields together with every swept value other
than the trained one, e.g. ``--with yaw_stride_max=0.2`` for the feedback's cap.

A trained field value whose override leaves the outcome unchanged says the policy carries the
behaviour; an outcome that moves with the value says the generator does at test time.
"""

from __future__ import annotations

import argparse
import dataclasses
import sys
from pathlib import Path

from faultquad.common.cli import comma_floats
from faultquad.envs import faults, gait
from faultquad.eval.sources import load_source
from faultquad.eval.sweep import evaluate_source

sys.path.insert(0, str(Path(__file__).resolve().parent))
from probe_common import criteria, write_markdown  # noqa: E402

GAIT_FIELDS = tuple(f.name for f in dataclasses.fields(gait.GaitConfig) if f.type in ("float",))


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__,
                                formatter_class=argparse.RawDescriptionHelpFormatter)  # fmt: skip
    p.add_argument("sources", nargs="+", help="run or export directories of PEARL/SAC methods")
    p.add_argument("--field", required=True, help=f"GaitConfig field, one of {GAIT_FIELDS}")
    p.add_argument(
        "--values", type=comma_floats, required=True, help="comma-separated values of the field"
    )
    p.add_argument(
        "--with",
        dest="also",
        action="append",
        default=[],
        metavar="FIELD=VALUE",
        help="a further GaitConfig field set with every non-trained value (repeatable)",
    )
    p.add_argument("--locks", default="none,FL_knee,FR_knee,HL_hip,HR_hip", help="fault specs")
    p.add_argument("--seeds", type=int, default=3, help="evaluation rng streams per source")
    p.add_argument("--episodes", type=int, default=8, help="episodes per stream and lock")
    p.add_argument("--out", type=Path, required=True, help="markdown file to write")
    args = p.parse_args(argv)
    if args.field not in GAIT_FIELDS:
        p.error(f"--field {args.field}: not a float GaitConfig field; one of {GAIT_FIELDS}")
    values = args.values
    also: dict[str, float] = {}
    for item in args.also:
        name, sep, text = item.partition("=")
        if not sep or name not in GAIT_FIELDS or name == args.field:
            p.error(f"--with {item}: FIELD=VALUE expected, FIELD one of {GAIT_FIELDS} other "
                    f"than --field")  # fmt: skip
        try:
            also[name] = float(text)
        except ValueError:
            p.error(f"--with {item}: {text!r} is not a number")
    fault_set = faults.parse_fault_set(args.locks)
    extra = "".join(f", {k} {v:g}" for k, v in also.items())
    lines = [
        f"# {args.field} overridden at evaluation",
        "",
        f"{args.seeds} rng streams × {args.episodes} episodes per row and lock, the paper's "
        "protocol; cells: falls / x (m) / cos θ / mean |yaw| (rad). `trained` is the run's "
        "own value" + (f"; every other value with{extra[1:]}." if also else "."),
        "",
        "| source | " + args.field + " | " + " | ".join(fault_set.names) + " |",
        "| --- | --- | " + " | ".join("---" for _ in fault_set.names) + " |",
    ]
    for spec in args.sources:
        source = load_source(spec)
        trained = getattr(source.env_config.gait, args.field)
        for value in values:
            fields = {args.field: value, **(also if value != trained else {})}
            try:
                g = dataclasses.replace(source.env_config.gait, **fields)
            except ValueError as err:
                p.error(f"--values {value:g}{extra}: {err}")
            env_config = dataclasses.replace(source.env_config, gait=g)
            res = evaluate_source(
                dataclasses.replace(source, env_config=env_config), fault_set,
                seeds=args.seeds, episodes=args.episodes,
            )  # fmt: skip
            cells = [criteria(res.per_episode[n], sep=" / ") for n in fault_set.names]
            label = f"{value:g}" + (" (trained)" if value == trained else extra)
            lines.append(f"| {Path(spec).name} | {label} | " + " | ".join(cells) + " |")
            print(lines[-1], flush=True)
    write_markdown(args.out, lines)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
