"""Short RPMAT and MAPPO training runs on the optional engines (Google Research Football, SMAX).

Skipped with the install hint where the extra is absent; CI installs both (``make extras``).
"""

from __future__ import annotations

import pytest
import torch as th
from stable_baselines3.common.vec_env import DummyVecEnv

import envs
from sb3_rpmat import make_model

pytestmark = pytest.mark.usefixtures("first_minibatch_measured")  # the tests read first_minibatch_deviation

CASES = [
    pytest.param("grf_3v1", dict(max_steps=40), "gfootball", "football", marks=pytest.mark.football),
    pytest.param("smax_3m", dict(max_steps=30), "jaxmarl", "smax", marks=pytest.mark.smax),
]


@pytest.mark.parametrize("algo", ["rpmat", "mappo"])
@pytest.mark.parametrize("name, env_kwargs, module, extra", CASES)
def test_short_training_run(name, env_kwargs, module, extra, algo):
    pytest.importorskip(module, reason=f"install the {extra} extra: make extras")
    venv = DummyVecEnv([lambda: envs.make_env(name, **env_kwargs)])
    model = make_model(algo, venv, seed=0, n_steps=32, batch_size=32, n_epochs=1)
    before = [p.detach().clone() for p in model.policy.parameters()]
    model.learn(64)
    assert model.num_timesteps == 64
    assert any(not th.equal(a, b) for a, b in zip(before, model.policy.parameters()))
    if algo == "rpmat":  # masked discrete actions re-scored exactly in the stored order
        assert max(model.first_minibatch_deviation.values()) <= 1e-5
    obs = venv.reset()
    action, _ = model.predict(obs, deterministic=True)
    mask = obs["action_mask"][0]
    assert all(mask[i, a] == 1 for i, a in enumerate(action[0]))  # greedy actions are available ones
