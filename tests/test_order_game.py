"""The order game: API, observation rules, and the documented values checked by simulation."""

from __future__ import annotations

import numpy as np
import pytest
from pettingzoo.test import parallel_api_test

from envs import make_env
from envs.order_game import OrderGameEnv, expected_rewards


@pytest.mark.parametrize("reveal", ["always", "first"])
@pytest.mark.parametrize("n_agents", [1, 3])
def test_parallel_api(reveal: str, n_agents: int) -> None:
    parallel_api_test(OrderGameEnv(n_agents=n_agents, reveal=reveal, episode_length=5), num_cycles=20)


@pytest.mark.parametrize(
    "kwargs, word",
    [
        ({"n_agents": 0}, "n_agents"),
        ({"n_agents": 2.5}, "n_agents"),
        ({"n_symbols": 1}, "n_symbols"),
        ({"episode_length": 0}, "episode_length"),
        ({"reveal": "sometimes"}, "reveal"),
        ({"n_agents": True}, "n_agents"),
    ],
)
def test_bad_arguments(kwargs: dict, word: str) -> None:
    with pytest.raises(ValueError, match=word):
        OrderGameEnv(**kwargs)


@pytest.mark.parametrize("reveal", ["always", "first"])
def test_observations_flags_and_state(reveal: str) -> None:
    n, k, T = 3, 5, 4
    env = OrderGameEnv(n_agents=n, n_symbols=k, episode_length=T, reveal=reveal)
    hits = decoy_hits = decoys = 0
    leaders = np.zeros(n)
    for episode in range(150):
        obs, infos = env.reset(seed=episode)
        leader = infos["agent_0"]["leader"]
        assert all(info["leader"] == leader for info in infos.values())
        leaders[leader] += 1
        for t in range(T):
            rows = np.stack([obs[a] for a in env.possible_agents])
            assert np.all(rows[:, :k].sum(1) == 1)  # one-hot symbol
            flags = rows[:, k]
            expect = np.zeros(n)
            if reveal == "always" or t == 0:
                expect[leader] = 1
            np.testing.assert_array_equal(flags, expect)
            np.testing.assert_array_equal(env.state(), rows.reshape(-1))  # no more than the obs
            symbols = rows[:, :k].argmax(1)
            hits += symbols[leader] == env.target
            decoy_hits += sum(symbols[i] == env.target for i in range(n) if i != leader)
            decoys += n - 1
            actions = {
                a: int(symbols[leader]) if i == 0 else (int(symbols[leader]) + 1) % k
                for i, a in enumerate(env.possible_agents)
            }
            obs, rewards, terms, truncs, infos = env.step(actions)
            assert all(r == pytest.approx(1 / n) for r in rewards.values())  # shared: 1 of n right
            assert not any(terms.values())
            assert all(truncs.values()) == (t == T - 1)
        assert env.agents == []
    assert hits == 150 * T  # the leader always sees the target
    assert decoy_hits / decoys == pytest.approx(1 / k, abs=0.04)  # decoys carry nothing
    assert leaders.min() > 150 / n * 0.6  # the leader is drawn uniformly


def test_reward_is_fraction_right() -> None:
    env = OrderGameEnv(n_agents=4, n_symbols=4)
    env.reset(seed=0)
    target = env.target
    wrong = (target + 1) % 4
    acts = [target, target, wrong, wrong]
    _, rewards, _, _, _ = env.step({a: acts[i] for i, a in enumerate(env.possible_agents)})
    assert set(rewards.values()) == {0.5}


def test_expected_rewards_formulas() -> None:
    v = expected_rewards(2, 4)
    assert v["order_blind"] == pytest.approx(0.625)
    assert v["fixed_order"] == pytest.approx(0.8125) == v["random_order"]
    assert v["leader_first"] == 1.0 and v["random"] == 0.25
    v = expected_rewards(4, 4)
    assert v["order_blind"] == pytest.approx(7 / 16)
    assert v["random"] < v["order_blind"] < v["fixed_order"] < v["leader_first"]
    assert expected_rewards(1, 3)["order_blind"] == 1.0


# ----------------------------------------------------------------------------- simulation
def play(
    n: int, k: int, reveal: str, kind: str, memory: bool = True, steps: int = 3000, T: int = 2, seed: int = 0
) -> float:
    """Mean reward per step of a scripted team acting through the JointEnv.

    The team sees only the observations (and, after acting in an order, the earlier actions):
    ``order_blind``: everybody plays its own symbol; ``fixed_order``/``random_order``: agents
    act in order 0..n-1 / a random permutation, the leader (known from the flag, remembered
    when ``memory``) plays its symbol, the first agent its own, everybody else copies the agent
    just before it; ``leader_first``: the same with the known leader placed first;
    ``random``: uniform guesses.
    """
    env = make_env("order_game", n_agents=n, n_symbols=k, episode_length=T, reveal=reveal)
    rng = np.random.default_rng(seed)
    obs, info = env.reset(seed=seed)
    known: int | None = None
    total = 0.0
    for _ in range(steps):
        local = obs["obs"][:, : k + 1]
        symbols = local[:, :k].argmax(1)
        flagged = np.flatnonzero(local[:, k])
        if flagged.size:
            known = int(flagged[0])
            assert known == info["leader"]
        elif not memory:
            known = None
        if kind == "random":
            actions = rng.integers(k, size=n)
        elif kind == "order_blind":
            actions = symbols
        else:
            if kind == "fixed_order":
                order = list(range(n))
            elif kind == "random_order":
                order = list(rng.permutation(n))
            else:  # leader_first
                order = list(range(n))
                if known is not None:
                    order.remove(known)
                    order.insert(0, known)
            actions = np.empty(n, dtype=np.int64)
            prev = None
            for i in order:
                actions[i] = symbols[i] if (i == known or prev is None) else prev
                prev = actions[i]
        obs, r, term, trunc, info = env.step(actions)
        total += float(r)
        if term or trunc:
            obs, info = env.reset()
            known = None
    return total / steps


KINDS = ["random", "order_blind", "fixed_order", "random_order", "leader_first"]


@pytest.mark.parametrize("reveal", ["always", "first"])
@pytest.mark.parametrize("n, k", [(2, 4), (4, 3)])
def test_documented_values_match_simulation(n: int, k: int, reveal: str) -> None:
    expected = expected_rewards(n, k)
    for kind in KINDS:
        got = play(n, k, reveal, kind, steps=2000, T=2 if reveal == "always" else 4)
        tol = 1e-9 if kind == "leader_first" else 0.035
        assert got == pytest.approx(expected[kind], abs=tol), kind


def test_first_mode_without_memory_loses_the_leader() -> None:
    """Memoryless play in reveal="first" is leader-first at step 0 only, order-blind after."""
    n, k, T = 3, 4, 4
    v = expected_rewards(n, k)
    got = play(n, k, "first", "leader_first", memory=False, steps=4000, T=T)
    assert got == pytest.approx((1 + (T - 1) * v["order_blind"]) / T, abs=0.03)
    assert play(n, k, "always", "leader_first", memory=False, steps=400, T=T) == 1.0


def best_two_agent_value(k: int, sees_first_action: bool) -> float:
    """Exact optimum for n = 2 with agent 0 acting first, by enumeration.

    Agent 0 plays a deterministic table (symbol, flag) -> action (all k^(2k) of them); agent 1
    best-responds to what it sees, (symbol, flag) and, in order, agent 0's action: its term of
    the reward is its own, so the best response picks, per thing seen, the likeliest target.
    """
    import itertools

    cases = []  # (prob, leader, target, decoy)
    for leader, target, decoy in itertools.product(range(2), range(k), range(k)):
        cases.append((0.5 / k**2, leader, target, decoy))
    best = 0.0
    for table in itertools.product(range(k), repeat=2 * k):
        own = 0.0
        mass: dict[tuple, np.ndarray] = {}
        for p, leader, target, decoy in cases:
            s0, f0 = (target, 1) if leader == 0 else (decoy, 0)
            s1, f1 = (target, 1) if leader == 1 else (decoy, 0)
            a0 = table[s0 * 2 + f0]
            own += p * (a0 == target)
            key = (s1, f1, a0) if sees_first_action else (s1, f1)
            mass.setdefault(key, np.zeros(k))[target] += p
        value = (own + sum(m.max() for m in mass.values())) / 2
        best = max(best, value)
    return best


@pytest.mark.parametrize("k", [2, 3])
def test_documented_values_are_optimal_for_two_agents(k: int) -> None:
    v = expected_rewards(2, k)
    assert best_two_agent_value(k, sees_first_action=False) == pytest.approx(v["order_blind"])
    assert best_two_agent_value(k, sees_first_action=True) == pytest.approx(v["fixed_order"])
