"""Tally ``lock_angle_sweep.py`` tables: cells at the walking bar per lock group and angle, per arm,
and each trained seed's share of cells at the bar and with a fall, arm against arm.

    python experiments/lock_angle_tally.py \
        ref_metarl=DIR/ten_seeds.md,DIR/matrix_ref_metarl_hind_knees_at_1.8.md \
        ref_sac_train=DIR/matrix_ref_sac_train_hind_hips.md,DIR/matrix_ref_sac_train_hind_knees.md \
        --sources ref_metarl=jobs_matrix/ref_metarl/ --joints HL_hip,HR_hip,HL_knee,HR_knee \
        --versus ref_sac_train,ref_metarl --out OUT.md

Each ``ARM=FILE,FILE`` pools the rows of its sweep files; ``--sources ARM=TEXT`` keeps only the
sources (exports: one trained seed each) whose path contains TEXT. A cell is at the bar where the
sweep marked it bold (its unrounded means, ``seed_table.meets_bar``) and falls where its fall
rate is above zero. The paper's angles are ``faults.DEFAULT_LOCK_ANGLE_BY_KIND`` (hips −0.9 rad,
knees 1.8 rad). ``--versus BASE,ARM``: ARM − BASE of the per-seed shares over all cells, the
paper's angles and the other angles, Welch 95 % CI over the two arms' seeds.
"""

from __future__ import annotations

import argparse
import sys
from collections import defaultdict
from pathlib import Path
from typing import NamedTuple

import numpy as np

from faultquad.envs import faults
from faultquad.eval import metrics

sys.path.insert(0, str(Path(__file__).resolve().parent))
from probe_common import write_markdown  # noqa: E402
from seed_table import interval_cell, parse_pool, parse_versus  # noqa: E402

LEG_GROUPS = {"FL": "front", "FR": "front", "HL": "hind", "HR": "hind"}


class Cell(NamedTuple):
    """One source × joint × lock angle of a sweep table."""

    source: str
    joint: str
    angle: float
    at_bar: bool
    falls: bool

    @property
    def group(self) -> str:
        """``"hind hips"``, ``"front knees"``, ...: the leg pair and the joint kind."""
        leg, kind = self.joint.split("_")
        return f"{LEG_GROUPS[leg]} {kind}s"

    @property
    def at_paper_angle(self) -> bool:
        """Whether the lock angle is the paper's for this joint kind (hip or knee)."""
        kind = self.joint.split("_")[1]
        return abs(self.angle - faults.DEFAULT_LOCK_ANGLE_BY_KIND[kind]) < 1e-6


def read_sweep(path: Path) -> list[Cell]:
    """The cells of one ``lock_angle_sweep.py`` table (its ``| source | ... | @ANGLE |`` rows)."""
    lines = path.read_text(encoding="utf-8").splitlines()
    header = next((row for row in lines if row.startswith("| source |")), None)
    if header is None:
        raise SystemExit(f"{path}: no lock_angle_sweep.py table (no '| source |' header row)")
    angles = [float(h.strip().lstrip("@")) for h in header.strip("|").split("|")[4:]]
    cells = []
    for row in lines[lines.index(header) + 2 :]:
        if not row.startswith("|"):
            continue
        source, _, joint, _, *values = (v.strip() for v in row.strip("|").split("|"))
        if len(values) != len(angles):
            raise SystemExit(f"{path}: row {row[:60]!r}... has {len(values)} cells for "
                             f"{len(angles)} angles")  # fmt: skip
        for angle, value in zip(angles, values, strict=True):
            falls = float(value.strip("*").split("/")[0])
            cells.append(Cell(source, joint, angle, value.startswith("**"), falls > 0.0))
    return cells


def per_seed_shares(cells: list[Cell]) -> dict[str, np.ndarray]:
    """Per source (a trained seed): the share of its cells at the bar and with a fall, over all
    cells, those at the paper's angles and the others; ``{name: (seeds,)}``."""
    by_source: dict[str, list[Cell]] = defaultdict(list)
    for c in cells:
        by_source[c.source].append(c)
    subsets = {"all": lambda c: True, "paper's angles": lambda c: c.at_paper_angle,
               "other angles": lambda c: not c.at_paper_angle}  # fmt: skip
    out = {}
    for name, keep in subsets.items():
        for what in ("at_bar", "falls"):
            out[f"{what}, {name}"] = np.array([
                np.mean([getattr(c, what) for c in cs if keep(c)] or [np.nan])
                for cs in by_source.values()
            ])  # fmt: skip
    return out


def tally(cells: list[Cell]) -> str:
    """``"at the bar / cells (with a fall)"``; ``—`` for no cells."""
    if not cells:
        return "—"
    return f"{sum(c.at_bar for c in cells)} / {len(cells)} ({sum(c.falls for c in cells)})"


def markdown(arms: dict[str, list[Cell]], versus: list[tuple[str, str]]) -> str:
    keys = sorted({(c.group, c.angle, c.at_paper_angle) for cs in arms.values() for c in cs})
    lines = [
        "# Cells at the walking bar per lock angle",
        "",
        "Cells at the bar / cells (cells with a fall); one cell = one trained seed's export, one "
        "locked joint, one angle. Seeds: "
        + ", ".join(f"{a} {len({c.source for c in cs})}" for a, cs in arms.items())
        + ".",
        "",
        "| locks | angle (rad) | " + " | ".join(arms) + " |",
        "| --- | --- | " + " | ".join("---" for _ in arms) + " |",
    ]
    for group, angle, at_paper_angle in keys:
        paper = " (the paper's)" if at_paper_angle else ""
        row = [tally([c for c in cs if (c.group, c.angle) == (group, angle)])
               for cs in arms.values()]  # fmt: skip
        lines.append(f"| {group} | {angle:g}{paper} | " + " | ".join(row) + " |")
    lines.append("| all | | " + " | ".join(tally(cs) for cs in arms.values()) + " |")
    for base, arm in versus:
        a, b = per_seed_shares(arms[arm]), per_seed_shares(arms[base])
        lines += ["", f"## {arm} − {base}, per seed", "",
                  f"Each seed's share of its cells; mean {arm} − {base} with the Welch 95 % CI "
                  f"({len(a['at_bar, all'])} against {len(b['at_bar, all'])} seeds); **bold** "
                  "where it excludes zero.", "",
                  f"| share of cells | {arm} | {base} | {arm} − {base} |",
                  "| --- | --- | --- | --- |"]  # fmt: skip
        for name in a:
            diff, half = metrics.difference_interval95(a[name], b[name])
            lines.append(f"| {name} | {np.mean(a[name]):.2f} | {np.mean(b[name]):.2f} | "
                         f"{interval_cell(diff, half, 2)} |")  # fmt: skip
    return "\n".join(lines) + "\n"


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__,
                                formatter_class=argparse.RawDescriptionHelpFormatter)  # fmt: skip
    p.add_argument("arms", nargs="+", metavar="ARM=FILE,FILE", help="sweep tables per arm")
    p.add_argument("--sources", action="append", default=[], metavar="ARM=TEXT",
                   help="keep only ARM's sources whose path contains TEXT")  # fmt: skip
    p.add_argument("--joints", help="comma-separated joints to keep (default: every one)")
    p.add_argument("--versus", action="append", default=[], metavar="BASE,ARM",
                   help="ARM − BASE of the per-seed shares, Welch 95 %% CI")  # fmt: skip
    p.add_argument("--out", type=Path, required=True, help="markdown file to write")
    args = p.parse_args(argv)
    arms = {}
    for spec in args.arms:
        name, files = parse_pool(spec, "ARM=FILE,FILE")
        arms[name] = [c for f in files for c in read_sweep(Path(f))]
    for spec in args.sources:
        name, (text, *rest) = parse_pool(spec, "--sources")
        if name not in arms or rest:
            raise SystemExit(f"--sources {spec!r}: expected ARM=TEXT with ARM one of "
                             f"{', '.join(arms)}")  # fmt: skip
        arms[name] = [c for c in arms[name] if text in c.source]
    if args.joints:
        keep = set(args.joints.split(","))
        arms = {n: [c for c in cs if c.joint in keep] for n, cs in arms.items()}
    empty = [n for n, cs in arms.items() if not cs]
    if empty:
        raise SystemExit(f"no cells left for {', '.join(empty)} (check --sources and --joints)")
    versus = [parse_versus(spec) for spec in args.versus]
    for pair in versus:
        if missing := [n for n in pair if n not in arms]:
            raise SystemExit(f"--versus {','.join(pair)}: {missing} not among {', '.join(arms)}")
    text = markdown(arms, versus)
    write_markdown(args.out, text.splitlines())
    print(text)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
