"""Slow learning checks on the order game (``make slow``; CI runs them).

``reveal="first"``: only the first step shows who leads, so after it the encoder cannot tell the
leader; a policy must remember the flag (RPMAT's role encoder) *and* order the agents by it.
``reveal="always"``: every MAT-style policy can read the leader's symbol through the encoder,
while MAPPO's decentralized actor cannot do better than order-blind play.

Setting: 2 agents, 4 symbols, 4-step episodes, discount 0, seed 0; evaluation is greedy over 96
episodes. The numbers each test measured are printed (``pytest -s``).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import pytest
from conftest import TRANSFORMER_PRESETS
from stable_baselines3.common.evaluation import evaluate_policy
from stable_baselines3.common.vec_env import DummyVecEnv

import envs
from envs.order_game import expected_rewards
from sb3_rpmat import get_spec, make_model
from sb3_rpmat.analysis.orders import collect_order_stats, order_follows_the_leader

pytestmark = pytest.mark.slow

GAME = dict(n_agents=2, n_symbols=4, episode_length=4)
HYPER = dict(n_steps=32, batch_size=128, n_epochs=10, learning_rate=3e-4, gamma=0.0, gae_lambda=0.0, ent_coef=0.01,
             normalize_advantage=False)  # as hyperparams/*.yml's order_game sections
TRANSFORMER_KW = dict(score_scale=5.0, history_len=GAME["episode_length"])
TRANSFORMER_HYPER = dict(normalize_values=False)
ORDER_BLIND = expected_rewards(GAME["n_agents"], GAME["n_symbols"])["order_blind"]  # 0.625
T = GAME["episode_length"]
#: a memoryless MAT-style policy in reveal="first": everything right at step 0, order-blind after
MEMORYLESS_FIRST = (1.0 + (T - 1) * ORDER_BLIND) / T  # 0.72


@dataclass
class Score:
    reward: float  # mean reward per step, greedy
    leader_first: float | None  # share of steps whose first actor is the leader
    leader_told: float | None  # how well the first actor tells who leads (OrderStats.leader_from_first_rate)
    order_follows_leader: float | None  # sb3_rpmat.analysis.orders.order_follows_the_leader


def train_and_score(algo: str, reveal: str, steps: int, seed: int = 0) -> Score:
    game = {**GAME, "reveal": reveal}
    venv = DummyVecEnv([lambda: envs.make_env("order_game", **game)] * 16)
    spec = get_spec(algo)
    transformer = spec.algo.endswith(":RPMAT")
    # score_scale shapes a learned order's logits: only the presets with one take it
    policy_kwargs = {k: v for k, v in TRANSFORMER_KW.items() if spec.learns_order or k != "score_scale"}
    model = make_model(algo, venv, seed=seed, policy_kwargs=policy_kwargs if transformer else None,
                       **HYPER, **(TRANSFORMER_HYPER if transformer else {}))
    model.learn(steps)
    eval_env = DummyVecEnv([lambda: envs.make_env("order_game", **game)] * 8)
    eval_env.seed(1000 + seed)
    returns, _ = evaluate_policy(model, eval_env, n_eval_episodes=96, deterministic=True, return_episode_rewards=True)
    stats = collect_order_stats(model, eval_env, 64) if transformer else None
    follows = None
    if transformer and reveal == "first":
        follows = order_follows_the_leader(model, GAME["n_agents"], GAME["n_symbols"])
    score = Score(float(np.mean(returns)) / T, stats and stats.leader_first_rate,
                  stats and stats.leader_from_first_rate, follows)
    print(f"\n{algo} reveal={reveal} steps={steps} seed={seed}: {score}")
    return score


def test_reveal_first_needs_role_history_and_a_learned_order():
    rpmat = train_and_score("rpmat", "first", 60_000)
    pmat = train_and_score("pmat", "first", 60_000)
    mat = train_and_score("mat", "first", 60_000)
    # The greedy order carries who leads. It need not put the leader first: any order that is a
    # function of the leader and the current symbols tells the decoder which symbol to play
    # (with 2 agents, "non-leader first" does, and so do symbol-dependent codes), so the
    # leader-first rate is reported, not asserted; the counterfactual test is asserted instead.
    assert rpmat.order_follows_leader is not None and rpmat.order_follows_leader >= 0.75
    assert rpmat.reward >= MEMORYLESS_FIRST + 0.1
    assert rpmat.reward >= max(pmat.reward, mat.reward) + 0.08
    # Without a history the baselines learn what memoryless play can get (step 0 right through the
    # flag, order-blind play after it: 0.72) and no more; order-blind play all along would be 0.625.
    for baseline in (pmat, mat):
        assert MEMORYLESS_FIRST - 0.04 <= baseline.reward <= MEMORYLESS_FIRST + 0.06


@pytest.mark.parametrize("preset", TRANSFORMER_PRESETS)
def test_reveal_always_every_mat_style_preset_beats_order_blind(preset):
    score = train_and_score(preset, "always", 40_000)
    assert score.reward >= ORDER_BLIND + 0.15


def test_reveal_always_mappo_reaches_but_cannot_beat_order_blind():
    score = train_and_score("mappo", "always", 40_000)
    # it learns the order-blind optimum (the leader plays its symbol; random play gets 0.25) and no
    # more: a decentralized actor has no way to the leader's symbol
    assert ORDER_BLIND - 0.04 <= score.reward <= ORDER_BLIND + 0.05


def test_reveal_first_window_role_memory_learns_it_too():
    """The window memory (``rpmat_window``; episodes no longer than its window here) remembers the
    step-0 flag as the carried GRU state (``rpmat``) does."""
    score = train_and_score("rpmat_window", "first", 60_000)
    assert score.order_follows_leader is not None and score.order_follows_leader >= 0.75
    assert score.reward >= MEMORYLESS_FIRST + 0.1
