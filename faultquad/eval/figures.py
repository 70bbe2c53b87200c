"""Figures of the paper: reward curves (Fig. 3), top-view base trajectories (Fig. 2), rendered
snapshots (Fig. 4), an optional video, and ours: the inferred latents of every lock (PCA).
PNG output, matplotlib Agg.

Headless rendering (:func:`render_frames`, :func:`render_snapshots`, :func:`render_video`) on
the off-screen OpenGL backend that :func:`gl_backend` picks: docs/architecture.md ("Figures and
rendering").
"""

from __future__ import annotations

import functools
import os
import subprocess
import sys
import warnings
from collections.abc import Iterator, Mapping, Sequence
from contextlib import contextmanager
from pathlib import Path
from typing import Any

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402
import numpy as np  # noqa: E402

GL_BACKENDS: tuple[str, ...] = ("egl", "osmesa")
GL_INSTALL_HINT = (
    "EGL: `apt-get install -y libegl1 libegl-mesa0 libgl1-mesa-dri`; "
    "OSMesa: `apt-get install -y libosmesa6` (then MUJOCO_GL=osmesa)"
)

_PROBE = """
import mujoco
m = mujoco.MjModel.from_xml_string(
    '<mujoco><worldbody><geom type="sphere" size=".1"/></worldbody></mujoco>')
d = mujoco.MjData(m)
mujoco.mj_forward(m, d)
r = mujoco.Renderer(m, 16, 16)
r.update_scene(d)
px = r.render()
r.close()
assert px.shape == (16, 16, 3)
"""


def _savefig(fig: Any, path: str | os.PathLike[str]) -> Path:
    p = Path(path)
    p.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(p, dpi=150, bbox_inches="tight")
    plt.close(fig)
    return p


def _common_grid(
    seeds: Sequence[tuple[Any, Any]],
) -> tuple[np.ndarray, np.ndarray]:
    """Put every seed's curve on one step grid: ``(steps (K,), returns (S, K))``.

    Identical step grids are used as they are; otherwise the curves are linearly interpolated
    onto the first seed's steps within the range all seeds cover.
    """
    curves = [(np.asarray(s, float).ravel(), np.asarray(r, float).ravel()) for s, r in seeds]
    for s, r in curves:
        if s.shape != r.shape or s.size == 0:
            raise ValueError(f"steps and returns must be non-empty and alike: {s.shape}, {r.shape}")
    steps0 = curves[0][0]
    if all(s.shape == steps0.shape and np.array_equal(s, steps0) for s, _ in curves):
        return steps0, np.stack([r for _, r in curves])
    lo = max(s.min() for s, _ in curves)
    hi = min(s.max() for s, _ in curves)
    grid = steps0[(steps0 >= lo) & (steps0 <= hi)]
    if grid.size == 0:
        grid = np.array([lo]) if lo <= hi else steps0[:1]
    ys = []
    for s, r in curves:
        order = np.argsort(s)
        ys.append(np.interp(grid, s[order], r[order]))
    return grid, np.stack(ys)


def plot_reward_curves(
    runs: Mapping[str, Sequence[tuple[Any, Any]]],
    path: str | os.PathLike[str],
    band: str = "minmax",
    xlabel: str = "environment steps per seed",
    ylabel: str = "average return",
    title: str | None = None,
) -> Path:
    """Fig. 3: one mean line per method over its seeds, with a band (``"minmax"`` or ``"std"``).

    ``runs``: ``{method: [(steps (K,), returns (K,)) per seed]}``.
    """
    if band not in ("minmax", "std"):
        raise ValueError(f"band must be 'minmax' or 'std', got {band!r}")
    fig, ax = plt.subplots(figsize=(6.4, 4.0))
    for method, seeds in runs.items():
        if len(seeds) == 0:
            continue
        steps, ys = _common_grid(seeds)
        mean = ys.mean(axis=0)
        if band == "minmax":
            lo, hi = ys.min(axis=0), ys.max(axis=0)
        else:
            sd = ys.std(axis=0)
            lo, hi = mean - sd, mean + sd
        (line,) = ax.plot(steps, mean, label=f"{method} (n={len(seeds)})")
        ax.fill_between(steps, lo, hi, color=line.get_color(), alpha=0.2, linewidth=0)
    ax.set_xlabel(xlabel)
    ax.set_ylabel(ylabel)
    ax.set_title(title or f"Reward curves (mean, {'min–max' if band == 'minmax' else '±1 std'})")
    ax.grid(alpha=0.3)
    if runs:
        ax.legend(fontsize=8)
    return _savefig(fig, path)


def _relative_paths(method: str, lock: str, xy: Any) -> np.ndarray:
    """``(N, T, 2)`` base paths (a ``(T, 2)`` one as N = 1), each relative to its own start."""
    xy = np.asarray(xy, float)
    if xy.ndim == 2:
        xy = xy[None]
    if xy.ndim != 3 or xy.shape[-1] != 2:
        raise ValueError(f"{method}/{lock}: expected (N, T, 2) xy, got {xy.shape}")
    return xy - xy[:, :1, :]


def plot_trajectories(
    trajs: Mapping[str, Mapping[str, Any]],
    path: str | os.PathLike[str],
    locks: Sequence[str] | None = None,
    v_d: float = 0.5,
    duration: float = 5.0,
    ncols: int = 4,
    layout: str = "locks",
) -> Path:
    """Fig. 2: top-view base trajectories.

    ``trajs``: ``{method: {lock: (N, T, 2) xy}}`` m. Each episode is drawn relative to its own
    start (faint), the method's mean over episodes as a solid line; the ideal straight walk
    from (0, 0) to (v_d * duration, 0) is dashed. ``layout="locks"``: one panel per lock
    (``ncols`` a row), one colour per method; ``"grid"``: one row per method and one column per
    lock, so that many methods stay apart. Every panel has the same limits, at 1:1 scale.
    """
    if layout not in ("locks", "grid"):
        raise ValueError(f"layout must be 'locks' or 'grid', got {layout!r}")
    if locks is None:
        seen: dict[str, None] = {}
        for by_lock in trajs.values():
            for lock in by_lock:
                seen[lock] = None
        locks = list(seen)
    rel = {
        (m, lock): _relative_paths(m, lock, xy)
        for m, by_lock in trajs.items()
        for lock, xy in by_lock.items()
        if lock in locks
    }
    methods = list(trajs)
    if layout == "grid":
        nrows, ncols = max(len(methods), 1), max(len(locks), 1)
        fig, axes = plt.subplots(
            nrows,
            ncols,
            figsize=(2.3 * ncols, 1.25 * nrows + 0.4),
            squeeze=False,
            sharex=True,
            sharey=True,
        )
        panels = [
            (axes[i, k], [m], lock) for i, m in enumerate(methods) for k, lock in enumerate(locks)
        ]
    else:
        n = max(len(locks), 1)
        ncols = max(1, min(ncols, n))
        nrows = -(-n // ncols)
        fig, axes = plt.subplots(nrows, ncols, figsize=(3.6 * ncols, 2.0 * nrows), squeeze=False)
        panels = [(ax, methods, lock) for ax, lock in zip(axes.flat, locks, strict=False)]
        for ax in list(axes.flat)[len(locks) :]:
            ax.set_visible(False)
    cycle = plt.rcParams["axes.prop_cycle"].by_key()["color"]
    color = {m: cycle[i % len(cycle)] for i, m in enumerate(methods)}
    ideal = v_d * duration
    x_lo, x_hi, y_half = -0.1, ideal + 0.1, 0.5
    for paths in rel.values():
        x_lo = min(x_lo, float(paths[..., 0].min()) - 0.1)
        x_hi = max(x_hi, float(paths[..., 0].max()) + 0.1)
        y_half = max(y_half, float(np.abs(paths[..., 1]).max()) + 0.1)
    for k, (ax, shown, lock) in enumerate(panels):
        ax.plot([0.0, ideal], [0.0, 0.0], "k--", lw=1.0, label="ideal" if k == 0 else None)
        for method in shown:
            if (method, lock) not in rel:
                continue
            c = color[method]
            for ep in rel[method, lock]:
                ax.plot(ep[:, 0], ep[:, 1], color=c, lw=0.6, alpha=0.3)
            mean = rel[method, lock].mean(axis=0)
            first = layout == "locks" and k == 0
            ax.plot(mean[:, 0], mean[:, 1], color=c, lw=1.8, label=method if first else None)
        if layout == "locks" or ax in axes[0]:
            ax.set_title(lock, fontsize=10)
        ax.grid(alpha=0.3)
        ax.set_xlim(x_lo, x_hi)
        ax.set_ylim(-y_half, y_half)
        ax.set_aspect("equal", adjustable="box")
    for ax in axes[-1]:
        ax.set_xlabel("x (m)")
    for i, ax in enumerate(axes[:, 0]):
        ax.set_ylabel(
            f"{methods[i]}\ny (m)" if layout == "grid" else "y (m)",
            fontsize=9 if layout == "grid" else None,
        )
    fig.tight_layout()
    fig.legend(
        loc="lower center",
        bbox_to_anchor=(0.5, 1.0),
        ncol=len(trajs) + 1 if layout == "locks" else 1,
        fontsize=8,
        frameon=False,
    )  # above the panels; savefig's tight bbox keeps it
    return _savefig(fig, path)


def latent_pca(z: np.ndarray, fit_rows: np.ndarray | None = None) -> tuple[np.ndarray, np.ndarray]:
    """2-D PCA of latents ``z (N, L)``, fitted on ``z[fit_rows]`` (all rows by default): returns
    the projected points ``(N, 2)`` and the explained-variance fractions of the two axes."""
    z = np.asarray(z, float)
    fit = z if fit_rows is None else z[fit_rows]
    mean = fit.mean(axis=0)
    _, sv, vt = np.linalg.svd(fit - mean, full_matrices=False)
    var = sv**2
    frac = var[:2] / max(float(var.sum()), 1e-12)
    axes = vt[:2]
    if axes.shape[0] < 2:  # latent size 1: a zero second axis
        axes = np.vstack([axes, np.zeros_like(axes)])
        frac = np.append(frac, 0.0)
    return (z - mean) @ axes.T, frac


def latent_means(
    by_lock: Mapping[str, Any], train_locks: Sequence[str]
) -> tuple[dict[str, np.ndarray], float]:
    """({lock: mean z over its episodes}, the mean pairwise distance between the training
    locks' means: the latent unit of one trained seed) of ``{lock: (episodes, L) z}``."""
    means = {
        k: np.asarray(v, float).reshape(-1, np.shape(v)[-1]).mean(0) for k, v in by_lock.items()
    }
    train = [k for k in train_locks if k in means]
    if len(train) < 2:
        raise ValueError(f"latent_separation needs >= 2 training locks, got {train}")
    pair = [
        np.linalg.norm(means[a] - means[b]) for i, a in enumerate(train) for b in train[i + 1 :]
    ]
    return means, max(float(np.mean(pair)), 1e-12)


def latent_separation(
    by_lock: Mapping[str, Any], train_locks: Sequence[str]
) -> dict[str, dict[str, float]]:
    """How far each lock's mean z lies from the training locks' means, for one trained seed.

    ``by_lock``: ``{lock: (episodes, L) z}``. Per lock: ``nearest`` (distance of its mean to the
    nearest training lock's mean other than itself) and ``spread`` (RMS distance of its
    episodes to its own mean), both in units of the mean pairwise distance between the
    training locks' means (scale-free: each trained seed has its own latent space)."""
    means, unit = latent_means(by_lock, train_locks)
    train = [k for k in train_locks if k in means]
    out = {}
    for lock, v in by_lock.items():
        z = np.asarray(v, float).reshape(-1, np.shape(v)[-1])
        others = [means[t] for t in train if t != lock]
        nearest = min(float(np.linalg.norm(means[lock] - m)) for m in others)
        spread = float(np.sqrt(np.mean(np.sum((z - means[lock]) ** 2, axis=-1))))
        out[lock] = {"nearest": nearest / unit, "spread": spread / unit}
    return out


def plot_latents(
    latents: Mapping[str, Mapping[str, Any]],
    path: str | os.PathLike[str],
    train_locks: Sequence[str],
    max_seeds: int = 5,
) -> Path:
    """The inferred posterior z of every lock: one row per method, one panel per trained seed
    (each seed has its own latent space), PCA to 2-D fitted on that seed's training-lock z, one
    point per episode; training locks in blues, the others in reds (``none`` in black).

    ``latents``: ``{method: {lock: (seeds, episodes, L) z}}``."""
    methods = list(latents)
    seeds = {m: min(max(np.shape(v)[0] for v in latents[m].values()), max_seeds) for m in methods}
    ncols = max([*seeds.values(), 1])
    fig, axes = plt.subplots(len(methods), ncols, figsize=(3.6 * ncols, 3.4 * len(methods)),
                             squeeze=False)  # fmt: skip
    blues, reds = plt.get_cmap("Blues"), plt.get_cmap("Reds")
    for row, method in enumerate(methods):
        locks = list(latents[method])
        n_train = sum(k in train_locks for k in locks)
        n_test = len(locks) - n_train - ("none" in locks)
        for col, ax in enumerate(axes[row]):
            if col >= seeds[method]:
                ax.set_visible(False)
                continue
            by_lock = {k: np.asarray(latents[method][k], float)[col] for k in locks}
            by_lock = {k: v.reshape(-1, v.shape[-1]) for k, v in by_lock.items()}
            pts_all = np.concatenate([by_lock[k] for k in locks])
            is_train = np.concatenate([np.full(len(by_lock[k]), k in train_locks) for k in locks])
            xy, frac = latent_pca(pts_all, is_train if is_train.any() else None)
            start = i_train = i_test = 0
            for lock in locks:
                n = len(by_lock[lock])
                pts = xy[start : start + n]
                start += n
                if lock == "none":
                    color, marker = "black", "x"
                elif lock in train_locks:
                    color, marker = blues(0.45 + 0.5 * i_train / max(n_train - 1, 1)), "o"
                    i_train += 1
                else:
                    color, marker = reds(0.45 + 0.5 * i_test / max(n_test - 1, 1)), "^"
                    i_test += 1
                ax.scatter(pts[:, 0], pts[:, 1], s=9, color=color, marker=marker, alpha=0.7,
                           label=lock)  # fmt: skip
            ax.set_title(f"{method}, seed {col}", fontsize=9)
            ax.set_xlabel(f"PC 1 ({frac[0]:.0%} of training-lock var.)", fontsize=8)
            ax.set_ylabel(f"PC 2 ({frac[1]:.0%})", fontsize=8)
            ax.grid(alpha=0.3)
            if col == 0:
                ax.legend(fontsize=6, markerscale=1.3, loc="best")
    fig.tight_layout()
    return _savefig(fig, path)


# ---------------------------------------------------------------------------------------------
# Rendering


@functools.cache
def _probe_backend(backend: str) -> str | None:
    """Render a tiny scene in a subprocess with ``MUJOCO_GL=backend``; None if it works, else
    the error's last line."""
    env = dict(os.environ, MUJOCO_GL=backend, PYOPENGL_PLATFORM=backend)
    try:
        proc = subprocess.run(
            [sys.executable, "-c", _PROBE], env=env, capture_output=True, text=True, timeout=120
        )
    except (OSError, subprocess.TimeoutExpired) as e:
        return f"{type(e).__name__}: {e}"
    if proc.returncode == 0:
        return None
    lines = [ln for ln in proc.stderr.strip().splitlines() if ln.strip()]
    return lines[-1] if lines else f"exit code {proc.returncode}"


def gl_backend() -> str:
    """The off-screen OpenGL backend to render with (``"egl"`` or ``"osmesa"``, or the one in
    ``MUJOCO_GL``); sets ``MUJOCO_GL`` to it. Raises RuntimeError naming the backends tried
    and the packages that provide them when none works.
    """
    committed = os.environ.get("PYOPENGL_PLATFORM", "").lower()
    if "OpenGL" in sys.modules and committed:
        # PyOpenGL already loaded a platform in this process: only that one can work here.
        candidates: tuple[str, ...] = (committed,)
    else:
        requested = os.environ.get("MUJOCO_GL", "").lower().strip()
        candidates = (requested,) if requested else GL_BACKENDS
    errors = []
    for backend in candidates:
        err = _probe_backend(backend)
        if err is None:
            os.environ["MUJOCO_GL"] = backend
            return backend
        errors.append(f"{backend}: {err}")
    raise RuntimeError(
        "no headless OpenGL backend works for MuJoCo rendering; tried "
        + "; ".join(errors)
        + f". Install one: {GL_INSTALL_HINT}."
    )


def _context_class(backend: str) -> Any:
    if backend == "egl":
        from mujoco.egl import GLContext
    elif backend == "osmesa":
        from mujoco.osmesa import GLContext
    elif backend == "glfw":
        from mujoco.glfw import GLContext
    else:
        raise RuntimeError(f"unsupported MUJOCO_GL backend {backend!r}")
    return GLContext


@contextmanager
def _renderer(mj_model: Any, height: int, width: int) -> Iterator[Any]:
    """A ``mujoco.Renderer`` on the chosen backend, closed on exit.

    ``import mujoco`` fixes its GL context class from ``MUJOCO_GL`` at import time, which has
    usually happened before this module chose a backend; the class is swapped in for the
    construction of the renderer.
    """
    import mujoco
    from mujoco.rendering.classic import gl_context

    backend = gl_backend()
    cls = _context_class(backend)
    saved = getattr(gl_context, "GLContext", None)
    gl_context.GLContext = cls
    try:
        renderer = mujoco.Renderer(mj_model, height=height, width=width)
    finally:
        gl_context.GLContext = saved
    try:
        yield renderer
    finally:
        renderer.close()


def _camera(
    mujoco: Any, lookat: np.ndarray, distance: float, azimuth: float, elevation: float
) -> Any:
    cam = mujoco.MjvCamera()
    cam.type = mujoco.mjtCamera.mjCAMERA_FREE
    cam.lookat[:] = lookat
    cam.distance = distance
    cam.azimuth = azimuth
    cam.elevation = elevation
    return cam


def render_frames(
    mj_model: Any,
    qpos_sequence: Any,
    width: int = 320,
    height: int = 240,
    distance: float = 1.5,
    azimuth: float = 135.0,
    elevation: float = -20.0,
    track: bool = True,
) -> np.ndarray:
    """Render each qpos ``(T, nq)`` to an RGB frame: ``(T, height, width, 3)`` uint8.

    Free camera at ``distance`` m, ``azimuth``/``elevation`` deg; with ``track`` it looks at
    the base position ``qpos[0:3]`` of each frame (a floating base), else at the first one.
    """
    import mujoco

    qpos = np.asarray(qpos_sequence, dtype=np.float64)
    if qpos.ndim != 2 or qpos.shape[1] != mj_model.nq:
        raise ValueError(f"qpos_sequence must be (T, nq={mj_model.nq}), got {qpos.shape}")
    data = mujoco.MjData(mj_model)
    frames = np.empty((len(qpos), height, width, 3), np.uint8)
    with _renderer(mj_model, height, width) as renderer:
        for t, q in enumerate(qpos):
            data.qpos[:] = q
            mujoco.mj_forward(mj_model, data)
            look = q[:3] if track or t == 0 else qpos[0, :3]
            cam = _camera(mujoco, np.asarray(look), distance, azimuth, elevation)
            renderer.update_scene(data, camera=cam)
            frames[t] = renderer.render()
    return frames


def render_snapshots(
    mj_model: Any,
    qpos_sequence: Any,
    path: str | os.PathLike[str],
    n: int = 6,
    width: int = 320,
    height: int = 240,
    distance: float = 1.5,
    azimuth: float = 135.0,
    elevation: float = -20.0,
    track: bool = True,
    gap: int = 4,
) -> Path:
    """Fig. 4: ``n`` frames evenly spaced over ``qpos_sequence`` (T, nq), side by side in one PNG.

    Camera as in :func:`render_frames`. Raises RuntimeError when no headless GL backend works
    (the message says which were tried and what to install).
    """
    qpos = np.asarray(qpos_sequence, dtype=np.float64)
    if qpos.ndim != 2 or len(qpos) == 0:
        raise ValueError(f"qpos_sequence must be a non-empty (T, nq) array, got {qpos.shape}")
    idx = np.unique(np.linspace(0, len(qpos) - 1, max(1, n)).round().astype(int))
    frames = render_frames(mj_model, qpos[idx], width, height, distance, azimuth, elevation, track)
    k = len(frames)
    strip = np.full((height, k * width + (k - 1) * gap, 3), 255, np.uint8)
    for i, f in enumerate(frames):
        x0 = i * (width + gap)
        strip[:, x0 : x0 + width] = f
    p = Path(path)
    p.parent.mkdir(parents=True, exist_ok=True)
    plt.imsave(p, strip)
    return p


def render_video(
    mj_model: Any,
    qpos_sequence: Any,
    path: str | os.PathLike[str],
    fps: float = 50.0,
    **camera: Any,
) -> Path | None:
    """Render ``qpos_sequence`` (T, nq) to a video (mp4 needs ``imageio`` + ``imageio-ffmpeg``).

    Returns the path, or None with a warning when imageio (or its ffmpeg plugin) is missing.
    """
    try:
        import imageio.v2 as imageio
    except ImportError:
        warnings.warn(
            "render_video skipped: imageio is not installed (pip install imageio imageio-ffmpeg)",
            stacklevel=2,
        )
        return None
    frames = render_frames(mj_model, qpos_sequence, **camera)
    p = Path(path)
    p.parent.mkdir(parents=True, exist_ok=True)
    try:
        imageio.mimwrite(p, list(frames), fps=fps)
    except Exception as e:  # noqa: BLE001 - imageio raises various errors without ffmpeg
        warnings.warn(
            f"render_video skipped: imageio could not write {p.name} ({e}); "
            "pip install imageio-ffmpeg for mp4",
            stacklevel=2,
        )
        return None
    return p
