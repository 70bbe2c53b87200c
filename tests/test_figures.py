"""Figures: PNGs are written and valid; headless rendering where a GL backend exists."""

from __future__ import annotations

import sys
from pathlib import Path

import matplotlib.image as mpimg
import mujoco
import numpy as np
import pytest

from faultquad.envs import robot
from faultquad.eval import figures
from faultquad.eval.agents import EvaluationError

PNG_MAGIC = b"\x89PNG\r\n\x1a\n"


def _assert_png(path: Path, min_bytes: int = 2000) -> np.ndarray:
    data = path.read_bytes()
    assert data[:8] == PNG_MAGIC, f"{path} is not a PNG"
    assert len(data) > min_bytes
    img = mpimg.imread(path)
    assert img[..., :3].std() > 0.01, "blank image"
    return img


def test_reward_curves(tmp_path: Path) -> None:
    rng = np.random.default_rng(0)
    steps = np.arange(0, 100_000, 5_000)
    runs = {
        "Ref+MetaRL": [(steps, np.log1p(steps) + rng.normal(0, 0.3, steps.size)) for _ in range(3)],
        # Seeds logged on different step grids (interpolated onto a common one).
        "NoRef+SAC": [
            (steps, 0.5 * np.log1p(steps)),
            (steps[::2] + 1000, 0.4 * np.log1p(steps[::2])),
        ],
    }
    for band in ("minmax", "std"):
        out = figures.plot_reward_curves(runs, tmp_path / f"sub/curves_{band}.png", band=band)
        _assert_png(out)
    with pytest.raises(ValueError, match="band"):
        figures.plot_reward_curves(runs, tmp_path / "x.png", band="iqr")


def test_reward_curves_of_vmapped_seeds_use_each_seeds_steps(tmp_path: Path) -> None:
    import json

    from faultquad.eval import report

    recs = [
        {
            "step": i,
            "env_steps": 3 * 100 * i,
            **{f"episode_return/seed{k}": i + k for k in range(3)},
        }
        for i in (1, 2)
    ]
    (tmp_path / "metrics.jsonl").write_text("".join(json.dumps(r) + "\n" for r in recs))
    curves = report.reward_curves(tmp_path)
    assert len(curves) == 3
    for k, (x, y) in enumerate(curves):
        np.testing.assert_array_equal(x, [100.0, 200.0])  # the total over 3 seeds / 3
        np.testing.assert_array_equal(y, [1 + k, 2 + k])
    (tmp_path / "metrics.jsonl").write_text(
        json.dumps({"step": 1, "env_steps": 50, "episode_return": 2.0})
    )
    ((x, y),) = report.reward_curves(tmp_path)
    assert x.tolist() == [50.0] and y.tolist() == [2.0]
    with pytest.raises(EvaluationError, match="no wall_s"):
        report.reward_curves(tmp_path, "wall_s")
    (tmp_path / "metrics.jsonl").write_text(
        "".join(json.dumps({**r, "wall_s": 40.0 + r["step"]}) + "\n" for r in recs)
    )
    for x, _ in report.reward_curves(tmp_path, "wall_s"):  # shared by the seeds, not divided
        np.testing.assert_array_equal(x, [41.0, 42.0])
    with pytest.raises(ValueError, match="x must be"):
        report.reward_curves(tmp_path, "iterations")


def test_common_grid() -> None:
    s, ys = figures._common_grid([([0, 1, 2, 3], [0, 1, 2, 3]), ([1, 3], [10, 30])])
    np.testing.assert_array_equal(s, [1, 2, 3])
    np.testing.assert_allclose(ys, [[1, 2, 3], [10, 20, 30]])


def test_trajectories(tmp_path: Path) -> None:
    t = np.linspace(0, 1, 60)
    straight = np.stack([2.3 * t, 0.02 * np.sin(8 * t)], -1)
    curved = np.stack([0.8 * t, 0.5 * t**2], -1)
    trajs = {
        "Ref+MetaRL": {
            lock: np.stack([straight + 0.01 * k for k in range(3)])
            for lock in ("FL_hip", "FR_knee", "HL_hip")
        },
        "GrBAL": {"FL_hip": curved[None], "HL_hip": curved},  # (T, 2) accepted as N = 1
    }
    img = _assert_png(figures.plot_trajectories(trajs, tmp_path / "traj.png"))
    assert img.shape[1] > img.shape[0]  # panels side by side
    grid = _assert_png(figures.plot_trajectories(trajs, tmp_path / "grid.png", layout="grid"))
    assert grid.shape[0] > img.shape[0]  # two rows (one per method) against one
    with pytest.raises(ValueError, match="layout must be"):
        figures.plot_trajectories(trajs, tmp_path / "bad.png", layout="rows")
    with pytest.raises(ValueError, match=r"\(N, T, 2\)"):
        figures.plot_trajectories({"M": {"FL_hip": np.zeros((2, 5, 3))}}, tmp_path / "bad.png")


def test_gl_backend_error_names_packages(monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.setattr(figures, "_probe_backend", lambda b: f"{b} broken")
    monkeypatch.delenv("MUJOCO_GL", raising=False)
    monkeypatch.delenv("PYOPENGL_PLATFORM", raising=False)
    monkeypatch.delitem(sys.modules, "OpenGL", raising=False)
    with pytest.raises(RuntimeError) as e:
        figures.gl_backend()
    msg = str(e.value)
    assert "egl: egl broken" in msg and "osmesa: osmesa broken" in msg
    assert "libegl1" in msg and "libosmesa6" in msg


def _backend_or_skip() -> str:
    try:
        return figures.gl_backend()
    except RuntimeError as e:
        pytest.skip(f"no headless GL backend: {e}")


def test_render_snapshots(tmp_path: Path) -> None:
    _backend_or_skip()
    model = robot.load_model()
    data = mujoco.MjData(model)
    if model.nkey:
        mujoco.mj_resetDataKeyframe(model, data, 0)
    qpos = np.tile(data.qpos, (10, 1))
    qpos[:, 0] = np.linspace(0.0, 0.5, 10)
    w, h, n, gap = 96, 72, 3, 4
    out = figures.render_snapshots(
        model, qpos, tmp_path / "snap.png", n=n, width=w, height=h, gap=gap
    )
    img = _assert_png(out, min_bytes=500)
    assert img.shape[:2] == (h, n * w + (n - 1) * gap)
    with pytest.raises(ValueError, match="nq"):
        figures.render_frames(model, np.zeros((2, model.nq + 1)))


def test_render_video_without_imageio(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.setitem(sys.modules, "imageio", None)  # makes `import imageio...` fail
    monkeypatch.setitem(sys.modules, "imageio.v2", None)
    model = robot.load_model()
    with pytest.warns(UserWarning, match="imageio is not installed"):
        out = figures.render_video(model, np.zeros((2, model.nq)), tmp_path / "v.mp4")
    assert out is None and not (tmp_path / "v.mp4").exists()


def test_latent_pca_recovers_a_planar_cloud_and_plots(tmp_path: Path) -> None:
    """Points on a 2-D plane inside 5-D: the 2-D PCA keeps all their variance and preserves
    pairwise distances; the figure is written with one panel per method."""
    rng = np.random.default_rng(0)
    basis = np.linalg.qr(rng.normal(size=(5, 2)))[0].T  # (2, 5) orthonormal rows
    coef = rng.normal(size=(40, 2)) * [3.0, 1.0]
    z = coef @ basis + 0.5
    xy, frac = figures.latent_pca(z)
    assert frac.sum() == pytest.approx(1.0) and frac[0] > frac[1]
    d = lambda a: np.linalg.norm(a[:, None] - a[None], axis=-1)  # noqa: E731
    np.testing.assert_allclose(d(xy), d(z), atol=1e-9)
    # fitted on a subset: the other rows are projected with the subset's axes and mean
    xy_sub, _ = figures.latent_pca(z, np.arange(40) < 20)
    np.testing.assert_allclose(d(xy_sub), d(z), atol=1e-9)
    lat = {"a": {"FL_hip": z[:20].reshape(2, 10, 5), "HR_hip": z[20:].reshape(2, 10, 5),
                 "none": z[:4].reshape(2, 2, 5)},
           "b": {"FL_hip": z[:10].reshape(1, 10, 5)}}  # fmt: skip
    out = figures.plot_latents(lat, tmp_path / "z.png", train_locks=("FL_hip",))
    img = mpimg.imread(out)
    assert 0.7 < img.shape[1] / img.shape[0] < 1.5  # 2 methods x 2 seeds


def test_latent_separation_in_units_of_the_training_spread() -> None:
    """Training locks' means at (0, 0) and (2, 0): unit 2; a lock centred at (0, 3) is 1.5
    units from the nearest, and its episodes at (+-1, 3) spread by 0.5 units."""
    a = np.array([[-0.1, 0.0], [0.1, 0.0]])
    by_lock = {"A": a, "B": a + [2.0, 0.0], "T": np.array([[-1.0, 3.0], [1.0, 3.0]])}
    sep = figures.latent_separation(by_lock, train_locks=("A", "B"))
    assert sep["T"]["nearest"] == pytest.approx(1.5)
    assert sep["T"]["spread"] == pytest.approx(0.5)
    assert sep["A"]["nearest"] == pytest.approx(1.0)  # to B, not to itself
    with pytest.raises(ValueError, match="2 training locks"):
        figures.latent_separation(by_lock, train_locks=("A",))
