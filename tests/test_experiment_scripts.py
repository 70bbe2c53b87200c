"""The experiment scripts that had no test (experiments/lock_angle_sweep.py, sim2sim.py,
reference_gait.py, train_log_curve.py, bench_iteration.py, bench_env.py, bench_mpc.py), each run
in-process on the tiniest inputs: the table it writes has the expected rows and columns, its
numbers are finite and plausible, and bad input is refused before any rollout.

sim2sim.py runs an export of random 16-unit networks (tests/tiny_exports.py) with 1.1 s scored
episodes; lock_angle_sweep.py and reference_gait.py run the reference generator on one shared
compiled sweep (same env config and batch shape); bench_iteration.py trains a 4-env, 16-unit
ref_sac run per variant (``python -m faultquad.train`` subprocesses sharing the session's
compilation cache).
"""

from __future__ import annotations

import copy
import json
import math
import os
import shutil
import subprocess
import sys
from pathlib import Path

import mujoco
import numpy as np
import pytest
from experiment_module import load_experiment
from tiny_exports import tiny_policy_export

from faultquad.agents.pearl import train as pearl_train
from faultquad.envs import env as fq_env
from faultquad.envs import faults
from faultquad.training import metrics_log

REPO = Path(__file__).parents[1]
PNG = b"\x89PNG\r\n\x1a\n"
STORED_RUN = REPO / "benchmarks" / "gpu_h100_ref_metarl_1seed"  # a killed H100 run's log


def _rows(text: str, first_cell: str) -> list[list[str]]:
    """The cells of the markdown rows whose first cell is ``first_cell``."""
    return [
        [c.strip() for c in line.strip().strip("|").split("|")]
        for line in text.splitlines()
        if line.startswith(f"| {first_cell} |")
    ]


def _floats(cell: str, sep: str = " / ") -> list[float]:
    return [float(x.replace(",", "")) for x in cell.split(sep)]


def _assert_criteria(falls: float, x: float, yaw: float, max_x: float) -> None:
    """Plausible per-cell means of a short episode: a fall rate, an x-distance a robot can walk
    in the episode, a mean |yaw|."""
    assert 0.0 <= falls <= 1.0
    assert math.isfinite(x) and -max_x < x < max_x
    assert 0.0 <= yaw < 1.0


@pytest.fixture(scope="module")
def tiny_export(tmp_path_factory: pytest.TempPathFactory) -> Path:
    # the shortest episode the export's config allows: 55 steps, more than its 50 explore steps
    env = fq_env.EnvConfig(episode_length_s=1.1)
    return tiny_policy_export(tmp_path_factory.mktemp("scripts") / "policy", env=env)[0]


# --------------------------------------------------------------------------- lock_angle_sweep


@pytest.mark.slow
def test_lock_angle_sweep_one_row_per_joint_one_cell_per_angle(tmp_path: Path) -> None:
    """The reference generator (its 5 s episodes): one row per (source, joint) with the healthy
    posture, near the stored GPU sweep's (results/ab_hindhip/lock_angle_sweep.md: HL_hip -1.11
    rad, Σ 0.39 rad², 16 episodes), and a falls / x / cos θ / |yaw| cell per lock angle, no
    falls; an unknown joint is refused before any rollout, nothing written."""
    sweep = load_experiment("lock_angle_sweep")
    out = tmp_path / "angles.md"
    argv = ["reference", "--joints", "HL_hip", "--angles=-1.2,-0.6", "--episodes", "2"]
    assert sweep.main([*argv, "--out", str(out)]) == 0
    text = out.read_text()
    assert "| source | Σ(q − J_init)² (rad²) | joint | posture (rad) | @-1.2 | @-0.6 |" in text
    assert "then the scored 5 s episode)" in text  # the source's own episode length
    (row,) = _rows(text, "reference")
    assert len(row) == 6 and row[2] == "HL_hip"
    assert float(row[1]) == pytest.approx(0.39, abs=0.1)
    assert float(row[3]) == pytest.approx(-1.11, abs=0.1)
    for cell in row[4:]:
        falls, x, cos_theta, yaw = _floats(cell)
        assert falls == 0.0 and 0.5 < x < 2.5 and 0.0 <= yaw < 1.0  # stored: 1.64, 1.30 m
        assert -1.0 <= cos_theta <= 1.0
        assert "**" not in cell  # 0.5-2.5 m with a hip locked: never at the bar
    with pytest.raises(faults.FaultSpecError, match="unknown motor 'HL_hop'"):
        sweep.main(["reference", "--joints", "HL_hop", "--out", str(tmp_path / "bad.md")])
    assert not (tmp_path / "bad.md").exists()


def test_lock_angle_sweep_bolds_the_cells_at_the_bar() -> None:
    """A cell is bold where its episodes' means meet the bar: 2.3 m, cos θ 0.999, yaw 0.05 rad
    and no fall do; one fall in four episodes, or the mean x 2.19 m, does not."""
    sweep = load_experiment("lock_angle_sweep")

    def episodes(x: float, falls: list[float]) -> dict[str, np.ndarray]:
        n = len(falls)
        return {"x_distance": np.full(n, x), "cos_theta": np.full(n, 0.999),
                "yaw": np.full(n, 0.05), "fall_rate": np.asarray(falls)}  # fmt: skip

    assert sweep.cell(episodes(2.3, [0, 0, 0, 0])) == "**0.00 / 2.30 / 0.9990 / 0.050**"
    assert sweep.cell(episodes(2.3, [0, 1, 0, 0])) == "0.25 / 2.30 / 0.9990 / 0.050"
    assert sweep.cell(episodes(2.19, [0, 0, 0, 0])) == "0.00 / 2.19 / 0.9990 / 0.050"


def test_lock_angle_tally_counts_bold_cells_and_compares_seeds(tmp_path: Path) -> None:
    """experiments/lock_angle_tally.py on two hand-written sweep tables: the bold cells are at
    the bar, a non-zero fall rate is a fall, --sources keeps one arm's matching exports and
    --joints the named joints; per seed, arm A has shares 1 and 0.5 of its cells at the bar, B
    0 and 0.5, so A − B is +0.50 with the Welch half-width t(2) · sqrt(2 · 0.125 / 2) = 1.52; at
    the paper's angle A's 1, 1 against B's 0, 1 leave one degree of freedom, t(1) · 0.5 = 6.35."""
    tally = load_experiment("lock_angle_tally")
    head = ("# Lock angle against the policy's posture\n\ntext\n\n"
            "| source | Σ(q − J_init)² (rad²) | joint | posture (rad) | @-0.9 | @-0.6 |\n"
            "| --- | --- | --- | --- | --- | --- |\n")  # fmt: skip
    at, miss, fall = "**0.00 / 2.40 / 0.9990 / 0.020**", "0.00 / 2.00 / 0.9990 / 0.020", \
        "0.25 / 1.00 / 0.9000 / 0.300"  # fmt: skip
    (tmp_path / "a.md").write_text(
        head + f"| x/a1 | 0.3 | HL_hip | -0.9 | {at} | {at} |\n"
        f"| x/a2 | 0.3 | HL_hip | -0.9 | {at} | {fall} |\n"
        f"| y/other | 0.3 | HL_hip | -0.9 | {at} | {at} |\n"
        f"| x/a1 | 0.3 | FL_hip | -0.9 | {miss} | {miss} |\n"
    )
    (tmp_path / "b.md").write_text(
        head + f"| b1 | 0.3 | HL_hip | -0.9 | {miss} | {fall} |\n"
        f"| b2 | 0.3 | HL_hip | -0.9 | {at} | {miss} |\n"
    )
    out = tmp_path / "tally.md"
    argv = [f"A={tmp_path / 'a.md'}", f"B={tmp_path / 'b.md'}", "--sources", "A=x/",
            "--joints", "HL_hip", "--versus", "B,A", "--out", str(out)]  # fmt: skip
    assert tally.main(argv) == 0
    text = out.read_text()
    assert "Seeds: A 2, B 2." in text
    assert "| hind hips | -0.9 (the paper's) | 2 / 2 (0) | 1 / 2 (0) |" in text
    assert "| hind hips | -0.6 | 1 / 2 (1) | 0 / 2 (1) |" in text
    assert "| all | | 3 / 4 (1) | 1 / 4 (1) |" in text
    assert "| at_bar, all | 0.75 | 0.25 | +0.50 ± 1.52 |" in text
    assert "| at_bar, paper's angles | 1.00 | 0.50 | +0.50 ± 6.35 |" in text
    with pytest.raises(SystemExit, match="expected ARM=TEXT with ARM one of A, B"):
        tally.main([*argv[:2], "--sources", "C=x", "--out", str(out)])
    with pytest.raises(SystemExit, match="no cells left for A"):
        tally.main([*argv[:2], "--joints", "HR_hip", "--out", str(out)])
    (tmp_path / "none.md").write_text("# not a sweep\n")
    with pytest.raises(SystemExit, match="no lock_angle_sweep.py table"):
        tally.main([f"A={tmp_path / 'none.md'}", "--out", str(out)])


# --------------------------------------------------------------------------- sim2sim


def test_sim2sim_conditions_change_the_model() -> None:
    """Each MuJoCo-C condition changes what its name says, and only that; the training solver
    is the scene's own (train_solver's docstring: Newton, 4 iterations, 8 line-search,
    pyramidal, no eulerdamp)."""
    s2s = load_experiment("sim2sim")
    base = fq_env.FaultQuadEnv().mj_model
    models = {}
    for name, modify in s2s.CONDITIONS.items():
        m = copy.deepcopy(base)
        modify(m)
        models[name] = m
    torso, floor = base.body("torso").id, base.geom("floor").id
    same = models["C, training solver"]
    assert same.opt.solver == mujoco.mjtSolver.mjSOL_NEWTON
    assert (same.opt.iterations, same.opt.ls_iterations) == (4, 8)
    assert same.opt.cone == mujoco.mjtCone.mjCONE_PYRAMIDAL
    assert same.opt.disableflags & int(mujoco.mjtDisableBit.mjDSBL_EULERDAMP)
    np.testing.assert_array_equal(same.body_mass, base.body_mass)
    default = models["C, MuJoCo default solver"]
    assert (default.opt.iterations, default.opt.ls_iterations) == (100, 50)
    assert default.opt.cone == mujoco.mjtCone.mjCONE_ELLIPTIC
    assert not default.opt.disableflags & int(mujoco.mjtDisableBit.mjDSBL_EULERDAMP)
    heavy = models["C, torso +20 %"]
    assert heavy.body_mass[torso] == pytest.approx(1.2 * base.body_mass[torso])
    np.testing.assert_allclose(heavy.body_inertia[torso], 1.2 * base.body_inertia[torso])
    others = np.arange(base.nbody) != torso
    np.testing.assert_array_equal(heavy.body_mass[others], base.body_mass[others])
    slippery = models["C, friction 0.5"]
    assert base.npair > 0 and np.all(slippery.pair_friction[:, :2] == 0.5)
    assert slippery.geom_friction[floor, 0] == 0.5 and base.geom_friction[floor, 0] != 0.5


@pytest.mark.slow
def test_sim2sim_table_has_the_mjx_column_and_every_condition(
    tiny_export: Path, tmp_path: Path
) -> None:
    """A row per lock with the MJX sweep's seed slot first, then one x / falls / |yaw| cell per
    MuJoCo-C condition, each plausible for a 1.1 s episode."""
    s2s = load_experiment("sim2sim")
    crit = ("x_distance", "cos_theta", "yaw", "fall_rate")
    seed0, seed1 = (1.0, 0.99, 0.1, 0.5), (2.4, 0.999, 0.05, 1 / 3)  # 2 seeds x 3 episodes
    arrays = {
        f"tiny/none/{c}": np.array([[a] * 3, [b] * 3])
        for c, a, b in zip(crit, seed0, seed1, strict=True)
    }
    (tmp_path / "eval").mkdir()
    np.savez(tmp_path / "eval" / "episodes.npz", **arrays)
    out = tmp_path / "s2s.md"
    argv = [tiny_export.as_posix(), "--mjx", str(tmp_path / "eval"), "--method", "tiny"]
    argv += ["--seed-index", "1", "--locks", "none", "--episodes", "1", "--out", str(out)]
    assert s2s.main(argv) == 0
    text = out.read_text()
    assert "| lock | MJX (its GPU sweep) | " + " | ".join(s2s.CONDITIONS) + " |" in text
    # the export's own protocol: 50 explore steps + the one that infers z, 1.1 s scored
    assert "1.02 s exploration (50 transitions of context), then the scored 1.1 s" in text
    (row,) = _rows(text, "none")
    assert row[1] == "2.40 / 0.33 / 0.050"  # seed slot 1's means
    assert len(row) == 2 + len(s2s.CONDITIONS)
    for cell in row[2:]:
        x, falls, yaw = _floats(cell)
        _assert_criteria(falls, x, yaw, max_x=1.0)
    with pytest.raises(faults.FaultSpecError, match="unknown motor"):
        s2s.main([tiny_export.as_posix(), "--locks", "HL_hop", "--out", str(tmp_path / "b.md")])
    assert not (tmp_path / "b.md").exists()


# --------------------------------------------------------------------------- reference_gait


@pytest.mark.slow
def test_reference_gait_table_per_condition(tmp_path: Path) -> None:
    """A mean ± std row per condition (the healthy one labelled so), the returned text is the
    file written; the generator alone meets the docstring's bar on the healthy robot (stored
    H100 table: 2.00 m) and a locked front hip slows it (stored: 0.58 m). 2 conditions x 2
    episodes of 5 s: the program lock_angle_sweep's test compiled."""
    ref = load_experiment("reference_gait")
    out = tmp_path / "sub" / "ref.md"
    text = ref.main(["--episodes", "2", "--conditions", "none,FL_hip", "--out", str(out)])
    assert out.read_text(encoding="utf-8") == text
    assert text.startswith("Reference generator alone (zero residual), 5 s episodes, v_d = 0.5")
    assert "mean ± std over 2 episodes per condition" in text
    stats = {}
    for label in ("healthy", "FL_hip"):
        (row,) = _rows(text, label)
        stats[label] = [_floats(cell, " ± ") for cell in row[1:]]  # x, cos θ, |yaw|, falls
        assert len(stats[label]) == 4 and all(std >= 0.0 for _, std in stats[label])
        (_, _), (cos, _), (yaw, _), (falls, _) = stats[label]
        assert -1.0 <= cos <= 1.0 and 0.0 <= yaw < 1.0 and falls == 0.0
    x, cos = stats["healthy"][0][0], stats["healthy"][1][0]
    assert 1.5 <= x <= 2.5 and cos >= 0.95
    assert 0.2 < stats["FL_hip"][0][0] < x - 0.5
    with pytest.raises(faults.FaultSpecError, match="unknown motor"):
        ref.main(["--conditions", "none,FL_kne", "--out", str(tmp_path / "bad.md")])
    assert not (tmp_path / "bad.md").exists()


# --------------------------------------------------------------------------- train_log_curve


def test_train_log_curve_reproduces_the_stored_curve(tmp_path: Path) -> None:
    """The stored H100 log (the progress lines of an older trainer, 'sps') gives back the
    stored learning_curve.csv byte for byte, and a PNG."""
    curve = load_experiment("train_log_curve")
    out = tmp_path / "curve"
    argv = [str(STORED_RUN / "train.log.gz"), "--envs-per-iteration", "20480", "--every", "25"]
    curve.main([*argv, "--label", "ref_metarl (1 seed, H100)", "--out", str(out)])
    assert out.with_suffix(".csv").read_text() == (STORED_RUN / "learning_curve.csv").read_text()
    assert out.with_suffix(".png").read_bytes()[:8] == PNG


def test_train_log_curve_reads_the_trainers_progress_lines(tmp_path: Path) -> None:
    """Lines formatted as the training loop prints them now (metrics_log.format_progress with
    'env steps/s' and the PEARL trainer's progress keys; losses absent while warming up): every
    kept iteration is a row, 'k' scaled, the others dropped, noise lines ignored."""
    curve = load_experiment("train_log_curve")
    keys = pearl_train.SPEC.progress_keys(pearl_train.TrainConfig())
    lines = ["compiling the training iteration ...", "some warning"]
    steps = ((1, 812.3, 25), (2, 19_700.0, 26), (40, 31.5, 30), (1000, 2e5, 3700),
             (1500, 1.2e6, 90_000))  # fmt: skip
    for it, sps, elapsed in steps:
        host = {"episode_return": -37.5 + it, "fall_rate": 0.25, "loss/critic": 1.5, "kl": 0.0625}
        shown = {k: host[k] for k in keys if it > 1 or k not in ("loss/critic", "kl")}
        lines.append(metrics_log.format_progress(
            it, 2000, steps_per_s=1.0, elapsed_s=elapsed, metrics={"env steps/s": sps, **shown}
        ))  # fmt: skip
    log = tmp_path / "train.log"
    log.write_text("\n".join(lines) + "\n")
    out = tmp_path / "c"
    curve.main([str(log), "--envs-per-iteration", "10", "--every", "500", "--out", str(out)])
    assert out.with_suffix(".csv").read_text().splitlines() == [
        "iteration,elapsed_s,env_steps,env_steps_per_s,episode_return,fall_rate,loss_critic,kl",
        "1,25,10,812,-36.5,0.25,,",
        "2,26,20,19700,-35.5,0.25,1.5,0.0625",  # 19.7k
        "1000,3700,10000,200000,962.5,0.25,1.5,0.0625",  # 200.0k; iteration 40 left out
        "1500,90000,15000,1200000,1462.5,0.25,1.5,0.0625",  # 1.20M; elapsed 1d 01:00:00
    ]
    assert out.with_suffix(".png").read_bytes()[:8] == PNG
    # a model-based trainer's line (its own loss keys): a row, the PEARL loss columns empty
    grbal = metrics_log.format_progress(
        7, 10, steps_per_s=1.0, elapsed_s=61.0,
        metrics={"env steps/s": 5e3, "episode_return": 3.25, "fall_rate": 0.0,
                 "model/meta_loss": 0.5},
    )  # fmt: skip
    log.write_text(grbal + "\n")
    curve.main([str(log), "--envs-per-iteration", "10", "--out", str(out)])
    assert out.with_suffix(".csv").read_text().splitlines()[1] == "7,61,70,5000,3.25,0,,"
    log.write_text("compiling the training iteration ...\n")
    with pytest.raises(SystemExit, match="train.log: no progress line with an episode_return"):
        curve.main([str(log), "--envs-per-iteration", "10", "--out", str(out)])


# --------------------------------------------------------------------------- bench_iteration

# tests/tiny_configs.py as flags; one iteration program (no warm-up one)
TINY_TRAIN_FLAGS = [
    "--method", "ref_sac", "--num-envs", "4", "--env-steps-per-iteration", "4",
    "--grad-steps-per-iteration", "1", "--warmup-iterations", "0",
    "--critic-warmup-iterations", "0", "--replay-capacity", "64", "--explore-steps", "3",
    "--context-windows", "4", "--checkpoint-every", "100", "--keep-checkpoints", "1",
    "--agent.encoder-hidden", "16,16", "--agent.actor-hidden", "16,16",
    "--agent.critic-hidden", "16,16", "--agent.value-hidden", "16,16",
    "--agent.batch-size", "8", "--agent.context-size", "4",
]  # fmt: skip


@pytest.mark.slow
def test_bench_iteration_times_each_variant(tmp_path: Path, capsys) -> None:
    """Two variants of 3 tiny ref_sac iterations (the second with a host-side flag only, so its
    subprocess loads the first one's programs from the compilation cache): a row each, the
    iterations after --skip timed, mean >= min > 0, the reference's ratio 1, the other's the
    ratio of the means; bad options refused before any training."""
    bench = load_experiment("bench_iteration")
    out = tmp_path / "it.md"
    argv = ["--iterations", "3", "--skip", "1", "--variant", "ref="]
    argv += ["--variant", "tl=--time-limit-s 600"]  # host-side only: the same programs
    assert bench.main([*argv, "--out", str(out), "--", *TINY_TRAIN_FLAGS]) == 0
    text = out.read_text(encoding="utf-8")
    assert "3 iterations per variant, iterations 2-3 timed." in text
    assert text.startswith("Common flags: `--method ref_sac --num-envs 4 ")
    rows = {r[0]: r[1:] for name in ("ref", "tl") for r in _rows(text, name)}
    assert rows["ref"][0] == "``" and rows["tl"][0] == "`--time-limit-s 600`"
    for _, mean, least, _ in rows.values():
        assert 0.0 < float(least) <= float(mean) < 30.0  # s; tiny: ~0.01-0.1 s
    assert rows["ref"][3] == "1.00"
    # The ratio of the unrounded means, printed to 0.01, must lie within what the printed
    # means (rounded to 0.1 ms; tiny iterations take ~10 ms, so ±0.5 % each) allow.
    tl, ref = float(rows["tl"][1]), float(rows["ref"][1])
    low, high = (tl - 5e-5) / (ref + 5e-5), (tl + 5e-5) / max(ref - 5e-5, 1e-9)
    assert low - 0.005 <= float(rows["tl"][3]) <= high + 0.005
    capsys.readouterr()
    for bad, message in (
        (["--iterations", "3", "--skip", "3", "--variant", "a="], "--skip 3 must be below"),
        (["--variant", "noflags"], "--variant 'noflags': expected NAME=\"FLAGS\""),
    ):
        with pytest.raises(SystemExit) as exc:
            bench.main(bad)
        assert exc.value.code == 2
        assert message in capsys.readouterr().err


# --------------------------------------------------------------------------- bench_env


@pytest.mark.slow
def test_bench_env_row_per_batch_size(tmp_path: Path, capsys) -> None:
    """A row for the one batch size: both throughputs positive and the ratio theirs; a bad
    --locks is a usage error before any compilation, naming the option."""
    bench = load_experiment("bench_env")
    out = tmp_path / "env.md"
    argv = ["--num-envs", "2", "--steps", "2", "--repeats", "1", "--locks", "train"]
    bench.main([*argv, "--out", str(out)])
    text = out.read_text()
    assert "2 control steps per call, locks drawn from train" in text
    assert "| num_envs | bare mjx.step (ctrl steps/s) | full faultquad step (ctrl steps/s) " in text
    (row,) = _rows(text, "2")
    bare, full, ratio = (float(c.replace(",", "")) for c in row[1:])
    assert bare > 0 and full > 0
    assert ratio == pytest.approx(full / bare, rel=0.01, abs=2e-3)
    with pytest.raises(SystemExit) as exc:
        bench.main(["--locks", "FL_kne", "--out", str(tmp_path / "bad.md")])
    assert exc.value.code == 2
    assert "--locks: unknown motor 'FL_kne'" in capsys.readouterr().err
    assert not (tmp_path / "bad.md").exists()


# --------------------------------------------------------------------------- bench_mpc


@pytest.mark.slow
def test_bench_mpc_row_per_method_and_batch(tmp_path: Path) -> None:
    """GrBAL and ReBAL (their default model sizes; the script has no flag for them) planning 8
    candidates x horizon 2 for 2 envs: a row each, median >= best > 0, per-env = median / 2;
    a bad planner size or method is a ValueError naming it."""
    bench = load_experiment("bench_mpc")
    out = tmp_path / "mpc.md"
    argv = ["--num-envs", "2", "--num-candidates", "8", "--horizon", "2", "--repeats", "2"]
    text = bench.main([*argv, "--out", str(out)])
    assert out.read_text() == text
    assert "8 candidates x horizon 2, CEM rounds 0" in text and "median / best of 2 calls" in text
    for method in ("grbal", "rebal"):
        (row,) = _rows(text, method)
        n, median, best, per_env, compile_s = (float(c) for c in row[1:])
        assert n == 2 and 0.0 < best <= median and compile_s > 0.0
        assert per_env == pytest.approx(median / 2, abs=6e-3)
    with pytest.raises(ValueError, match="horizon must be a positive int"):
        bench.main(["--horizon", "0"])
    with pytest.raises(ValueError, match="method must be one of"):
        bench.main(["--methods", "magic", "--num-envs", "1"])


# --------------------------------------------------------------------------- land_job


def _tarball(path: Path, files: dict[str, bytes]) -> Path:
    import io
    import tarfile

    with tarfile.open(path, "w:gz") as tar:
        for name, data in files.items():
            info = tarfile.TarInfo(name)
            info.size = len(data)
            tar.addfile(info, io.BytesIO(data))
    return path


def test_land_job_trims_a_job_into_a_new_folder(tmp_path: Path, capsys, monkeypatch) -> None:
    """A job's tarball lands as the stored jobs are kept: metrics.jsonl and the training log
    gzipped (same bytes), metrics.csv and trajectories.npz left out (kept with
    --keep-trajectories), the rest as it came; an existing folder and a member outside the
    folder are refused, nothing written, and a failure while trimming leaves no folder."""
    import gzip

    from faultquad.training import metrics_log as ml

    land = load_experiment("land_job")
    rows = b'{"step": 1, "wall_s": 2.0}\n{"step": 2, "wall_s": 3.0}\n'
    files = {
        "./gpu.txt": b"NVIDIA H200, 143771 MiB\n", "./steps.txt": b"=== train 00:00:01\n",
        "./train_a.log": b"step 1/2\n", "./run_a/metrics.jsonl": rows,
        "./run_a/metrics.csv": b"step,wall_s\n", "./run_a/config.json": b"{}",
        "./eval/episodes.npz": b"npz", "./eval/trajectories.npz": b"big",
    }  # fmt: skip
    tarball = _tarball(tmp_path / "job.tar.gz", files)
    dest = tmp_path / "results" / "jobs" / "a"
    assert land.main([str(tarball), str(dest)]) == 0
    landed = sorted(str(f.relative_to(dest)) for f in dest.rglob("*") if f.is_file())
    assert landed == ["eval/episodes.npz", "gpu.txt", "run_a/config.json",
                      "run_a/metrics.jsonl.gz", "steps.txt", "train_a.log.gz"]  # fmt: skip
    assert gzip.decompress((dest / "run_a" / "metrics.jsonl.gz").read_bytes()) == rows
    assert [r["step"] for r in ml.read_metrics(dest / "run_a")] == [1, 2]
    assert gzip.decompress((dest / "train_a.log.gz").read_bytes()) == b"step 1/2\n"
    assert "gpu.txt: NVIDIA H200" in capsys.readouterr().out
    assert list((tmp_path / "results" / "jobs").iterdir()) == [dest]  # no staging folder left
    kept = tmp_path / "kept"
    assert land.main([str(tarball), str(kept), "--keep-trajectories"]) == 0
    assert (kept / "eval" / "trajectories.npz").read_bytes() == b"big"
    with pytest.raises(SystemExit):
        land.main([str(tarball), str(dest)])
    assert "exists; a landed job is never overwritten" in capsys.readouterr().err
    evil = _tarball(tmp_path / "evil.tar.gz", {"./ok.txt": b"", "../escape.txt": b"x"})
    with pytest.raises(SystemExit):
        land.main([str(evil), str(tmp_path / "evil")])
    assert "'../escape.txt' would land outside" in capsys.readouterr().err
    assert not (tmp_path / "evil").exists() and not (tmp_path / "escape.txt").exists()

    # a failure while trimming (here: the gzip of the log) leaves neither the folder nor a
    # staging folder behind
    def fail(path: Path) -> Path:
        raise OSError(f"{path.name}: disk full")

    monkeypatch.setattr(land, "gzip_file", fail)
    with pytest.raises(OSError, match="disk full"):
        land.land(tarball, tmp_path / "trimfail" / "a")
    assert list((tmp_path / "trimfail").iterdir()) == []


# --------------------------------------------------------------------------- slim_wheels


def test_slim_wheels_drops_the_unused_members_and_their_record_lines(
    tmp_path: Path, capsys
) -> None:
    """A wheel loses its members under mujoco/experimental/ and mujoco/mjx/test_data/ and their
    RECORD lines, keeps every other member byte for byte; a wheel with nothing to drop is left
    untouched and a folder without wheels is refused."""
    import zipfile

    slim = load_experiment("slim_wheels")
    kept = {"mujoco/__init__.py": b"import os\n", "mujoco/mjx/_src/io.py": b"x = 1\n"}
    dropped = {
        "mujoco/experimental/studio/app.so": b"\0" * 64,
        "mujoco/mjx/test_data/a.xml": b"<m/>",
    }
    record_path = "mujoco-3.17.0.dist-info/RECORD"
    record = "".join(f"{name},sha256=0,1\n" for name in [*kept, *dropped]) + f"{record_path},,\n"
    wheel = tmp_path / "whl" / "mujoco-3.17.0-cp312-cp312-linux_x86_64.whl"
    wheel.parent.mkdir()
    with zipfile.ZipFile(wheel, "w") as z:
        for name, data in {**kept, **dropped, record_path: record.encode()}.items():
            z.writestr(name, data)
    other = wheel.with_name("trimesh-5.2.4-py3-none-any.whl")
    with zipfile.ZipFile(other, "w") as z:
        z.writestr("trimesh/__init__.py", b"")
    other_bytes = other.read_bytes()

    slim.main([str(wheel.parent)])
    with zipfile.ZipFile(wheel) as z:
        assert sorted(z.namelist()) == sorted([*kept, record_path])
        assert all(z.read(name) == data for name, data in kept.items())
        lines = z.read(record_path).decode().splitlines()
    assert [ln.split(",")[0] for ln in lines] == [*kept, record_path]
    assert other.read_bytes() == other_bytes
    out = capsys.readouterr().out
    assert f"{wheel.name}: dropped 2 members" in out and f"{other.name}: dropped 0" in out
    assert not list(wheel.parent.glob("*.tmp"))
    with pytest.raises(SystemExit):
        slim.main([str(tmp_path)])
    assert "folder: no .whl files in" in capsys.readouterr().err


# --------------------------------------------------------------------------- yaw_vs_z


def test_yaw_vs_z_separates_seed_and_episode_yaw(tmp_path: Path) -> None:
    """Synthetic sweep, 3 seeds x 6 episodes, latent size 2: the training locks' mean z at the
    corners of a unit square; HL_hip's z beside FL_knee's, its distance growing with the
    episode, and its yaw = a per-seed offset (0.1, 0.2, 0.3) + a small rise with that distance
    (seed 0) or against it (seeds 1, 2): share between seeds and within-seed SD as computed by
    hand, rho +1 / -1 / -1, every episode nearest FL_knee."""
    yaw_vs_z = load_experiment("yaw_vs_z")
    corners = {"FL_hip": (0, 0), "FL_knee": (1, 0), "FR_hip": (0, 1), "FR_knee": (1, 1)}
    seeds, episodes = 3, 6
    steps = np.arange(episodes) * 0.02  # the episodes' distance from FL_knee's mean
    z = {lock: np.tile(np.asarray(c, float), (seeds, episodes, 1)) for lock, c in corners.items()}
    z["HL_hip"] = np.tile(np.stack([1.0 + steps, np.zeros(episodes)], -1), (seeds, 1, 1))
    sign = np.array([1.0, -1.0, -1.0])[:, None]
    hl_yaw = np.array([0.1, 0.2, 0.3])[:, None] + 0.01 * sign * np.arange(episodes)
    arrays = {f"m/{lock}/yaw": np.full((seeds, episodes), 0.02) for lock in corners}
    arrays["m/HL_hip/yaw"] = hl_yaw
    (tmp_path / "eval").mkdir()
    np.savez(tmp_path / "eval" / "episodes.npz", **arrays)
    np.savez(tmp_path / "eval" / "latents.npz", **{f"m/{k}": v for k, v in z.items()})
    r = yaw_vs_z.lock_rows(z, hl_yaw, "HL_hip", list(corners))
    within = hl_yaw.var(axis=1, ddof=1).mean()
    between = hl_yaw.mean(axis=1).var(ddof=1)
    assert r["between_share"] == pytest.approx(between / (between + within))
    assert r["within_sd"] == pytest.approx(np.sqrt(within))
    np.testing.assert_allclose(r["rho"], [1.0, -1.0, -1.0])
    assert r["nearest"] == {"FL_knee": seeds * episodes}
    out = tmp_path / "yz.md"
    assert yaw_vs_z.main([str(tmp_path / "eval"), "--locks", "HL_hip", "--out", str(out)]) == 0
    (row,) = _rows(out.read_text(), "m")
    assert row[1:4] == ["HL_hip", "3 × 6", "0.125 0.175 0.275"]
    assert row[7] == "-1.00 [-1.00, +1.00]" and row[8] == "FL_knee 18"
    with pytest.raises(SystemExit, match="has no episodes of \\['HR_hip'\\]"):
        yaw_vs_z.main([str(tmp_path / "eval"), "--locks", "HR_hip", "--out", str(out)])
    (tmp_path / "eval" / "latents.npz").unlink()  # a sweep of methods without a latent
    with pytest.raises(SystemExit, match="eval: no latents.npz"):
        yaw_vs_z.main([str(tmp_path / "eval"), "--out", str(out)])


# --------------------------------------------------------------------------- reward_by_lock


@pytest.mark.slow
def test_reward_by_lock_returns_match_a_plain_rollout() -> None:
    """The recorded terms of the generator's scored episodes sum, step by step until the
    episode ends, to the return of a plain env.step loop from the same reset key (the
    reference acts with a zero residual, so the loop needs no agent)."""
    import jax
    import jax.numpy as jnp

    from faultquad.eval import sweep
    from faultquad.eval.sources import reference_source

    rbl = load_experiment("reward_by_lock")
    env_cfg = fq_env.EnvConfig(episode_length_s=0.6)
    source = reference_source(env_cfg)
    fault_set = faults.parse_fault_set("none,FR_knee")
    records = rbl.reward_records(source, fault_set, seeds=1, episodes=2)
    terms = rbl.weighted_terms(source.env_config)
    assert records["valid"].shape == (2, 1, 2, 30)
    env = fq_env.FaultQuadEnv(source.env_config)
    step = jax.jit(env.step)
    keys = sweep.episode_keys(0, 1, 2)
    for i in range(fault_set.size):
        for e in range(2):
            state = env.reset(jax.random.split(keys[0, e], 5)[3], fault_set[i])
            total, steps = 0.0, 0
            for _ in range(env.episode_steps):
                state = step(state, jnp.zeros(env.action_size))
                total, steps = total + float(state.reward), steps + 1
                if float(state.done) > 0:
                    break
            recorded = sum(records[f"reward/{t}"][i, 0, e].sum() for t in terms)
            assert int(records["valid"][i, 0, e].sum()) == steps
            np.testing.assert_allclose(recorded, total, rtol=1e-4, atol=1e-4)
    rows = rbl.lock_rows(records, tuple(fault_set.names), terms)
    for r in rows:  # the term columns add up to the reward per step
        np.testing.assert_allclose(sum(r[t] for t in terms), r["per_step"], atol=1e-6)


@pytest.mark.slow
def test_reward_by_lock_table_per_source_and_lock(tiny_export: Path, tmp_path: Path) -> None:
    rbl = load_experiment("reward_by_lock")
    out = tmp_path / "rbl.md"
    with pytest.raises(SystemExit):  # refused before any rollout
        rbl.main([str(tiny_export), "--names", "a,b", "--out", str(out)])
    with pytest.raises(SystemExit):
        rbl.main([str(tiny_export), str(tmp_path / "nope"), "--out", str(out)])
    assert not out.exists()
    rbl.main([str(tiny_export), "--names", "tiny", "--locks", "none,HL_hip", "--seeds", "1",
              "--episodes", "2", "--out", str(out)])  # fmt: skip
    text = out.read_text()
    assert "## tiny" in text and "velocity_tracking" in text
    for lock in ("none", "HL_hip"):
        (row,) = _rows(text, lock)
        falls, steps, per_step, ret = float(row[1]), float(row[2]), float(row[3]), float(row[4])
        assert 0.0 <= falls <= 1.0 and 0 < steps <= 55
        assert math.isfinite(per_step) and math.isfinite(ret)


def test_run_divergence_finds_the_first_differing_iteration(tmp_path: Path) -> None:
    """experiments/run_divergence.py: two logs equal up to iteration 2 but for their timings,
    one metric off by 1 % at iteration 3; B's iterations cost twice A's (median from
    ``--timing-from``); configs that differ beyond the name are refused."""
    div = load_experiment("run_divergence")
    for name, last, cost in (("a", 1.00, 1.0), ("b", 1.01, 2.0)):
        run = tmp_path / name
        run.mkdir()
        rows = [{"step": i, "wall_s": 0.1 * i + cost, "iteration_s": (0.3 + i) * cost,
                 "env_steps_per_s": 1e5 * i, "episode_return": -1.0 * i, "kl": 2.0,
                 "loss/critic": last if i == 3 else 5.0} for i in (1, 2, 3)]  # fmt: skip
        (run / "metrics.jsonl").write_text("".join(json.dumps(r) + "\n" for r in rows))
        (run / "config.json").write_text(json.dumps({"name": name, "agent": {"lr": 3e-4}}))
    out = tmp_path / "div.md"
    assert div.main([str(tmp_path / "a"), str(tmp_path / "b"), "--out", str(out)]) == 0
    text = out.read_text()
    assert "first differ at iteration 3" in text
    assert _rows(text, "1")[0][1:4] == ["0/4", "0.0e+00", "—"] and _rows(text, "2")[0][1] == "0/4"
    row3 = _rows(text, "3")[0]
    assert row3[1:4] == ["1/4", "9.9e-03", "loss/critic"]  # 0.01 / 1.01
    assert "## Timings" not in text  # no iteration from the default 10 on
    assert div.main([str(tmp_path / "a"), str(tmp_path / "b"), "--out", str(out),
                     "--timing-from", "2"]) == 0  # fmt: skip
    text = out.read_text()
    assert _rows(text, "A")[0][1:] == ["1.1", "2.8000", "1.3"]  # median of 2.3 and 3.3
    assert _rows(text, "B")[0][1:] == ["2.1", "5.6000", "2.3"]
    assert "B / A per iteration: 2.00×." in text
    with pytest.raises(SystemExit, match="--timing-from: 0"):
        div.main([str(tmp_path / "a"), str(tmp_path / "b"), "--out", str(out),
                  "--timing-from", "0"])  # fmt: skip
    assert div.main([str(tmp_path / "a"), str(tmp_path / "a"), "--out", str(out)]) == 0
    assert "identical in every logged metric" in out.read_text()
    (tmp_path / "b" / "config.json").write_text(json.dumps({"name": "b", "agent": {"lr": 1e-3}}))
    with pytest.raises(SystemExit, match=r"configs differ in \['agent.lr'\]"):
        div.main([str(tmp_path / "a"), str(tmp_path / "b"), "--out", str(out)])


def test_gpu_job_require_card_runs_nothing_on_another_card(tmp_path: Path) -> None:
    """experiments/gpu_job.sh REQUIRE_CARD=H200: on a machine whose nvidia-smi names an H100 (or
    that has none) it exits 3 naming the card, before anything is installed or written; on an
    H200 it goes on (no steps: it records the card and packs the empty job)."""
    script = Path(__file__).parents[1] / "experiments" / "gpu_job.sh"
    fake_bin = tmp_path / "bin"
    fake_bin.mkdir()

    def run(card: str | None) -> subprocess.CompletedProcess[str]:
        smi = fake_bin / "nvidia-smi"
        smi.unlink(missing_ok=True)
        if card is not None:
            smi.write_text(f"#!/bin/sh\necho '{card}'\n")
            smi.chmod(0o755)
        env = {**os.environ, "REQUIRE_CARD": "H200",
               "PATH": f"{fake_bin}:{Path(sys.executable).parent}:/usr/bin:/bin",
               "FQ_NO_INSTALL": "1", "OUT": str(tmp_path / "out"),
               "STAGE": str(tmp_path / "stage")}  # fmt: skip
        return subprocess.run(["bash", str(script)], env=env, capture_output=True, text=True,
                              timeout=120, check=False)  # fmt: skip

    for card, shown in (("NVIDIA H100 80GB HBM3", "NVIDIA H100 80GB HBM3"), (None, "none")):
        done = run(card)
        assert done.returncode == 3, done.stderr
        assert f"REQUIRE_CARD=H200: this machine's card is '{shown}'; nothing run" in done.stderr
        assert not (tmp_path / "out").exists() and not (tmp_path / "stage").exists()
    done = run("NVIDIA H200")
    assert done.returncode == 0, done.stderr
    assert (tmp_path / "stage" / "gpu.txt").read_text().startswith("NVIDIA H200")
    assert (tmp_path / "out" / "job.tar.gz").is_file()


def _landed_job(root: Path, name: str, card: str, x_by_seed: list[float]) -> Path:
    """A landed A/B job as read_arm.sh reads it: eval/episodes.npz of one method, its one
    run_<name>/ (config and a 400 s log of every seed's return) and gpu.txt."""
    job = root / name
    (job / "eval").mkdir(parents=True)
    seeds = len(x_by_seed)
    crit = dict(cos_theta=0.999, yaw=0.02, fall_rate=0.0, distance_ratio=1.0)
    arrays = {}
    for lock in (faults.HEALTHY, *faults.ALL8_LOCKS):
        arrays |= {f"{name}/{lock}/{c}": np.full((seeds, 4), v) for c, v in crit.items()}
        arrays[f"{name}/{lock}/x_distance"] = np.repeat(np.array(x_by_seed)[:, None], 4, axis=1)
    np.savez(job / "eval" / "episodes.npz", **arrays)
    run = job / f"run_{name}"
    run.mkdir()
    cfg = {"train_locks": "train", "num_seeds": seeds, "agent": {"initial_log_std": 0.0}}
    (run / "config.json").write_text(json.dumps(cfg))
    rows = [{"step": i, "wall_s": 5.0 * i, "env_steps": 1000 * i * seeds,
             **{f"episode_return/seed{k}": 2.0 * i for k in range(seeds)}}
            for i in range(81)]  # fmt: skip
    (run / "metrics.jsonl").write_text("".join(json.dumps(r) + "\n" for r in rows))
    (job / "gpu.txt").write_text(f"{card}, 143771 MiB, 580.178.04\n")
    return job


def test_read_arm_reads_a_landed_arm_against_the_recipe_on_its_card(tmp_path: Path) -> None:
    """experiments/read_arm.sh: the recipe's seeds of the card named in the arm's gpu.txt
    (H200: heading_abs05 and its root key 1), joined, against the arm's: the cells at the bar,
    the ordering, the curves and the seeds beside their training curves; the arm's further
    root keys join its seeds, checkpoints paired only where every key has them; root keys of
    two cards, a card it has no recipe for, or a missing recipe job, are refused before
    anything is written."""
    jobs = tmp_path / "jobs"
    _landed_job(jobs, "ref_metarl_heading_abs05", "NVIDIA H200", [2.5, 2.5])
    _landed_job(jobs, "ref_metarl_heading_abs05_seed1", "NVIDIA H200", [2.5, 3.0])
    arm = _landed_job(jobs, "ref_metarl_wide_0", "NVIDIA H200", [2.5, 2.0])
    env = {**os.environ, "JOBS": str(jobs),
           "PATH": f"{Path(sys.executable).parent}:{os.environ['PATH']}"}  # fmt: skip

    def read(job: Path, out: Path, more: list[Path] = (), **extra: str
             ) -> subprocess.CompletedProcess[str]:  # fmt: skip
        return subprocess.run(["bash", str(REPO / "experiments" / "read_arm.sh"), str(job),
                               str(out), *map(str, more)], env={**env, **extra},
                              capture_output=True, text=True, timeout=300, check=False)  # fmt: skip

    done = read(arm, tmp_path / "out")
    assert done.returncode == 0, done.stderr
    assert "read wide_0 against the recipe's h200 seeds" in done.stdout
    assert "| wide_0 | 9/18 | 9 0 |" in done.stdout  # seed 1 short (2.0 m) everywhere
    assert "| recipe | 27/36 | 9 9 9 0 |" in done.stdout  # root key 1's seed 1 over (3.0 m)
    out = tmp_path / "out"
    assert {p.name for p in out.iterdir()} >= {"versus_recipe.md", "ordering.md", "curves.md",
                                               "seeds_vs_training.md", "seed_curves.md",
                                               "seed_curves.png"}  # fmt: skip
    assert "| run_ref_metarl_wide_0 | 1 | 55 |" in (out / "seed_curves.md").read_text()
    assert "| recipe | 4 |" in (out / "ordering.md").read_text()
    # returns 2 per iteration: the mean of the last 10 first exceeds 100 at iteration 55; the
    # last 20 iterations (61-80) average 141; 81 logged iterations are too few for the rise
    # over 200
    seeds = (out / "seeds_vs_training.md").read_text()
    assert "| ref_metarl_wide_0 | 1 | 55 | 141.0 | — | — | 0/9 |" in seeds  # α: not logged
    assert not list(out.glob("it*_versus_newest.md"))  # no checkpoint swept: no paired table
    # a checkpoint of the arm swept as well (sweep_exports.py --step 40): the same seeds paired
    (arm / "eval_it40").mkdir()
    with np.load(arm / "eval" / "episodes.npz") as ep:
        older = {k.replace("wide_0/", "wide_0@40/", 1): np.asarray(ep[k]) for k in ep.files}
    for k in [k for k in older if k.endswith("/x_distance")]:
        older[k] = older[k] - 0.1
    np.savez(arm / "eval_it40" / "episodes.npz", **older)
    done = read(arm, tmp_path / "out_ck")
    assert done.returncode == 0, done.stderr
    paired = (tmp_path / "out_ck" / "it40_versus_newest.md").read_text()
    assert "## wide_0 − it40 (paired)" in paired
    assert "| none | **+0.10 ± 0.00** |" in paired  # the newest walks 0.1 m farther, every seed
    # the same arm from root key 1: its seeds join root key 0's as one arm, "wide"
    arm1 = _landed_job(jobs, "ref_metarl_wide_1", "NVIDIA H200", [2.5, 2.5])
    done = read(arm, tmp_path / "out_keys", more=[arm1])
    assert done.returncode == 0, done.stderr
    assert "read wide against the recipe's h200 seeds" in done.stdout
    assert "| wide | 27/36 | 9 0 9 9 |" in done.stdout
    assert "no eval_it40; iteration 40 not paired" in done.stderr  # root key 1 not swept at 40
    assert not list((tmp_path / "out_keys").glob("it*_versus_newest.md"))
    assert "| ref_metarl_wide_1 | 1 | 55 |" in (tmp_path / "out_keys" / "seeds_vs_training.md"
                                                ).read_text()  # fmt: skip
    (arm1 / "eval_it40").mkdir()
    with np.load(arm1 / "eval" / "episodes.npz") as ep:
        np.savez(
            arm1 / "eval_it40" / "episodes.npz",
            **{k.replace("wide_1/", "wide_1@40/", 1): np.asarray(ep[k]) for k in ep.files},
        )
    done = read(arm, tmp_path / "out_keys_ck", more=[arm1])
    assert done.returncode == 0, done.stderr
    paired = (tmp_path / "out_keys_ck" / "it40_versus_newest.md").read_text()
    assert "## wide − it40 (paired)" in paired
    # root key 0's seeds 0.1 m farther at the newest, root key 1's equal: t(3) over 4 pairs
    assert "| none | +0.05 ± 0.09 |" in paired
    (arm1 / "gpu.txt").write_text("NVIDIA H100 80GB HBM3, 81559 MiB, 580.178.04\n")
    done = read(arm, tmp_path / "out_mixed", more=[arm1])
    assert done.returncode == 2 and "one arm's root keys must share a card" in done.stderr
    assert not (tmp_path / "out_mixed").exists()
    (arm / "gpu.txt").write_text("NVIDIA A100\n")
    done = read(arm, tmp_path / "out2")
    assert done.returncode == 2 and "set BASE=h100 or h200" in done.stderr
    done = read(arm, tmp_path / "out3", BASE="h100")  # no H100 recipe jobs in JOBS
    assert done.returncode == 2 and "the recipe's job is missing" in done.stderr
    assert not (tmp_path / "out2").exists() and not (tmp_path / "out3").exists()


def test_reproduce_ab_steps_follow_the_sweep_and_export_options(tmp_path: Path) -> None:
    """reproduce.sh ab NAME hands gpu_job.sh the arm's steps: by default train (400 s cap,
    730 iterations), export, sweep; EXPORT_AT=STEP adds the checkpoints every STEP iterations
    and their export, SWEEP=cpu drops the GPU sweep, TRAIN_CAP_S the cap; a bad SWEEP runs
    nothing."""
    root = tmp_path / "repo"
    (root / "experiments").mkdir(parents=True)
    shutil.copy(Path(__file__).parents[1] / "experiments" / "reproduce.sh", root / "experiments")
    (root / "experiments" / "gpu_job.sh").write_text(  # records what it was asked to run
        'printf "%s\\n" "TRAIN_FLAGS=$TRAIN_FLAGS" "EXPORT_SEEDS=$EXPORT_SEEDS" "$@" '
        '> "$(dirname "$0")/../called.txt"\n'
    )

    def run(**env: str) -> tuple[int, list[str], str]:
        (root / "called.txt").unlink(missing_ok=True)
        done = subprocess.run(["bash", str(root / "experiments" / "reproduce.sh"), "ab", "x"],
                              env={**os.environ, **env}, capture_output=True, text=True,
                              timeout=60, check=False)  # fmt: skip
        called = root / "called.txt"
        lines = called.read_text().splitlines() if called.exists() else []
        return done.returncode, lines, done.stderr

    rc, lines, _ = run()
    assert rc == 0
    assert lines[0].split() == ["TRAIN_FLAGS=--num-envs", "2048", "--replay-capacity", "100000",
                                "--iterations", "730"]  # fmt: skip
    assert lines[1:] == ["EXPORT_SEEDS=5", "train:ref_metarl:400:ref_metarl_x",
                         "export:ref_metarl_x", "eval:ref_metarl_x"]  # fmt: skip
    rc, lines, _ = run(ITERATIONS="1100", EXPORT_AT="730", SWEEP="cpu", TRAIN_CAP_S="520",
                       TRAIN_FLAGS="--seed 1")  # fmt: skip
    assert rc == 0
    assert lines[0].split()[-6:] == ["--iterations", "1100", "--checkpoint-every", "730",
                                     "--seed", "1"]  # fmt: skip
    assert lines[2:] == ["train:ref_metarl:520:ref_metarl_x", "export:ref_metarl_x",
                         "export:ref_metarl_x@730"]  # fmt: skip
    rc, lines, err = run(SWEEP="gpus")
    assert rc == 2 and lines == [] and "SWEEP=gpus: expected gpu or cpu" in err
