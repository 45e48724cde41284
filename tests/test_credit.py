"""Credit-assignment study (paper Sec. IV-C, Fig. 4): contributions, rank statistics, the --credit CLI."""

from __future__ import annotations

import csv
import json
import sys
from collections import Counter
from pathlib import Path

import numpy as np
import pytest
import torch as th
from scipy.stats import spearmanr

from sb3_rpmat import experiment
from sb3_rpmat.analysis import credit, credit_report, credit_stats
from sb3_rpmat.experiment import make_model

ROOT = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(ROOT))
import evaluate  # noqa: E402
import train  # noqa: E402

GAME = {"n_agents": 3, "n_symbols": 4, "episode_length": 4}
LEARNED_ORDER = ["rpmat", "pmat", "rpmat_fix", "rpmat_random"]


def _game(n_envs: int = 2, seed: int = 1):
    return experiment.make_env("order_game", GAME, n_envs=n_envs, seed=seed)


# ------------------------------------------------------------------ a known answer: one agent matters
def test_only_agent_zero_matters(monkeypatch):
    venv = _game()
    model = make_model("rpmat", venv, n_steps=8, batch_size=8)
    k = GAME["n_symbols"]
    weights = th.tensor([1.0, -2.0, 3.0, 0.5, 4.0])  # over agent 0's symbol one-hot and leader flag

    def agent_zero_value(obs):  # every agent's value reads agent 0's local features only
        v = obs["obs"][:, 0, : k + 1] @ weights  # (B,)
        return v[:, None].expand(-1, obs["obs"].shape[1])

    monkeypatch.setattr(model.policy, "agent_values", agent_zero_value)
    study = credit.run_credit_study(model, venv, n_episodes=6, n_boot=200)
    c = study.contributions
    assert c.shape == (study.summary["n_steps"], 3) and study.n_episodes >= 6
    assert np.all(c[:, 0] > 1e-3) and c[:, 0].mean() > 0.5
    np.testing.assert_allclose(c[:, 1:], 0.0, atol=1e-6)  # the others, held fixed, change nothing
    # leader bookkeeping: the leaders recorded are the agents whose flag is set in the recorded observation
    # (reveal="always"), and agent 0 is the top contributor at every step, so the leader is top iff it is 0
    leader = study.summary["leader"]
    assert leader["steps"] == study.summary["n_steps"]
    assert leader["leader_top_contribution_rate"] == pytest.approx(np.mean(study.leaders == 0))
    assert leader["chance"] == pytest.approx(1 / 3)
    # same env seed, same noise seed: the study is reproducible
    again = credit.run_credit_study(model, _game(), n_episodes=6, n_boot=200)
    np.testing.assert_array_equal(again.contributions, c)


def test_recorded_leaders_match_the_observations():
    venv = _game(n_envs=3, seed=4)
    model = make_model("rpmat", venv, n_steps=8, batch_size=8)
    rollout = credit.Rollout(model, venv, n_episodes=5)
    k = GAME["n_symbols"]
    steps = 0
    for obs, out, leaders in rollout:
        np.testing.assert_array_equal(leaders, obs["obs"][:, :, k].argmax(-1))  # the flag column
        assert out.scores.shape == (3, 3)
        steps += 1
    assert rollout.episodes >= 5 and steps == 4 * (-(-5 // 3))  # every env ends its episodes together


def test_id_columns_are_kept_and_dead_agents_are_nan():
    rng = np.random.default_rng(0)
    n, local = 3, 4
    ids = np.broadcast_to(np.eye(n, dtype=np.float32), (20, n, n))
    obs = {"obs": np.concatenate([rng.normal(size=(20, n, local)).astype(np.float32), ids], -1),
           "alive": np.ones((20, n), dtype=np.float32)}
    obs["alive"][5:, 2] = 0.0

    def id_value(o):  # reads only the one-hot ids: noise on the local features must change nothing
        return o["obs"][:, :, -n:] @ th.tensor([1.0, 2.0, 3.0])

    c = credit.marginal_contributions(id_value, obs, n_draws=4)
    assert np.isnan(c[5:, 2]).all() and not np.isnan(c[:5]).any()
    np.testing.assert_allclose(np.nan_to_num(c), 0.0, atol=1e-6)

    def own_first_feature(o):
        return o["obs"][:, :, 0]

    c = credit.marginal_contributions(own_first_feature, obs, n_draws=4)
    assert np.all(c[:5] > 0) and np.all(c[5:, :2] > 0)


# ----------------------------------------------------------------------------- rank statistics
def test_spearman_is_plus_one_when_monotone_and_minus_one_when_reversed():
    rng = np.random.default_rng(1)
    contributions = rng.random((60, 4))
    contributions[7, 3] = np.nan  # a dead agent is left out
    for scores, sign in ((np.exp(contributions), 1.0), (1.0 / (1.0 + contributions**3), -1.0)):
        rho, low, high = credit_stats.spearman_with_ci(scores, contributions, n_boot=200)
        assert rho == pytest.approx(sign) and low == pytest.approx(sign) and high == pytest.approx(sign)
    summary = credit_stats.summarize(np.exp(contributions), contributions, np.zeros((60, 4), int), n_boot=50)
    assert summary["spearman"] == pytest.approx(1.0) and summary["n_agent_steps"] == 239


def test_bootstrap_ci_contains_the_estimate_and_shrinks_with_more_steps():
    rng = np.random.default_rng(2)
    widths = []
    for n_steps in (40, 1000):
        contributions = rng.random((n_steps, 4))
        scores = contributions + rng.normal(0.0, 0.3, contributions.shape)
        rho, low, high = credit_stats.spearman_with_ci(scores, contributions, n_boot=500, seed=3)
        assert rho == pytest.approx(spearmanr(scores.ravel(), contributions.ravel()).statistic)
        assert low < rho < high
        widths.append(high - low)
    assert widths[1] < widths[0] / 2  # about 1/sqrt(25) = 1/5 in theory


def test_per_role_means_are_min_max_normalised():
    rng = np.random.default_rng(3)
    groups = rng.integers(3, size=(80, 2))
    scores = rng.random((80, 2)) + groups  # role 2 scores highest and contributes most
    contributions = 0.1 * (rng.random((80, 2)) + 2 * groups)
    summary = credit_stats.summarize(scores, contributions, groups, n_boot=50)
    norm = (contributions - contributions.min()) / (contributions.max() - contributions.min())
    norm_s = (scores - scores.min()) / (scores.max() - scores.min())  # each quantity with its own min and max
    rows = {row["group"]: row for row in summary["groups"]}
    assert sorted(rows) == [0, 1, 2] and sum(row["count"] for row in rows.values()) == 160
    for g, row in rows.items():
        assert row["contribution_norm_mean"] == pytest.approx(norm[groups == g].mean())
        assert row["score_norm_mean"] == pytest.approx(norm_s[groups == g].mean())
        assert row["score_norm_std"] == pytest.approx(norm_s[groups == g].std())
    assert summary["group_spearman"] == pytest.approx(1.0)
    assert summary["leader"] is None


def _role_study(seed: int, n_roles: int = 5, n_episodes: int = 40, length: int = 4, shuffle: bool = False):
    """Synthetic records: roles drawn at random; role r scores about r and contributes about 0.2 r."""
    rng = np.random.default_rng(seed)
    groups = rng.integers(n_roles, size=(n_episodes * length, 3))
    scores = groups + 0.5 * rng.random(groups.shape)
    contributions = 0.1 * (2 * groups + rng.random(groups.shape))
    if shuffle:  # contributions no longer depend on the role
        contributions = rng.permutation(contributions.ravel()).reshape(groups.shape)
    return scores, contributions, groups, np.repeat(np.arange(n_episodes), length)


def test_role_correlation_is_one_with_a_tight_ci_when_higher_roles_score_and_contribute_more():
    scores, contributions, groups, episodes = _role_study(0)
    scores[3, 1] = contributions[3, 1] = np.nan  # a dead agent is left out
    summary = credit_stats.summarize(scores, contributions, groups, n_boot=500, episodes=episodes)
    assert summary["group_spearman"] == pytest.approx(1.0)
    assert summary["group_ci"] == pytest.approx([1.0, 1.0]) and summary["group_boot_valid"] == 1.0
    assert summary["n_boot_episodes"] == 40
    reversed_rho, low, high, _ = credit_stats.role_spearman_with_ci(scores, -contributions, groups, episodes,
                                                                    n_boot=200)
    assert reversed_rho == pytest.approx(-1.0) and low == pytest.approx(-1.0) and high == pytest.approx(-1.0)


@pytest.mark.parametrize("seed", range(5))
def test_role_ci_contains_zero_and_is_wide_when_contributions_ignore_the_role(seed):
    scores, contributions, groups, episodes = _role_study(seed, shuffle=True)
    rho, low, high, valid = credit_stats.role_spearman_with_ci(scores, contributions, groups, episodes, n_boot=1000)
    assert low < 0 < high and high - low > 1.0 and low <= rho <= high
    assert valid > 0.99


def test_role_bootstrap_resamples_whole_episodes():
    scores, contributions, groups, episodes = _role_study(1, n_roles=4, shuffle=True)  # an interval of some width
    base = credit_stats.role_spearman_with_ci(scores, contributions, groups, episodes, n_boot=400, seed=7)
    # every episode's steps repeated 5 times within the same episode: the same episodes, the same role means,
    # the same resamples, so the same estimate and interval (a bootstrap over steps would narrow it)
    order = np.argsort(np.repeat(np.arange(len(episodes)), 5), kind="stable")
    repeat = [np.repeat(a, 5, axis=0)[order] for a in (scores, contributions, groups, episodes)]
    assert credit_stats.role_spearman_with_ci(*repeat, n_boot=400, seed=7) == pytest.approx(base)
    as_steps = credit_stats.role_spearman_with_ci(*repeat[:3], np.arange(len(repeat[3])), n_boot=400, seed=7)
    assert as_steps[2] - as_steps[1] < base[2] - base[1]


def test_role_correlation_needs_two_roles():
    scores, contributions, _, episodes = _role_study(2)
    rho, low, high, valid = credit_stats.role_spearman_with_ci(scores, contributions, np.zeros_like(scores, int),
                                                               episodes, n_boot=50)
    assert np.isnan([rho, low, high]).all() and valid == 0.0


def test_leader_share_per_role():
    rng = np.random.default_rng(4)
    leaders = rng.integers(3, size=60)
    groups = np.where(np.arange(3)[None, :] == leaders[:, None], 7, rng.integers(2, size=(60, 3)))  # leader: role 7
    leaders[:10] = -1  # unknown leader: left out of the share
    table = credit_stats.role_table(rng.random((60, 3)), rng.random((60, 3)), groups, np.arange(60) // 4, leaders)
    shares = {row["group"]: row["leader_share"] for row in table}
    assert shares[7] == 1.0 and shares[0] == 0.0 and shares[1] == 0.0
    assert {row["group"]: row["episodes"] for row in table}[7] == 15
    assert all(row["leader_share"] is None for row in credit_stats.role_table(*(rng.random((8, 2)),) * 2,
                                                                              np.zeros((8, 2), int), np.arange(8)))


def test_table_roles_are_the_argmax_roles_counted_and_episodes_are_numbered(tmp_path):
    # seeded: an unseeded init can give every agent the same greedy role, failing the check below
    model = make_model("rpmat", _game(n_envs=2, seed=5), n_steps=8, batch_size=8, seed=0)
    study = credit.run_credit_study(model, _game(n_envs=2, seed=5), n_episodes=5, n_boot=100)
    counted: Counter[int] = Counter()
    for obs, out, _ in credit.Rollout(model, _game(n_envs=2, seed=5), n_episodes=5):  # the same episodes again
        counted.update(out.roles.argmax(-1)[th.as_tensor(obs["alive"]) > 0].tolist())
    table = {row["group"]: row["count"] for row in study.summary["groups"]}
    assert table == dict(counted) and len(table) >= 2
    # 2 envs end their 4-step episodes together: 6 episodes, ids 0..5, one leader each
    assert sorted(Counter(study.episodes.tolist()).items()) == [(e, 4) for e in range(6)]
    for e in range(6):
        assert len(set(study.leaders[study.episodes == e])) == 1
    assert study.summary["n_boot_episodes"] == 6
    path = credit_report.write_role_table(study, tmp_path / "credit.csv")
    with open(path) as fh:
        rows = list(csv.DictReader(fh))
    assert [int(r["role"]) for r in rows] == sorted(table) and [int(r["count"]) for r in rows] == list(
        table[g] for g in sorted(table))
    for r, row in zip(rows, study.summary["groups"]):
        assert float(r["score_norm_mean"]) == pytest.approx(row["score_norm_mean"], rel=1e-5)
        assert float(r["leader_share"]) == pytest.approx(row["leader_share"], rel=1e-5)


@pytest.mark.parametrize("algo", LEARNED_ORDER)
def test_every_learned_order_preset(algo, tmp_path):
    venv = _game()
    model = make_model(algo, venv, n_steps=8, batch_size=8)
    study = credit.run_credit_study(model, venv, n_episodes=2, deterministic=False, n_draws=2, n_boot=50)
    # PMAT's scores 9 sigmoid + 1, the paper's sigmoid, or unbounded logits (rpmat's default)
    low, high = {"pmat": (1, 10), "paper": (0, 1)}.get(model.policy.score_form, (-np.inf, np.inf))
    assert np.isfinite(study.scores).all()
    assert np.all((study.scores > low) & (study.scores < high)) and np.all(study.contributions >= 0)
    assert study.group_by == ("agent" if algo == "pmat" else "role")
    if algo == "rpmat_fix":  # the role vectors are the agent ids
        np.testing.assert_array_equal(study.groups, np.broadcast_to(np.arange(3), study.groups.shape))
    paths = credit_report.save_credit_study(study, tmp_path, title=algo)
    assert paths["png"].read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"


@pytest.mark.parametrize("algo", ["mat", "mat_random"])
def test_presets_without_scores_are_refused(algo):
    venv = _game()
    with pytest.raises(ValueError, match="no priority scores"):
        credit.run_credit_study(make_model(algo, venv, n_steps=8, batch_size=8), venv, n_episodes=1)


# ------------------------------------------------------------------------------------------ CLI
def _train(algo: str, folder: Path) -> Path:
    argv = ["--algo", algo, "--env", "order_game", "--env-kwargs", "n_agents:2", "episode_length:4", "-n", "256",
            "--hyperparams", "n_envs:2", "n_steps:32", "batch_size:32", "n_epochs:1", "--eval-freq", "128",
            "--eval-episodes", "2", "--no-progress", "--verbose", "0", "--seed", "0", "-f", str(folder)]
    return train.main(argv)["run_dir"]


@pytest.fixture(scope="module")
def runs(tmp_path_factory) -> dict[str, Path]:
    folder = tmp_path_factory.mktemp("logs")
    return {algo: _train(algo, folder) for algo in ("rpmat", "mappo")}


def test_cli_credit_writes_table_csv_png_and_json(runs, tmp_path, capsys):
    result = evaluate.main([str(runs["rpmat"]), "-n", "4", "--credit", "--out", str(tmp_path)])
    study = result["credit"]
    out = capsys.readouterr().out
    for name in ("credit.csv", "credit.png", "credit.json", "credit.npz"):  # each file written, with its path
        assert f"wrote {tmp_path / name}" in out.splitlines()
    assert "Spearman(score, contribution)" in out and "| role " in out and "leader contribution" in out
    assert "Spearman of the role means" in out or "only one role occurred" in out
    for row in study.summary["groups"]:  # the printed table has every role's row
        assert f"| role {row['group']} | {row['count']} | {row['episodes']} |" in out
    saved = json.loads((tmp_path / "credit.json").read_text(), parse_constant=lambda c: pytest.fail(c))
    assert saved["spearman"] == pytest.approx(study.summary["spearman"]) and len(saved["ci"]) == 2
    assert len(saved["group_ci"]) == 2 and saved["n_boot_episodes"] == 4
    assert saved["n_steps"] == 16 and saved["leader"]["steps"] == 16  # 4 episodes of 4 steps, n_envs=1
    assert (tmp_path / "credit.png").read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    with open(tmp_path / "credit.csv") as fh:
        rows = list(csv.DictReader(fh))
    assert [(int(r["role"]), int(r["count"])) for r in rows] == [(g["group"], g["count"]) for g in saved["groups"]]
    assert sum(int(r["count"]) for r in rows) == saved["n_agent_steps"] == 32
    with np.load(tmp_path / "credit.npz") as raw:
        np.testing.assert_array_equal(raw["contributions"], study.contributions)
        np.testing.assert_array_equal(raw["episodes"], np.repeat(np.arange(4), 4))


def test_cli_credit_on_mappo_is_one_line_and_nonzero(runs, capsys):
    with pytest.raises(SystemExit) as exc:
        evaluate.main([str(runs["mappo"]), "-n", "1", "--credit"])
    assert exc.value.code != 0
    err = capsys.readouterr().err.strip()
    assert "--credit:" in err and "no priority scores" in err and len(err.splitlines()) == 1, err
