"""The comparison report: paper table protocol, IQM with rliable's bootstrap intervals, probability of
improvement, performance profiles, learning curves."""

from __future__ import annotations

import csv
import sys
from pathlib import Path

import numpy as np
import pytest
import yaml

from sb3_rpmat.analysis import report, report_stats

ROOT = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(ROOT))
import evaluate  # noqa: E402


def write_run(root: Path, algo: str, env: str, k: int, results: np.ndarray, timesteps=None, config: bool = True,
              successes: np.ndarray | None = None):
    """A run folder as train.py leaves it: evaluations.npz (+ config.yml)."""
    run = root / algo / f"{env}_{k}"
    run.mkdir(parents=True)
    timesteps = np.arange(1, len(results) + 1) * 1000 if timesteps is None else np.asarray(timesteps)
    extra = {} if successes is None else {"successes": successes}
    np.savez(run / "evaluations.npz", timesteps=timesteps, results=results,
             ep_lengths=np.full(results.shape, 10), **extra)
    if config:
        (run / "config.yml").write_text(yaml.safe_dump({"algo": algo, "env": env, "seed": k, "hyperparams": {}}))
    return run


@pytest.fixture
def logs(tmp_path):
    """Two algorithms x 5 seeds on one env (10 evaluations of 4 episodes), 3 seeds of one on another."""
    rng = np.random.default_rng(0)
    data = {}
    for algo, offset in (("rpmat", 1.0), ("mat", 0.0)):
        for k in range(1, 6):
            results = offset + rng.normal(size=(10, 4)) + np.linspace(0, 2, 10)[:, None]
            write_run(tmp_path / "logs", algo, "ant8x1", k, results)
            data.setdefault(("ant8x1", algo), []).append(results)
    for k in range(1, 4):
        results = rng.uniform(size=(7, 3))
        write_run(tmp_path / "logs", "mappo", "order_game", k, results)
        data.setdefault(("order_game", "mappo"), []).append(results)
    return tmp_path / "logs", data


def test_table_is_mean_of_last_five_evaluations_then_mean_std_over_seeds(logs):
    root, data = logs
    rows = {(r.env, r.algo): r for r in report.summarize(report.find_runs([root]))}
    assert set(rows) == set(data)
    for key, runs in data.items():
        finals = [np.mean([np.mean(evaluation) for evaluation in results[-5:]]) for results in runs]
        row = rows[key]
        assert row.n_runs == len(runs)
        assert row.mean == pytest.approx(np.mean(finals), abs=1e-12)
        assert row.std == pytest.approx(np.sqrt(np.mean((np.array(finals) - np.mean(finals)) ** 2)), abs=1e-12)
        assert sorted(row.scores) == pytest.approx(sorted(finals))
    assert rows[("ant8x1", "rpmat")].steps == (10_000, 10_000)
    assert all(row.iqm is not None for row in rows.values())  # from 3 runs
    assert report.summarize(report.find_runs([root / "mappo"]), min_runs_iqm=4)[0].iqm is None
    pooled = np.concatenate([[np.mean(e) for e in results[-5:]] for results in data[("order_game", "mappo")]])
    assert rows[("order_game", "mappo")].iqm == pytest.approx(report.iqm(pooled))  # 15 scores: 3 trimmed at each end
    table = report.markdown_table(list(rows.values()))
    row = rows[("ant8x1", "mat")]
    assert f"| ant8x1 | mat | 5 | 10,000 | {row.mean:.3f} ± {row.std:.3f} | {row.iqm:.3f} [" in table


def test_iqm_and_bootstrap():
    assert report.iqm(np.array([100.0, 1, 2, 3, 4, 5, 6, -50])) == pytest.approx(3.5)  # drops 2 at each end
    assert report.iqm(np.array([1.0, 2, 3])) == pytest.approx(2.0)  # int(0.75) = 0 dropped
    scipy_stats = pytest.importorskip("scipy.stats")
    x = np.random.default_rng(1).normal(size=(13,))
    assert report.iqm(x) == pytest.approx(scipy_stats.trim_mean(x, 0.25))
    runs = [x[:4], x[4:8], x[8:12]]
    estimate, (low, high) = report.pooled_iqm_ci(runs, seed=3)
    assert estimate == pytest.approx(report.iqm(x[:12])) and low <= estimate <= high
    assert report.pooled_iqm_ci(runs, seed=3) == (estimate, (low, high))  # seeded
    assert report.pooled_iqm_ci(runs + [x[12:]], seed=3)[0] == pytest.approx(report.iqm(x))  # unequal lengths
    wide = report.pooled_iqm_ci([x[:1], x[1:2], x[2:3], x[3:4]], seed=0)[1]
    narrow = report.pooled_iqm_ci([x[:1], x[1:2], x[2:3], x[3:4]] * 20, seed=0)[1]
    assert narrow[1] - narrow[0] < wide[1] - wide[0]


def test_iqm_interval_resamples_whole_runs():
    """Identical runs leave nothing to resample: a zero-width interval, however spread each run is.

    A bootstrap over the pooled evaluations would give a wide one; different runs give one too.
    """
    spread = np.array([0.0, 10.0, 20.0, 30.0, 40.0])
    estimate, (low, high) = report.pooled_iqm_ci([spread] * 3)
    assert low == high == estimate == pytest.approx(20.0)
    _, (low, high) = report.pooled_iqm_ci([spread, spread + 50, spread + 100])
    assert high - low > 50


def test_short_runs_are_flagged_and_unequal_grids_are_aligned(tmp_path):
    write_run(tmp_path, "pmat", "spread", 1, np.ones((3, 2)), config=False)
    write_run(tmp_path, "pmat", "spread", 2, np.array([[0.0], [2.0], [4.0], [6.0]]), timesteps=[0, 2000, 4000, 6000])
    runs = report.find_runs([tmp_path / "pmat"])
    assert {(r.algo, r.env) for r in runs} == {("pmat", "spread")}  # names from the folders
    (row,) = report.summarize(runs)
    assert row.short and row.mean == pytest.approx((1.0 + 3.0) / 2)
    assert "†" in report.markdown_table([row])
    grid, values = report.align(runs)
    np.testing.assert_array_equal(grid, [1000, 2000, 3000])
    np.testing.assert_allclose(values[1], [1.0, 2.0, 3.0])  # interpolated onto the shorter run's steps


def test_build_report_through_evaluate(logs, tmp_path, capsys):
    root, _ = logs
    out = tmp_path / "out"
    result = evaluate.main(["--report", str(root / "rpmat"), str(root / "mat"), str(root / "mappo"),
                            "--out", str(out)])
    for name in ("report.md", "learning_curves.png", "performance_profiles.png", "final_scores.csv"):
        assert (out / name).is_file()
    for name in ("learning_curves.png", "performance_profiles.png"):
        assert (out / name).read_bytes()[:4] == b"\x89PNG"
        assert f"]({name})" in result["markdown"]
    assert len((out / "final_scores.csv").read_text().splitlines()) == 1 + 13
    assert "| order_game | mappo | 3 |" in result["markdown"]
    (better,) = result["improvements"]  # rpmat against mat on ant8x1; the order game has no rpmat runs
    assert (better.env, better.algo, better.other, better.n_runs) == ("ant8x1", "rpmat", "mat", (5, 5))
    assert f"| ant8x1 | rpmat | mat | 5 vs 5 | {better.probability:.2f} [" in result["markdown"]
    assert "Comparison report" in capsys.readouterr().out


def test_success_metric_uses_saved_successes(tmp_path):
    wins = [np.array([[0, 1], [1, 1], [0, 0], [1, 0], [1, 1], [1, 1]], dtype=bool),
            np.array([[1, 1], [1, 1], [1, 1], [0, 0], [0, 1], [1, 1]], dtype=bool)]
    for k, won in enumerate(wins, 1):
        write_run(tmp_path, "rpmat", "smax_3m", k, np.zeros((6, 2)), successes=won)
    (row,) = report.summarize(report.find_runs([tmp_path], metric="success"))
    finals = [w[-5:].mean() for w in wins]  # mean of the last 5 win rates = mean over their episodes
    assert row.mean == pytest.approx(np.mean(finals)) and row.std == pytest.approx(np.std(finals))
    assert "final success rate" in report.markdown_table([row], metric="success")
    write_run(tmp_path, "mat", "smax_3m", 1, np.zeros((6, 2)))
    with pytest.raises(FileNotFoundError, match="no successes"):
        report.find_runs([tmp_path / "mat"], metric="success")


def test_sampled_metric_reads_the_sampled_successes(tmp_path):
    greedy = np.zeros((6, 2), dtype=bool)
    sampled = np.array([[0, 0], [0, 1], [1, 1], [0, 1], [1, 0], [1, 1]], dtype=bool)
    write_run(tmp_path, "mat", "grf_3v1", 1, np.zeros((6, 2)), successes=greedy)
    npz = tmp_path / "mat" / "grf_3v1_1" / "evaluations.npz"
    with np.load(npz) as data:
        arrays = dict(data)
    np.savez(npz, **arrays, sampled_successes=sampled)
    (run,) = report.find_runs([tmp_path], metric="sampled")
    assert run.final() == pytest.approx(sampled[-5:].mean()) and report.find_runs([tmp_path], "success")[0].final() == 0
    assert run.steps_to(report.REACH) == run.timesteps[2]
    assert "final success rate with sampled actions" in report.markdown_table(report.summarize([run]), metric="sampled")
    np.savez(npz, **arrays)
    with pytest.raises(FileNotFoundError, match="without eval_sampled"):
        report.find_runs([tmp_path], metric="sampled")


def test_a_grf_report_times_the_score_rate_to_half_and_adds_the_sampled_section(tmp_path):
    # score rates per evaluation (4 episodes), greedy 0.25 0.5 0.5 0.75 1.0 -> first >= 0.5 at the 2nd
    greedy = np.array([[1, 0, 0, 0], [1, 1, 0, 0], [1, 1, 0, 0], [1, 1, 1, 0], [1, 1, 1, 1]], dtype=bool)
    for k, algo in enumerate(("rpmat", "mat")):
        run = write_run(tmp_path, algo, "grf_3v1", 1, np.zeros((5, 4)), timesteps=[10, 20, 30, 40, 50],
                        successes=greedy if algo == "rpmat" else ~greedy)
        with np.load(run / "evaluations.npz") as data:
            arrays = dict(data)
        np.savez(run / "evaluations.npz", **arrays, sampled_successes=np.roll(arrays["successes"], k, axis=0))
    result = report.build_report([tmp_path], tmp_path / "out", metric="success", published=False, min_runs_iqm=1)
    text = result["markdown"]
    assert "steps to 0.5 (runs reaching)" in text and "steps to 0.8" not in text
    greedy_table, sampled_table = text.split("## With sampled actions")
    assert "| grf_3v1 | rpmat | 1 | 50 | 0.600 ± 0.000 |" in greedy_table and "| 20 (1/1) |" in greedy_table
    assert "final success rate with sampled actions" in sampled_table
    assert "| grf_3v1 | mat | 1 | 50 | 0.400 ± 0.000 |" in sampled_table  # rolled: the same rows, rate unchanged
    assert "| grf_3v1 | mat | 1 | 50 | 0.400 ± 0.000 |" in greedy_table
    assert result["sampled_curves"].is_file()
    rows = (tmp_path / "out" / "final_scores.csv").read_text().splitlines()
    assert rows[0].endswith("steps_to_0.5,final_sampled_last5") and len(rows) == 3
    # a run without sampled evaluations: no sampled section, and its earlier figure is removed
    write_run(tmp_path, "mappo", "grf_3v1", 1, np.zeros((5, 4)), timesteps=[10, 20, 30, 40, 50], successes=greedy)
    result = report.build_report([tmp_path], tmp_path / "out", metric="success", published=False, min_runs_iqm=1)
    assert "With sampled actions" not in result["markdown"] and result["sampled_curves"] is None
    assert not (tmp_path / "out" / "learning_curves_sampled.png").exists()
    # SMAX keeps 0.8; a report over both names the level per env
    write_run(tmp_path, "rpmat", "smax_3m", 1, np.zeros((5, 4)), timesteps=[10, 20, 30, 40, 50], successes=greedy)
    text = report.build_report([tmp_path], tmp_path / "out2", metric="success", published=False)["markdown"]
    assert "steps to level (runs reaching)" in text and "Level = 0.5 on grf_3v1, 0.8 on smax_3m." in text
    assert report.reach_level("smax_3m") == report.REACH == 0.8


def test_steps_to_reach_are_the_first_evaluation_at_the_level(tmp_path):
    # win rates per evaluation (4 episodes): 0.25, 0.75, 1.0, 0.5, 1.0 -> first >= 0.8 at the 3rd
    won = np.array([[1, 0, 0, 0], [1, 1, 1, 0], [1, 1, 1, 1], [1, 1, 0, 0], [1, 1, 1, 1]], dtype=bool)
    write_run(tmp_path, "rpmat", "smax_3m", 1, np.zeros((5, 4)), timesteps=[10, 20, 30, 40, 50], successes=won)
    write_run(tmp_path, "rpmat", "smax_3m", 2, np.zeros((5, 4)), timesteps=[10, 20, 30, 40, 50],
              successes=np.zeros((5, 4), dtype=bool))
    runs = sorted(report.find_runs([tmp_path], metric="success"), key=lambda r: r.seed)
    assert [r.steps_to(report.REACH) for r in runs] == [30, None]
    (row,) = report.summarize(runs)
    assert row.reach == [30, None] and report.reach_text(row.reach) == "30 (1/2)"
    assert row.budgets == [50, 50] and report.capped_reach(row.reach, row.budgets) == (40.0, True)
    assert "| 30 (1/2) | ≥ 40 |" in report.markdown_table([row], metric="success")  # the run that never won: 50
    assert report.capped_reach_text([30, 10], [50, 50]) == "20"  # every run got there: the plain mean
    assert report.capped_reach_text([None, 612_000], [1_000_000, 999_680]) == "≥ 806k"
    with pytest.raises(ValueError, match="one budget per run"):
        report.capped_reach([30, None], [50])
    assert "steps to" not in report.markdown_table([row], metric="return")
    result = report.build_report([tmp_path], tmp_path / "out", metric="success", published=False)
    rows = list(csv.DictReader(open(result["scores"])))
    assert sorted(r["steps_to_0.8"] for r in rows) == ["", "30"]


def test_diagnostics_table_averages_each_runs_last_logged_rollouts(tmp_path):
    for k, (first, roles) in enumerate(((0.5, 2.0), (0.9, 4.0)), 1):
        run = write_run(tmp_path, "rpmat", "order_game", k, np.zeros((6, 2)))
        rows = ["time/total_timesteps,order/first_prob,roles/active"]
        rows += [f"{100 * j},{0.0 if j < 3 else first},{roles}" for j in range(8)]  # last 5 rows at `first`
        (run / "liveness.csv").write_text("\n".join(rows) + "\n")
    write_run(tmp_path, "mat", "order_game", 1, np.zeros((6, 2)))  # logged nothing: no row
    text = report.liveness_table(report.find_runs([tmp_path]))
    (line,) = [row for row in text.splitlines() if "| rpmat |" in row]
    cells = [c.strip() for c in line.strip("|").split("|")]
    assert cells[:3] == ["order_game", "rpmat", "2"]
    assert float(cells[3 + list(report.LIVENESS_COLUMNS).index("order/first_prob")]) == pytest.approx(0.7)
    assert float(cells[3 + list(report.LIVENESS_COLUMNS).index("roles/active")]) == pytest.approx(3.0)
    assert cells[3 + list(report.LIVENESS_COLUMNS).index("order/entropy_share")] == "—"
    assert "| mat |" not in text
    assert report.liveness_table(report.find_runs([tmp_path / "mat"])) == ""


def test_step_labels_are_short():
    from sb3_rpmat.analysis.report import steps_label

    assert [steps_label(x) for x in (0, 500, 25_000, 125_000, 2_000_000, 1_500_000)] == [
        "0", "500", "25k", "125k", "2M", "1.5M"]


def test_published_curves_are_listed_up_to_the_steps_the_runs_reached(tmp_path):
    from sb3_rpmat.analysis.published import PUBLISHED

    steps = np.arange(1, 21) * 100_000  # 100k ... 2M
    write_run(tmp_path / "long", "rpmat", "halfcheetah6x1", 1, np.ones((20, 2)), timesteps=steps)
    write_run(tmp_path / "short", "rpmat", "ant8x1", 1, np.ones((10, 2)), timesteps=steps[:10])  # to 1M
    write_run(tmp_path / "short", "mappo", "order_game", 1, np.ones((10, 2)))
    text = report.published_table(report.find_runs([tmp_path]))
    sections = {part.split(" (", 1)[0]: part for part in text.split("Published on ")[1:]}
    assert set(sections) == {"ant8x1", "halfcheetah6x1"}  # none for the order game
    mat = next(c for c in PUBLISHED["halfcheetah6x1"] if c.algo == "MAT")
    assert f"| MAT | {mat.source} | {dict(mat.points)[1_000_000]:,.0f} | {dict(mat.points)[2_000_000]:,.0f} |" \
        in sections["halfcheetah6x1"]
    assert "| 1M |" in sections["ant8x1"] and "2M" not in sections["ant8x1"]  # the Ant run stopped at 1M
    # the report carries the table unless asked not to; a success-rate report never does
    out = report.build_report([tmp_path / "short"], tmp_path / "rep")
    assert "Published on ant8x1" in out["markdown"]
    assert "Published" not in report.build_report([tmp_path / "short"], tmp_path / "rep2", published=False)["markdown"]
    assert report.published_table(report.find_runs([tmp_path]), metric="success") == ""


def pairwise_improvement(x: np.ndarray, y: np.ndarray) -> float:
    """P(X > Y) over all pairs of one score each, ties counting one half."""
    return float(np.mean((x[:, None] > y[None, :]) + 0.5 * (x[:, None] == y[None, :])))


def test_probability_of_improvement():
    low, high = np.array([1.0, 2.0, 3.0]), np.array([4.0, 5.0, 6.0, 7.0])
    assert report_stats.improvement(high, low, n_boot=200) == (1.0, (1.0, 1.0))  # every resample too
    assert report_stats.improvement(low, high, n_boot=200) == (0.0, (0.0, 0.0))
    assert report_stats.improvement(low, low, n_boot=200)[0] == 0.5
    assert report_stats.improvement(low, low[::-1], n_boot=200)[0] == 0.5  # the same set in another order
    rng = np.random.default_rng(0)
    x, y = rng.integers(0, 6, size=7).astype(float), rng.integers(1, 7, size=5).astype(float)  # with ties
    prob, (lo, hi) = report_stats.improvement(x, y, n_boot=500, seed=1)
    assert prob == pytest.approx(pairwise_improvement(x, y))
    assert 0.0 <= lo <= prob <= hi <= 1.0 and hi - lo > 0.1
    assert report_stats.improvement(x, y, n_boot=500, seed=1) == (prob, (lo, hi))  # seeded


def test_bootstraps_leave_the_global_random_state_alone():
    np.random.seed(123)
    expected = np.random.random(3)
    np.random.seed(123)
    report_stats.pooled_iqm_ci([np.arange(5.0), np.arange(5.0) + 3, np.arange(5.0) * 2], n_boot=100, seed=7)
    report_stats.improvement(np.arange(3.0), np.arange(4.0), n_boot=100, seed=7)
    np.testing.assert_array_equal(np.random.random(3), expected)


def test_iqm_interval_agrees_with_a_whole_run_bootstrap():
    """rliable's interval is the percentile interval of the pooled IQM over runs drawn with replacement."""
    rng = np.random.default_rng(4)
    per_run = [rng.normal(loc=k, size=5) for k in range(4)]
    estimate, (low, high) = report.pooled_iqm_ci(per_run, n_boot=4000)
    draws = rng.integers(4, size=(4000, 4))
    boot = [report.iqm(np.concatenate([per_run[i] for i in row])) for row in draws]
    ref_low, ref_high = np.quantile(boot, [0.025, 0.975])
    assert estimate == pytest.approx(report.iqm(np.concatenate(per_run)))
    assert low == pytest.approx(ref_low, abs=0.15) and high == pytest.approx(ref_high, abs=0.15)


def test_performance_profile_is_the_fraction_of_runs_above_each_threshold():
    scores = {"a": np.array([1.0, 2.0, 3.0, 4.0]), "b": np.array([2.5, 2.5, 5.0])}
    taus = report_stats.thresholds(list(scores.values()), n=41)
    assert taus[0] < 1.0 and taus[-1] == 5.0 and np.all(np.diff(taus) > 0)
    profiles, bands = report_stats.performance_profile(scores, taus, n_boot=300)
    for name, values in scores.items():
        profile = profiles[name]
        np.testing.assert_allclose(profile, [(values > t).mean() for t in taus])
        assert profile[0] == 1.0 and profile[-1] == 0.0
        assert np.all(np.diff(profile) <= 0)  # non-increasing
        assert bands[name].shape == (2, len(taus))
        assert np.all((bands[name][0] <= profile + 1e-12) & (profile <= bands[name][1] + 1e-12))
        assert np.all((bands[name] >= 0) & (bands[name] <= 1))
    assert np.any(bands["a"][1] - bands["a"][0] > 0)  # four different runs: the band has width


def test_improvements_use_the_reference_or_its_other_name(tmp_path):
    rng = np.random.default_rng(0)
    for algo, offset, seeds in (("rpmat_recurrent", 10.0, 3), ("mat", 0.0, 3), ("pmat", 5.0, 2)):
        for k in range(seeds):
            write_run(tmp_path, algo, "spread", k, offset + rng.normal(size=(6, 2)))
    runs = report.find_runs([tmp_path])
    (better,) = report.improvements(runs, n_boot=200)  # pmat has 2 runs: below min_runs
    assert (better.algo, better.other, better.probability) == ("rpmat_recurrent", "mat", 1.0)
    assert [i.other for i in report.improvements(runs, min_runs=2, n_boot=200)] == ["mat", "pmat"]
    assert report.improvements(runs, reference="ippo", n_boot=200) == []
    assert report.improvement_table([]) == ""
    assert "| spread | rpmat_recurrent | mat | 3 vs 3 | 1.00 [1.00, 1.00] |" in report.improvement_table([better])


def test_reaching_sooner_counts_misses_by_the_shorter_budget_as_ties(tmp_path):
    steps = [10, 20, 30, 40]

    def wins(first):  # 4 evaluations of 4 episodes: all lost, then all won from evaluation `first` on
        won = np.zeros((4, 4), dtype=bool)
        if first is not None:
            won[first:] = True
        return won

    # rpmat reaches 0.8 at 20, 20 and never; mat at 30, never, never; mappo never, and its runs end at 30,
    # so against mappo rpmat's miss counts at 30 too: a miss ties a miss whatever the budgets.
    for algo, firsts, times in (("rpmat", (1, 1, None), steps), ("mat", (2, None, None), steps),
                                ("mappo", (None, None, None), [10, 20, 30])):
        for k, first in enumerate(firsts):
            n = len(times)
            write_run(tmp_path, algo, "smax_3m", k, np.zeros((n, 4)), timesteps=times, successes=wins(first)[:n])
    runs = report.find_runs([tmp_path], metric="success")
    rpmat = [r for r in runs if r.algo == "rpmat"]
    np.testing.assert_array_equal(report.sooner_scores(rpmat, 40), [-20, -20, -40])
    np.testing.assert_array_equal(report.sooner_scores(rpmat, 15), [-15, -15, -15])  # past the horizon: a miss
    found = {i.other: i for i in report.improvements(runs, n_boot=200, timed=True)}
    # against mat: rpmat sooner in (20 vs 30) x2, (20 vs miss) x4, its miss ties mat's 2 misses and loses to 30
    assert found["mat"].sooner[0] == pytest.approx((2 + 4 + 2 * 0.5) / 9)
    assert found["mappo"].sooner[0] == pytest.approx((6 + 3 * 0.5) / 9)
    assert all(i.sooner is None for i in report.improvements(runs, n_boot=200))
    table = report.improvement_table(list(found.values()))
    assert f"| smax_3m | rpmat | mat | 3 vs 3 | {found['mat'].probability:.2f} [" in table
    assert f"| {found['mat'].sooner[0]:.2f} [" in table and "reaches 0.8 sooner" in table


def test_labels_name_settings_of_one_preset_apart(tmp_path):
    for variant, offset in (("soft", 0.0), ("hard", 10.0)):
        for k in range(3):
            write_run(tmp_path / variant, "rpmat", "spread", k, offset + np.zeros((6, 2)) + k)
    runs = report.find_runs([f"soft={tmp_path / 'soft'}", f"hard={tmp_path / 'hard'}"])
    assert sorted({r.algo for r in runs}) == ["hard", "soft"]
    finals = {r.algo: [] for r in runs}
    for r in runs:
        finals[r.algo].append(r.final(5))
    assert np.mean(finals["hard"]) - np.mean(finals["soft"]) == pytest.approx(10.0)
    assert {r.algo for r in report.find_runs([tmp_path / "soft"])} == {"rpmat"}  # no label: the algorithm
    assert report.split_label("a/b=c") == (None, Path("a/b=c"))  # a path with "=" in a folder name


def test_labels_file_says_what_each_label_runs(tmp_path, capsys):
    for label in ("mat", "mat_dense20"):
        for k in range(2):
            write_run(tmp_path / label, "mat", "smax_2s3z", k, np.zeros((6, 2)) + k)
    notes = tmp_path / "labels.csv"
    notes.write_text('label,description\nmat_dense20,"mat with 4 minibatches, clip 0.2: the preset"\n'
                     "mat,MAT's SMAC layout\ngone,a label with no runs\n")
    result = evaluate.main(["--report", f"mat={tmp_path / 'mat'}", f"mat_dense20={tmp_path / 'mat_dense20'}",
                            "--labels", str(notes), "--out", str(tmp_path / "out"), "--no-published"])
    text = (tmp_path / "out" / "report.md").read_text()
    assert text == result["markdown"]
    assert "| `mat` | 2 | MAT's SMAC layout |" in text
    assert "| `mat_dense20` | 2 | mat with 4 minibatches, clip 0.2: the preset |" in text  # the quoted comma kept
    assert "gone" not in text  # only the labels that have runs
    assert text.index("what it runs") < text.index("final return")  # the labels open the report
    notes.write_text("label,description\nmat,one\n")
    partial = report.build_report([f"mat={tmp_path / 'mat'}", f"other={tmp_path / 'mat_dense20'}"], tmp_path / "o2",
                                  published=False, label_notes=report.read_label_notes(notes))
    assert "| `other` | 2 | — |" in partial["markdown"]
    assert "what it runs" not in report.build_report([tmp_path / "mat"], tmp_path / "o3", published=False)["markdown"]
    for bad, why in (("name,what\nmat,x\n", "first line"), ("label,description\nmat,x\nmat,y\n", "twice"),
                     ("label,description\nmat\n", "line 2")):
        notes.write_text(bad)
        with pytest.raises(ValueError, match=why):
            report.read_label_notes(notes)
        with pytest.raises(SystemExit):  # evaluate.py says what is wrong and exits
            evaluate.main(["--report", str(tmp_path / "mat"), "--labels", str(notes), "--out", str(tmp_path / "o4")])
        assert why in capsys.readouterr().err


def test_diagnostics_over_training_average_the_runs_on_their_common_steps(tmp_path):
    for k, (start, entropy) in enumerate(((0, 0.9), (100, 0.5)), 1):  # run 2 logged from step 100 on
        run = write_run(tmp_path, "rpmat", "order_game", k, np.zeros((6, 2)))
        rows = ["time/total_timesteps,order/entropy_share"]
        rows += [f"{step},{entropy - step / 1000}" for step in range(start, 600, 100)]
        (run / "liveness.csv").write_text("\n".join(rows) + "\n")
    write_run(tmp_path, "mat", "order_game", 1, np.zeros((6, 2)))  # logged nothing
    runs = report.find_runs([tmp_path])
    curves = report.liveness_curves(runs)
    assert list(curves) == [("order_game", "rpmat")]
    steps, mean, count = curves["order_game", "rpmat"]["order/entropy_share"]
    assert count == 2 and steps.tolist() == [100, 200, 300, 400, 500]  # where both runs logged
    assert mean == pytest.approx(0.7 - steps / 1000)
    assert "roles/active" not in curves["order_game", "rpmat"]
    result = report.build_report([tmp_path], tmp_path / "out", published=False)
    assert result["liveness"].is_file() and "liveness.png" in result["markdown"]
    bare = report.build_report([tmp_path / "mat"], tmp_path / "out", published=False)
    assert bare["liveness"] is None and not (tmp_path / "out" / "liveness.png").exists()
