"""Exact replay on every path: the first minibatch re-scores the rollout with ratios 1 (within 1e-5).

Paths that once broke it: an overlapped rollout stopped by a callback (its in-flight steps landed
without entering the role history), a model loaded and resumed in the middle of episodes, and
episodes longer than the role window crossing rollout boundaries. Also the value normaliser's
timing (MAT's: each minibatch's returns before normalising its targets).
"""

from __future__ import annotations

from functools import partial

import numpy as np
import pytest
import torch as th
from conftest import StopAt, make_order_game, make_toy_reach
from stable_baselines3.common.vec_env import DummyVecEnv

from sb3_rpmat import RPMAT, make_model
from sb3_rpmat.common.batched_subproc import BatchedSubprocVecEnv
from sb3_rpmat.role_memory import RecurrentMemory, WindowMemory

pytestmark = [pytest.mark.filterwarnings("ignore:os.fork\\(\\) was called:RuntimeWarning"),
              pytest.mark.usefixtures("first_minibatch_measured")]  # the tests read first_minibatch_deviation
MEMORY_PRESETS = ["rpmat_window", "rpmat"]
TOL = 1e-5
# PyTorch's init, not MAT's: MAT's small output gains make the scores nearly independent of the
# roles at the start, so a stale role history would move the order ratios by less than TOL
POLICY = dict(n_embd=16, history_len=3, init="torch")


def _record_deviations(model: RPMAT) -> list[dict[str, float]]:
    """Wrap ``model.train`` to keep every call's first-minibatch deviations."""
    seen: list[dict[str, float]] = []
    train = model.train

    def recording() -> None:
        train()
        seen.append(dict(model.first_minibatch_deviation))

    model.train = recording  # type: ignore[method-assign]
    return seen


def _assert_exact(deviations: list[dict[str, float]], expected_calls: int) -> None:
    assert len(deviations) == expected_calls
    for dev in deviations:
        assert max(dev.values()) <= TOL, deviations


@pytest.mark.parametrize("preset", MEMORY_PRESETS)
def test_overlapped_rollout_stopped_early_then_resumed_replays_exactly(preset: str) -> None:
    """(a) A callback stops an overlapped rollout with a group's step in flight; learning goes on."""
    factory = partial(make_order_game, episode_length=6)
    venv = BatchedSubprocVecEnv([factory] * 4, n_workers=1, n_groups=2, start_method="fork")
    model = make_model(preset, venv, seed=0, n_steps=8, batch_size=32, n_epochs=1,
                       policy_kwargs=POLICY)
    try:
        model.learn(64, callback=StopAt(5))  # stops at the 5th step, mid-episode
        assert model.num_timesteps == 20
        # the landed in-flight steps are in the role memory: its newest step is the current obs
        # (the ratios below move by only ~1e-5 when it is not, too little to tell from rounding)
        memory, current = model._role_memory, th.as_tensor(model._last_obs["obs"])
        if isinstance(memory, WindowMemory):
            np.testing.assert_array_equal(memory.observations[:, -1].numpy(), current.numpy())
        else:  # the carried state took its GRU step on the current observation
            assert isinstance(memory, RecurrentMemory)
            with th.no_grad():
                stepped = model.policy.role_encoder.step(current, memory.prev_state)
            th.testing.assert_close(memory.state, stepped, atol=1e-6, rtol=0)
        deviations = _record_deviations(model)
        model.learn(64, reset_num_timesteps=False)
        _assert_exact(deviations, 2)
    finally:
        venv.close()


@pytest.mark.parametrize("preset", MEMORY_PRESETS)
@pytest.mark.parametrize(
    "factory", [partial(make_order_game, episode_length=7), partial(make_toy_reach, episode_length=7)]
)
def test_load_and_resume_in_the_middle_of_episodes_replays_exactly(tmp_path, preset: str, factory) -> None:
    """(b) ``RPMAT.load`` of a model saved mid-episode, resumed on the same envs without a reset."""
    venv = DummyVecEnv([factory] * 2)
    model = make_model(preset, venv, seed=0, n_steps=5, batch_size=10, n_epochs=1,
                       policy_kwargs=POLICY)
    model.learn(10)  # 5 steps of 7-step episodes: the envs stand mid-episode
    assert not model._last_episode_starts.any()
    model.save(tmp_path / "mid.zip")
    loaded = RPMAT.load(tmp_path / "mid.zip", env=venv, force_reset=False, device="cpu")
    deviations = _record_deviations(loaded)
    loaded.learn(30, reset_num_timesteps=False)
    _assert_exact(deviations, 3)


@pytest.mark.parametrize("preset", MEMORY_PRESETS)
def test_episodes_longer_than_the_window_across_rollout_boundaries_replay_exactly(preset: str) -> None:
    """(c) 9-step episodes, a 3-step role window, 4-step rollouts: windows and states cross rollouts."""
    venv = DummyVecEnv([partial(make_order_game, episode_length=9)] * 3)
    model = make_model(preset, venv, seed=1, n_steps=4, batch_size=12, n_epochs=2,
                       policy_kwargs=POLICY)
    deviations = _record_deviations(model)
    model.learn(12 * 7)
    _assert_exact(deviations, 7)


def test_value_normaliser_takes_each_minibatch_before_normalising_it(monkeypatch: pytest.MonkeyPatch) -> None:
    """MAT's timing: the first minibatch's targets are already normalised with its own returns."""
    counts: list[float] = []
    model = make_model("mat", DummyVecEnv([make_order_game] * 2), seed=0, n_steps=16, batch_size=8,
                       n_epochs=2, policy_kwargs=dict(n_embd=16))
    compute = model.compute_losses

    def spy(*args, **kwargs):
        counts.append(float(model.policy.value_norm.count))
        return compute(*args, **kwargs)

    monkeypatch.setattr(model, "compute_losses", spy)
    model.learn(32)
    assert max(model.first_minibatch_deviation.values()) <= TOL
    # 3 alive agents x 8 samples per minibatch, 4 minibatches per epoch, 2 epochs
    assert counts == [24.0 * (k + 1) for k in range(8)]
