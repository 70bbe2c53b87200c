"""Slim copies of the MuJoCo wheels for the GPU device's 64 MiB carry limit.

The mujoco wheel ships the MuJoCo Studio app and its GUI libraries (`mujoco/experimental/`,
about 16 MB compressed) and mujoco-mjx its test models (`mujoco/mjx/test_data/`, 6.5 MB); a
training or evaluation job imports neither. This rewrites every wheel of a folder in place
without those members and drops them from the wheel's RECORD, so pip installs it as usual:

    python experiments/slim_wheels.py .whl
"""

from __future__ import annotations

import argparse
import os
import zipfile
from pathlib import Path

# Member prefixes a job never imports (checked against mujoco 3.17.0 / mujoco-mjx 3.17.0).
UNUSED_PREFIXES: tuple[str, ...] = ("mujoco/experimental/", "mujoco/mjx/test_data/")


def slim_wheel(path: Path, prefixes: tuple[str, ...] = UNUSED_PREFIXES) -> int:
    """Rewrite the wheel at ``path`` without the members under ``prefixes``; returns how many
    members were dropped (0 leaves the file untouched)."""
    with zipfile.ZipFile(path) as src:
        members = src.infolist()
        kept = [m for m in members if not m.filename.startswith(prefixes)]
        dropped = len(members) - len(kept)
        if dropped == 0:
            return 0
        tmp = path.with_name(path.name + ".tmp")
        with zipfile.ZipFile(tmp, "w", zipfile.ZIP_DEFLATED) as dst:
            for member in kept:
                data = src.read(member)
                if member.filename.endswith(".dist-info/RECORD"):
                    lines = data.decode().splitlines(keepends=True)
                    data = "".join(ln for ln in lines if not ln.startswith(prefixes)).encode()
                dst.writestr(member, data)
    os.replace(tmp, path)
    return dropped


def main(argv: list[str] | None = None) -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("folder", type=Path, help="folder holding the downloaded .whl files")
    args = parser.parse_args(argv)
    wheels = sorted(args.folder.glob("*.whl"))
    if not wheels:
        parser.error(f"folder: no .whl files in {args.folder}")
    for wheel in wheels:
        before = wheel.stat().st_size
        dropped = slim_wheel(wheel)
        print(
            f"{wheel.name}: dropped {dropped} members, {before / 1e6:.1f} -> "
            f"{wheel.stat().st_size / 1e6:.1f} MB"
        )


if __name__ == "__main__":
    main()
