"""Training runs that one process writes, Ctrl-C and a full disk ending in one line, resume
bookkeeping, quiet CLIs.

The training tests run the real CLI, run directory, lock, metrics and checkpoints around a stub
trainer (tests/stub_trainer.py: a trivial jitted iteration), so they take seconds instead of
the MJX compile; tests/test_train.py checks the same paths with the real trainer.
"""

from __future__ import annotations

import errno
import json
import os
import re
import signal
import socket
import subprocess
import sys
from pathlib import Path

import jax
import orbax.checkpoint as ocp
import pytest
import stub_trainer
from tiny_configs import tiny_train_config

from faultquad import evaluate, play
from faultquad import train as train_cli
from faultquad.agents.mb import train as train_mb
from faultquad.agents.pearl import train
from faultquad.export import export
from faultquad.training.checkpoints import CheckpointStore, latest_valid_checkpoint
from faultquad.training.config import config_to_dict
from faultquad.training.rundir import RunDir, RunLock

STUB = Path(__file__).with_name("stub_trainer.py")


def _config_file(tmp_path: Path, **overrides) -> Path:
    cfg = tiny_train_config(tmp_path / "runs", name="r", **overrides)
    path = tmp_path / "config.json"
    path.write_text(json.dumps(config_to_dict(cfg)))
    return path


def _records(run: Path) -> list[dict]:
    return [json.loads(line) for line in (run / "metrics.jsonl").read_text().splitlines()]


@pytest.fixture
def stub(monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.setattr(train.Trainer, "build", staticmethod(stub_trainer.StubTrainer))


def test_second_writer_refused_ctrl_c_checkpoints_resume_continues(
    tmp_path: Path, capsys: pytest.CaptureFixture[str], stub: None
) -> None:
    cfg = _config_file(tmp_path, iterations=1000, checkpoint_every=1000)
    run = tmp_path / "runs" / "r"
    proc = subprocess.Popen(
        [sys.executable, str(STUB), "--config", str(cfg)],
        stdout=subprocess.PIPE,
        stderr=subprocess.PIPE,
        text=True,
    )
    try:
        first = []
        for line in proc.stdout:  # the run directory comes first, before the compile
            first.append(line.rstrip("\n"))
            if line.startswith("step 2/"):
                break
        assert first[0] == f"run directory: {run}", first
        assert first[1] == "compiling the training iteration ...", first
        assert re.fullmatch(r"compiled the training iteration in \d+\.\d s", first[2]), first
        # A second writer (here: --resume of the running run) is refused, naming the first.
        config_before = (run / "config.json").read_bytes()
        assert train_cli.main(["--resume", str(run)]) == 2
        err = capsys.readouterr().err
        assert f"in use by process {proc.pid} on host {socket.gethostname()}" in err, err
        assert (run / "config.json").read_bytes() == config_before
        # Ctrl-C: a checkpoint, one line, exit 130.
        proc.send_signal(signal.SIGINT)
        _, err = proc.communicate(timeout=60)
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.wait()
    assert proc.returncode == 130, err
    assert "Traceback" not in err, err
    m = re.fullmatch(
        r"interrupted: checkpoint at step (\d+) written in '(.+)'; continue with --resume (.+)",
        err.strip().splitlines()[-1],
    )
    assert m and m.group(2) == str(run), err
    step = int(m.group(1))
    assert step >= 2 and latest_valid_checkpoint(run / "checkpoints") == step
    assert [r["step"] for r in _records(run)] == list(range(1, step + 1))
    assert (run / ".lock").read_text() == ""  # released

    # --resume with fewer iterations than done: refused, nothing rewritten.
    config_before = (run / "config.json").read_bytes()
    assert train_cli.main(["--resume", str(run), "--iterations", str(step - 1)]) == 2
    assert f"less than the {step} iterations" in capsys.readouterr().err
    assert (run / "config.json").read_bytes() == config_before
    # --resume says from where, keeps the wall clock.
    assert train_cli.main(["--resume", str(run), "--iterations", str(step + 2)]) == 0
    out = capsys.readouterr().out
    assert f"resumed from step {step} (of {step + 2})" in out, out
    recs = _records(run)
    assert [r["step"] for r in recs] == list(range(1, step + 3))
    store = CheckpointStore(run / "checkpoints", create=False)
    target = jax.eval_shape(stub_trainer.StubTrainer(train.load_run(run)[0]).init)
    stored_wall = store.restore(step, target)[1]["wall_s"]
    assert stored_wall == pytest.approx(recs[step - 1]["wall_s"])
    assert stored_wall <= recs[step]["wall_s"] < stored_wall + 30


def test_full_disk_at_a_checkpoint_is_one_line_and_cleans_up(
    tmp_path: Path, capfd: pytest.CaptureFixture[str], monkeypatch: pytest.MonkeyPatch, stub: None
) -> None:
    real = ocp.JsonCheckpointHandler._save_fn

    async def full_disk(self, x, directory):  # the "extra" item of step 2 hits a full disk
        if x.get("iteration") == 2:
            raise OSError(errno.ENOSPC, os.strerror(errno.ENOSPC), str(directory / "metadata"))
        return await real(self, x, directory)

    monkeypatch.setattr(ocp.JsonCheckpointHandler, "_save_fn", full_disk)
    cfg = _config_file(tmp_path, iterations=3, checkpoint_every=1)
    run = tmp_path / "runs" / "r"
    assert train_cli.main(["--config", str(cfg), "--quiet"]) == 1
    _, err = capfd.readouterr()
    assert len(err.strip().splitlines()) == 1, err
    assert err.startswith(f"error: could not write checkpoint step 2 in '{run / 'checkpoints'}'")
    assert "No space left on device" in err and "kept the checkpoint(s) at step 1" in err
    ckpts = run / "checkpoints"
    assert sorted(p.name for p in ckpts.iterdir()) == ["1"]  # no *.orbax-checkpoint-tmp*
    assert "Traceback" in (run / "train.log").read_text()  # the full trace is kept there
    assert (run / ".lock").read_text() == ""


def test_checks_run_before_anything_is_written(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    root = tmp_path / "runs"
    argv = ["--run-root", str(root), "--name", "x", "--num-envs", "4"]
    assert train_cli.main([*argv, "--env.ctrl-dt", "0.003"]) == 2
    assert "ctrl_dt=0.003 s must be a positive multiple of the physics dt" in (
        capsys.readouterr().err
    )
    assert not root.exists()
    (tmp_path / "afile").write_text("")
    assert train_cli.main(["--run-root", str(tmp_path / "afile" / "runs")]) == 2
    assert "run_root" in capsys.readouterr().err
    if os.geteuid() != 0:  # root writes anywhere
        ro = tmp_path / "ro"
        ro.mkdir(mode=0o555)
        assert train_cli.main(["--run-root", str(ro)]) == 2
        assert "is not writable" in capsys.readouterr().err
        assert not any(ro.iterdir())
    with pytest.raises(SystemExit) as exc:
        train_cli.main(["--preset", "noref_sac", "--method", "ref_metarl", *argv])
    assert exc.value.code == 2
    err = capsys.readouterr().err
    assert "--preset noref_sac trains the noref_sac method but --method ref_metarl" in err
    assert not root.exists()


def test_mb_trainer_checks_before_writing_and_locks(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    root = tmp_path / "runs"
    argv = ["--method", "grbal", "--run-root", str(root), "--env.ctrl-dt", "0.003"]
    assert train_cli.main(argv) == 2
    assert "multiple of the physics dt" in capsys.readouterr().err
    assert not root.exists()
    rd = RunDir(root, "g")
    rd.write_config(train_mb.MBTrainConfig(run_root=str(root), name="g"))
    with RunLock(rd.path):
        assert train_cli.main(["--resume", str(rd.path)]) == 2
        assert f"in use by process {os.getpid()}" in capsys.readouterr().err


@pytest.mark.parametrize(
    ("main", "argv"),
    [
        (train_cli.main, ["--num-envs"]),
        (train_cli.main, ["--method", "grbal", "--num-envs", "x"]),
        (evaluate.main, ["reference"]),
        (export.main, []),
        (play.main, ["--seconds", "x"]),
    ],
    ids=["train", "train_mb", "evaluate", "export", "play"],
)
def test_usage_errors_are_one_line_and_a_pointer_to_help(
    main, argv, capsys: pytest.CaptureFixture[str]
) -> None:
    with pytest.raises(SystemExit) as exc:
        main(argv)
    assert exc.value.code == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 2 and ": error: " in err[0], err
    assert err[1].startswith("Run '") and err[1].endswith(" --help' for the options."), err


@pytest.mark.parametrize(
    ("kind", "text", "want"),
    [
        ("floats", "-4,0,2.5", [-4.0, 0.0, 2.5]),
        ("floats", "3", [3.0]),
        ("ints", "64,256", [64, 256]),
        ("floats", "1,x", None),
        ("floats", "1,nan", None),
        ("floats", "1,,2", None),
        ("floats", "", None),
        ("ints", "1.5", None),
    ],
)
def test_comma_lists_parse_or_name_the_option(kind, text, want, capsys) -> None:
    """The experiments' comma-separated options: a list of the kind, or argparse's one-line
    error naming the option and what it expected."""
    from faultquad.common.cli import ArgumentParser, comma_floats, comma_ints

    parser = ArgumentParser(prog="probe")
    parser.add_argument("--values", type={"floats": comma_floats, "ints": comma_ints}[kind])
    if want is not None:
        assert parser.parse_args([f"--values={text}"]).values == want
        return
    with pytest.raises(SystemExit):
        parser.parse_args([f"--values={text}"])
    what = "finite numbers" if kind == "floats" else "integers"
    err = capsys.readouterr().err
    assert f"argument --values: {text!r}: expected comma-separated {what}" in err


def test_warp_import_messages_are_dropped_and_nothing_else() -> None:
    code = (
        "import warnings, faultquad.envs.env, mujoco.mjx.warp as w\n"
        "print('warp installed:', w.WARP_INSTALLED)\n"
        "warnings.warn('other warnings still show')\n"
    )
    r = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=120)
    assert r.returncode == 0, r.stderr
    assert "Failed to import" not in r.stdout + r.stderr
    assert "warp installed: False" in r.stdout
    assert "UserWarning: other warnings still show" in r.stderr
