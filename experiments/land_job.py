"""Land a GPU job's ``job.tar.gz`` (experiments/gpu_job.sh) in ``results/`` as the stored jobs
are kept: unpacked into a new folder, each run's ``metrics.jsonl`` and training log gzipped,
``metrics.csv`` (the same rows as ``metrics.jsonl``) left out, and the sweep's
``trajectories.npz`` (the data of Fig. 2) left out unless ``--keep-trajectories`` (the method
matrix keeps it for Fig. 2; the A/B arms do not).

    python experiments/land_job.py job.tar.gz results/ab_hindhip/jobs/ref_metarl_steer2m02
    python experiments/land_job.py job.tar.gz results/jobs_matrix/ref_metarl --keep-trajectories

The folder must not exist yet (a landed job is never overwritten); a tarball with a member
outside the folder, a link or a device file is refused before anything is written.
"""

from __future__ import annotations

import argparse
import gzip
import shutil
import tarfile
import tempfile
from pathlib import Path, PurePosixPath


def check_members(tar: tarfile.TarFile) -> list[tarfile.TarInfo]:
    """The tarball's members, refused (ValueError naming the member) where one is not a plain
    file or folder or would land outside the destination."""
    members = tar.getmembers()
    for m in members:
        path = PurePosixPath(m.name)
        if path.is_absolute() or ".." in path.parts:
            raise ValueError(f"member {m.name!r} would land outside the destination folder")
        if not (m.isfile() or m.isdir()):
            raise ValueError(f"member {m.name!r} is not a plain file or folder")
    return members


def gzip_file(path: Path) -> Path:
    """``path`` replaced by ``path.gz`` (same bytes, gzipped; mtime 0: reproducible)."""
    out = path.with_name(path.name + ".gz")
    with (
        path.open("rb") as src,
        out.open("wb") as raw,
        gzip.GzipFile(filename=path.name, fileobj=raw, mode="wb", mtime=0) as dst,
    ):
        shutil.copyfileobj(src, dst)
    path.unlink()
    return out


def land(tarball: Path, dest: Path, keep_trajectories: bool = False) -> list[str]:
    """Unpack ``tarball`` into the new folder ``dest`` and trim it (module docstring); returns
    what was changed, one line each."""
    if dest.exists():
        raise FileExistsError(f"{dest}: exists; a landed job is never overwritten (remove it)")
    with tarfile.open(tarball, "r:gz") as tar:
        members = check_members(tar)
        dest.parent.mkdir(parents=True, exist_ok=True)
        stage = Path(tempfile.mkdtemp(prefix=f".{dest.name}.", dir=dest.parent))
        try:
            tar.extractall(stage, members=members)
            done = trim(stage, keep_trajectories)
            stage.rename(dest)
        except BaseException:
            shutil.rmtree(stage, ignore_errors=True)
            raise
    return done


def trim(stage: Path, keep_trajectories: bool) -> list[str]:
    """Trim an unpacked job in place (module docstring); returns what was changed."""
    done = []
    for run in sorted(stage.glob("run_*")):
        if (run / "metrics.csv").is_file():
            (run / "metrics.csv").unlink()
            done.append(f"left out {run.name}/metrics.csv")
        if (run / "metrics.jsonl").is_file():
            gzip_file(run / "metrics.jsonl")
            done.append(f"gzipped {run.name}/metrics.jsonl")
    for log in sorted(stage.glob("train_*.log")):
        gzip_file(log)
        done.append(f"gzipped {log.name}")
    if not keep_trajectories:
        for traj in sorted(stage.glob("**/trajectories.npz")):
            traj.unlink()
            done.append(f"left out {traj.relative_to(stage)}")
    return done


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(
        description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter
    )
    p.add_argument("tarball", type=Path, help="a GPU job's job.tar.gz")
    p.add_argument("dest", type=Path, help="the new folder, e.g. results/jobs_matrix/<job>")
    p.add_argument("--keep-trajectories", action="store_true",
                   help="keep eval/trajectories.npz (the data of Fig. 2)")  # fmt: skip
    args = p.parse_args(argv)
    if not args.tarball.is_file():
        p.error(f"tarball {args.tarball}: no such file")
    try:
        done = land(args.tarball, args.dest, args.keep_trajectories)
    except (FileExistsError, ValueError, tarfile.TarError) as e:
        p.error(str(e))
    for line in done:
        print(line)
    for name in ("gpu.txt", "steps.txt"):
        if (args.dest / name).is_file():
            print(f"{name}: " + (args.dest / name).read_text(encoding="utf-8").strip())
    size = sum(f.stat().st_size for f in args.dest.rglob("*") if f.is_file())
    print(f"landed {args.dest} ({size / 1e6:.1f} MB)")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
