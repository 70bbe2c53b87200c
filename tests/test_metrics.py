"""Table III metrics on hand-built trajectories, aggregation, and the result tables."""

from __future__ import annotations

import csv
import json
import math
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from faultquad.eval import metrics

REPO = Path(__file__).resolve().parents[1]
T = 51


def straight(length: float = 2.5, y: float = 0.0) -> np.ndarray:
    """Straight walk along +x: (T, 2)."""
    x = np.linspace(0.0, length, T)
    return np.stack([x, np.full(T, y)], -1)


def line(angle: float, length: float = 1.0) -> np.ndarray:
    s = np.linspace(0.0, length, T)
    return np.stack([s * np.cos(angle), s * np.sin(angle)], -1)


def test_straight_line() -> None:
    xy = straight(2.5) + np.array([0.3, -0.2])  # offset start: only displacement counts
    assert metrics.x_distance(xy) == pytest.approx(2.5)
    assert metrics.heading_cosine(xy) == pytest.approx(1.0)
    assert metrics.mean_abs_yaw(np.zeros(T)) == pytest.approx(0.0)
    assert metrics.distance_ratio(xy) == pytest.approx(1.0)  # 2.5 m / (0.5 m/s * 5 s)
    assert metrics.distance_ratio(xy, v_d=0.25, duration=4.0) == pytest.approx(2.5)


def test_ninety_degree_turn() -> None:
    # 1 m along +x, then a 90° left turn and 1 m along +y: start->end is (1, 1).
    leg1 = np.stack([np.linspace(0, 1, 26), np.zeros(26)], -1)
    leg2 = np.stack([np.ones(25), np.linspace(0, 1, 26)[1:]], -1)
    xy = np.concatenate([leg1, leg2])
    assert metrics.heading_cosine(xy) == pytest.approx(1 / math.sqrt(2))
    assert metrics.x_distance(xy) == pytest.approx(1.0)
    # Walking sideways (+y) only: cos 0; backwards: cos -1 and negative distance.
    assert metrics.heading_cosine(line(math.pi / 2)) == pytest.approx(0.0, abs=1e-12)
    assert metrics.heading_cosine(line(math.pi)) == pytest.approx(-1.0)
    assert metrics.x_distance(line(math.pi, 2.0)) == pytest.approx(-2.0)


def test_diagonal_and_batch() -> None:
    angles = np.array([0.0, math.pi / 6, math.pi / 4, -math.pi / 3])
    xy = np.stack([line(a, 2.0) for a in angles])  # (4, T, 2)
    np.testing.assert_allclose(metrics.heading_cosine(xy), np.cos(angles), atol=1e-12)
    np.testing.assert_allclose(metrics.x_distance(xy), 2.0 * np.cos(angles), atol=1e-12)
    assert metrics.x_distance(xy.reshape(2, 2, T, 2)).shape == (2, 2)


def test_zero_displacement_cosine_is_zero() -> None:
    xy = np.zeros((T, 2))
    assert metrics.heading_cosine(xy) == 0.0
    # A closed loop also has no net direction.
    loop = np.stack([np.sin(np.linspace(0, 2 * np.pi, T)), np.zeros(T)], -1)
    assert metrics.heading_cosine(loop) == pytest.approx(0.0)


def test_yaw_is_absolute_and_wrapped() -> None:
    yaw = np.array([0.1, -0.1, 0.3, -0.3])
    assert metrics.mean_abs_yaw(yaw) == pytest.approx(0.2)
    # Relative to the commanded heading 0, not to yaw_0: a constant offset counts.
    assert metrics.mean_abs_yaw(np.full(T, 0.25)) == pytest.approx(0.25)
    # Wrapping: 2*pi - 0.1 is 0.1 off the heading; +-3.1 are both 3.1 off.
    assert metrics.mean_abs_yaw(np.array([2 * np.pi - 0.1])) == pytest.approx(0.1)
    assert metrics.mean_abs_yaw(np.array([3.1, -3.1])) == pytest.approx(3.1)
    assert metrics.mean_abs_yaw(np.full(3, 0.5), target_yaw=0.5) == pytest.approx(0.0)


def test_fall_rate() -> None:
    flags = np.zeros((4, T), bool)
    flags[2, 30:] = True  # one of four episodes fell
    np.testing.assert_array_equal(metrics.fell(flags), [0, 0, 1, 0])
    assert metrics.fall_rate(flags) == pytest.approx(0.25)
    np.testing.assert_array_equal(metrics.fall_rate(flags, axis=()), [0, 0, 1, 0])
    assert metrics.fall_rate(flags.reshape(2, 2, T), axis=-1).tolist() == [0.0, 0.5]


def test_episode_metrics_jit_matches_numpy() -> None:
    rng = np.random.default_rng(0)
    xy = np.cumsum(rng.normal(0.05, 0.01, (3, 4, T, 2)), axis=-2).astype(np.float32)
    yaw = rng.normal(0, 0.2, (3, 4, T)).astype(np.float32)
    fallen = rng.random((3, 4, T)) > 0.99
    ref = metrics.episode_metrics(xy, yaw, fallen)
    got = jax.jit(metrics.episode_metrics)(jnp.asarray(xy), jnp.asarray(yaw), jnp.asarray(fallen))
    assert set(ref) == set(metrics.CRITERIA)
    for k in ref:
        assert isinstance(got[k], jax.Array)
        assert isinstance(ref[k], np.ndarray)
        assert got[k].shape == (3, 4)
        np.testing.assert_allclose(np.asarray(got[k]), ref[k], rtol=1e-5, atol=1e-6)
    # Zero displacement is handled without NaNs inside jit too (also under grad).
    assert float(jax.jit(metrics.heading_cosine)(jnp.zeros((T, 2)))) == 0.0
    g = jax.grad(lambda p: metrics.heading_cosine(p))(jnp.zeros((T, 2)))
    assert bool(jnp.all(jnp.isfinite(g)))


def test_summarize_per_seed_then_over_seeds() -> None:
    rng = np.random.default_rng(1)
    vals = rng.normal(2.0, 0.3, (3, 5))  # 3 seeds x 5 episodes
    per_seed = vals.mean(axis=1)
    s = metrics.summarize({"FL_hip": {"x_distance": vals}})["FL_hip"]["x_distance"]
    assert s.n_seeds == 3
    assert s.mean == pytest.approx(per_seed.mean())
    assert s.std == pytest.approx(np.std(per_seed))
    assert s.std != pytest.approx(np.std(vals))  # not pooled over episodes
    s1 = metrics.summarize_values(vals, ddof=1)
    assert s1.std == pytest.approx(np.std(per_seed, ddof=1))
    assert metrics.summarize_values(np.array([1.0, 3.0])) == (2.0, 1.0, 2)
    with pytest.raises(ValueError, match="shape"):
        metrics.summarize_values(np.zeros((2, 2, 2)))


def _results() -> dict:
    return {
        "Ref+MetaRL": {
            "FL_hip": {
                "x_distance": (2.2, 0.1, 3),
                "cos_theta": (0.99, 0.01, 3),
                "yaw": (0.05, 0.01, 3),
            },
            "HR_knee": {
                "x_distance": (2.0, 0.2, 3),
                "cos_theta": (0.98, 0.02, 3),
                "yaw": (0.07, 0.02, 3),
            },
        },
        "NoRef+SAC": {
            "FL_hip": {
                "x_distance": (0.5, 0.3, 2),
                "cos_theta": (0.7, 0.1, 2),
                "yaw": (0.4, 0.1, 2),
            },
        },
    }


def test_table3_markdown_layout() -> None:
    md = metrics.table3_markdown(_results())
    lines = md.strip().splitlines()
    assert lines[0] == "| Criterion | Method | FL_hip | HR_knee |"
    assert len(lines) == 2 + 3 * 2  # header, rule, 3 criteria x 2 methods
    for name in ("Ref+MetaRL", "NoRef+SAC", "FL_hip", "HR_knee", "x-distance", "cos θ", "yaw"):
        assert name in md
    assert "2.2000 ± 0.1000" in md
    assert "—" in md  # NoRef+SAC has no HR_knee
    md2 = metrics.table3_markdown(_results(), locks=["HR_knee"], criteria=["yaw"], decimals=2)
    assert md2.strip().splitlines()[0] == "| Criterion | Method | HR_knee |"
    assert "0.07 ± 0.02" in md2 and "FL_hip" not in md2


def test_write_results(tmp_path: Path) -> None:
    paths = metrics.write_results(_results(), tmp_path / "out")
    assert "| Ref+MetaRL |" in paths["table"].read_text()
    with paths["csv"].open() as f:
        rows = list(csv.DictReader(f))
    assert len(rows) == 3 * 2 + 3
    assert rows[0].keys() == {"method", "lock", "criterion", "mean", "std", "n_seeds"}
    row = next(r for r in rows if r["method"] == "NoRef+SAC" and r["criterion"] == "yaw")
    assert float(row["mean"]) == 0.4 and float(row["std"]) == 0.1 and row["n_seeds"] == "2"
    data = json.loads(paths["json"].read_text())
    assert data["Ref+MetaRL"]["HR_knee"]["x_distance"] == {"mean": 2.0, "std": 0.2, "n_seeds": 3}
    # NaN std (e.g. one seed with ddof=1) becomes null in JSON and a bare mean in markdown.
    one = {"M": {"FL_hip": {"yaw": metrics.summarize_values(np.array([0.1]), ddof=1)}}}
    paths = metrics.write_results(one, tmp_path / "one")
    assert json.loads(paths["json"].read_text())["M"]["FL_hip"]["yaw"]["std"] is None
    assert "| 0.1000 |" in paths["table"].read_text()


PAPER_SNIPPET = """criterion,method,FL_hip,HR_knee
x_distance_mean,GrBAL,0.4571,0.7847
x_distance_std,GrBAL,0.0744,0.0514
yaw_mean,GrBAL,0.6360,0.2986
yaw_std,GrBAL,0.1084,0.1707
"""


def test_load_paper_table3_snippet(tmp_path: Path) -> None:
    p = tmp_path / "t.csv"
    p.write_text(PAPER_SNIPPET)
    t = metrics.load_paper_table3(p)
    assert t == {
        "GrBAL": {
            "FL_hip": {"x_distance": (0.4571, 0.0744), "yaw": (0.6360, 0.1084)},
            "HR_knee": {"x_distance": (0.7847, 0.0514), "yaw": (0.2986, 0.1707)},
        }
    }
    bad = tmp_path / "bad.csv"
    bad.write_text("method,criterion,FL_hip\n")
    with pytest.raises(ValueError, match="criterion,method"):
        metrics.load_paper_table3(bad)


def _paper_csv() -> Path | None:
    for p in (
        REPO / "data" / "paper_table3.csv",
        REPO / "docs" / "paper_table3.csv",
        REPO.parent / "shared" / "paper_table3.csv",
    ):
        if p.is_file():
            return p
    return None


@pytest.mark.skipif(_paper_csv() is None, reason="paper_table3.csv not found (shared/ absent)")
def test_load_paper_table3_real() -> None:
    t = metrics.load_paper_table3(_paper_csv())
    assert set(t) == {"GrBAL", "ReBAL", "Ref+MetaRL"}
    assert list(t["GrBAL"]) == list(metrics.PAPER_LOCKS)
    assert t["Ref+MetaRL"]["FL_hip"]["x_distance"] == (2.1608, 0.0954)
    assert t["GrBAL"]["HR_hip"]["cos_theta"] == (0.3480, 0.2709)
    assert t["ReBAL"]["HR_knee"]["yaw"] == (0.2316, 0.1421)
    merged = metrics.merge_results(_results(), t)
    md = metrics.table3_markdown(merged)
    assert "Ref+MetaRL (paper)" in md and "2.1608 ± 0.0954" in md
    assert md.strip().splitlines()[0].count("|") == 2 + 8 + 1


def test_confidence_interval95_against_the_t_quantile() -> None:
    """Half-width = t_{0.975, n-1} s / sqrt(n): 2.776 for 5 seeds (df 4), 12.706 for 2; the
    t table's tail (df > 30) is the normal's 1.96; per-episode input is averaged per seed."""
    v = np.array([1.0, 2.0, 3.0, 4.0, 5.0])
    mean, half = metrics.confidence_interval95(v)
    assert mean == 3.0 and half == pytest.approx(2.776 * np.std(v, ddof=1) / np.sqrt(5))
    assert metrics.confidence_interval95([0.0, 2.0])[1] == pytest.approx(12.706)
    big = np.arange(100.0)
    assert metrics.confidence_interval95(big)[1] == pytest.approx(1.96 * big.std(ddof=1) / 10)
    per_ep = np.stack([v, v + 2.0], axis=1)  # seed means v + 1
    assert metrics.confidence_interval95(per_ep) == pytest.approx((4.0, half))
    assert math.isnan(metrics.confidence_interval95([1.0])[1])
    with pytest.raises(ValueError, match="expected"):
        metrics.confidence_interval95(np.zeros((2, 2, 2)))


def test_difference_interval95_is_welchs_interval() -> None:
    """Against scipy's Student t at the Welch-Satterthwaite df rounded down; equal sizes and
    variances give the pooled interval's df 2n − 2; one seed has no interval; bad shapes are
    refused."""
    stats = pytest.importorskip("scipy.stats")
    a = np.array([2.1, 2.4, 2.2, 2.6, 2.3])
    b = np.array([1.0, 1.9, 1.2])
    diff, half = metrics.difference_interval95(a, b)
    qa, qb = a.var(ddof=1) / 5, b.var(ddof=1) / 3
    df = (qa + qb) ** 2 / (qa**2 / 4 + qb**2 / 2)
    assert diff == pytest.approx(a.mean() - b.mean())
    assert half == pytest.approx(stats.t.ppf(0.975, math.floor(df)) * math.sqrt(qa + qb), rel=1e-3)
    c = np.array([1.0, 2.0, 3.0])
    _, half_equal = metrics.difference_interval95(c, c + 5.0)  # df = 4, s² = 1 each
    assert half_equal == pytest.approx(2.776 * math.sqrt(2.0 / 3.0))
    d, e = np.array([0.02, 0.04, 0.06]), np.array([0.10, 0.12, 0.14])  # df 3.999... in floats
    _, half_rounded = metrics.difference_interval95(d, e)
    assert half_rounded == pytest.approx(2.776 * math.sqrt(2.0 * 0.0004 / 3.0))
    per_ep = np.stack([a, a], axis=1)
    assert metrics.difference_interval95(per_ep, b) == pytest.approx((diff, half))
    assert math.isnan(metrics.difference_interval95([1.0], b)[1])
    assert metrics.difference_interval95([1.0, 1.0], [0.0, 0.0]) == (1.0, 0.0)
    with pytest.raises(ValueError, match="expected"):
        metrics.difference_interval95(np.zeros((2, 2, 2)), b)
