"""The role encoder's memories (``sb3_rpmat.role_memory``): the recurrent memory's chunked training
reproduces the rollout's carried states, resets at episode starts, the same numbers as the window
inside it, the buffer's chunk layout, checkpoints."""

from __future__ import annotations

import inspect
from functools import partial

import numpy as np
import pytest
import torch as th
from conftest import TEST_ENVS, make_order_game, make_toy_reach
from dying_env import collect_rollout
from stable_baselines3 import PPO
from stable_baselines3.common.vec_env import DummyVecEnv
from test_rpmat import _episode_actions, _grad_norm, small_model

from sb3_rpmat import RPMAT, RPMATPolicy, make_model
from sb3_rpmat.common.errors import PresetKeyError
from sb3_rpmat.nn.role_encoder import RoleEncoder
from sb3_rpmat.role_memory import ChunkBatch, RecurrentMemory, RecurrentStore, WindowMemory

pytestmark = pytest.mark.usefixtures("first_minibatch_measured")  # the tests read first_minibatch_deviation


@pytest.mark.parametrize("env_kind", ["discrete", "continuous"])
def test_first_minibatch_ratios_are_one(env_kind):
    model = small_model("rpmat", env_kind, n_epochs=1)
    model.learn(32)
    assert isinstance(model.rollout_buffer.role_store, RecurrentStore)
    assert max(model.first_minibatch_deviation.values()) <= 1e-5, model.first_minibatch_deviation


@pytest.mark.parametrize("env_kind", ["discrete", "continuous"])
def test_every_minibatch_of_cut_chunks_replays_the_rollout(env_kind):
    """Chunks of 3 in 16-step rollouts (the last one a single step), minibatches of 10 samples that
    cut chunks in two, episodes of 4 / 5 steps starting inside chunks: every minibatch re-scores the
    rollout with ratios 1 (learning rate 0: the weights after learn() collected the rollout)."""
    model = small_model("rpmat", env_kind, n_epochs=1, batch_size=10, learning_rate=0.0, normalize_values=False,
                        policy_kwargs=dict(history_len=3))
    model.learn(32)
    batches = list(model.rollout_buffer.get(10))
    assert [len(b.orders) for b in batches] == [10, 10, 10, 2]
    assert any(len(b.role_memory.observations) > 10 // 3 for b in batches)  # some chunk was cut
    for batch in batches:
        with th.no_grad():
            losses = model.compute_losses(batch, 0.2, None, 0.2, deviations=True)
        assert float(losses["max_action_ratio_dev"]) <= 1e-5 and float(losses["max_order_ratio_dev"]) <= 1e-5


def _chunked_rollout(factory, n_steps: int):
    """A recurrent-memory rollout (2 envs), the stored states and starts ``(T, E, ...)`` before
    flattening, and one minibatch of every sample in the buffer's chunk order, with its flat indices."""
    model = make_model("rpmat", DummyVecEnv([factory] * 2), seed=0, n_steps=n_steps, batch_size=2 * n_steps,
                       policy_kwargs=dict(n_embd=16, history_len=4))
    buffer = collect_rollout(model)
    stored = buffer.role_store.start_state.copy()  # (T, E, n, hidden): the state before each step
    starts = buffer.episode_starts.astype(bool)  # (T, E)
    next(buffer.get())  # lays the buffer out env-major
    inds = buffer.role_store.sample_order()
    return model, buffer, stored, starts, buffer._get_samples(inds), inds


@pytest.mark.parametrize("factory", [partial(make_order_game, episode_length=6),
                                     partial(make_toy_reach, episode_length=5)])
def test_chunk_gru_states_equal_the_rollouts_carried_states(factory):
    """One GRU run per chunk, from the state stored at its start and reset at the episode starts
    inside it, gives every state the rollout carried (the state stored before step t + 1 is the
    one after step t; the memory after the rollout holds the last one)."""
    model, buffer, stored, starts, batch, inds = _chunked_rollout(factory, 16)
    assert (np.argwhere(starts[1:])[:, 0] % 4 != 3).any()  # episodes start inside chunks
    memory = batch.role_memory
    assert isinstance(memory, ChunkBatch) and memory.observations.shape[:2] == (8, 4)
    with th.no_grad():
        states = model.policy.role_encoder.run_chunks(memory.observations, memory.start_state, memory.length == 1)
    after = states[memory.chunk, memory.step].numpy()  # (B, n, hidden), in sample order
    last = model._role_memory  # advanced with the observation after the rollout's last step
    compared = 0
    for i, (e, t) in enumerate(zip(*np.divmod(inds, buffer.buffer_size))):
        if t + 1 < buffer.buffer_size:
            expected = None if starts[t + 1, e] else stored[t + 1, e]
        else:
            expected = None if model._last_episode_starts[e] else last.prev_state[e].numpy()
        if expected is not None:
            np.testing.assert_allclose(after[i], expected, atol=1e-6, rtol=0)
            compared += 1
    assert compared >= 24


def test_consistency_compares_with_the_role_distribution_the_rollout_had_one_step_before():
    """Eq 7 with the recurrent memory: each sample's previous logits are those of the state the
    rollout carried into the step (also at a chunk's first step); none at episode starts."""
    model, buffer, _, _, batch, inds = _chunked_rollout(partial(make_toy_reach, episode_length=5), 12)
    encoder = model.policy.role_encoder
    with th.no_grad():
        role = batch.role_memory.read(encoder)
        rollout_prev = th.as_tensor(buffer.role_store.start_state[inds]) @ encoder.prototypes().T
    has_prev = role.length >= 2
    assert (has_prev & (batch.role_memory.step == 0)).any() and (~has_prev).any()
    np.testing.assert_array_equal(has_prev.numpy(), buffer.role_store.length[inds] >= 2)
    th.testing.assert_close(role.prev_logits[has_prev], rollout_prev[has_prev], atol=1e-5, rtol=0)
    rows = th.arange(3, 9)
    th.testing.assert_close(batch.role_memory[rows].read(encoder).logits, role.logits[rows])  # a subset of samples


def test_the_recurrent_store_cuts_each_env_into_chunks_and_minibatches_into_pieces():
    """7 steps x 2 envs, chunks of 3: (0, 1, 2), (3, 4, 5), (6,) per env, shuffled; a minibatch that
    ends inside a chunk holds a piece of it, which starts from the state stored at its first step."""
    store = RecurrentStore(buffer_size=7, n_envs=2, n_agents=1, hidden=1, chunk_len=3)
    store.start_state[...] = np.arange(14, dtype=np.float32).reshape(7, 2, 1, 1)  # value 2 t + e
    store.length[...] = 5
    store.finish(np.zeros((7, 2, 1, 1), dtype=np.float32))
    observations = np.arange(14, dtype=np.float32).reshape(14, 1, 1)  # the flat index e * 7 + t
    cpu = th.device("cpu")

    def pieces(batch: ChunkBatch) -> list[tuple[int, ...]]:
        obs = batch.observations[..., 0, 0].long()
        return [tuple(obs[c, batch.step[batch.chunk == c]].tolist()) for c in range(len(obs))]

    np.random.seed(0)
    order = store.sample_order()
    assert sorted(pieces(store.batch(order, observations, cpu))) == [
        (0, 1, 2), (3, 4, 5), (6,), (7, 8, 9), (10, 11, 12), (13,)]
    for cut in range(1, 14):
        batch = store.batch(order[:cut], observations, cpu)
        assert [i for p in pieces(batch) for i in p] == order[:cut].tolist()  # samples in order, at their place
        first = np.array([p[0] for p in pieces(batch)])
        env, t = np.divmod(first, 7)
        assert batch.start_state.reshape(-1).tolist() == (2 * t + env).tolist()  # the state stored there
    lone = store.batch(np.array([5, 2, 9]), observations, cpu)  # scattered samples: one piece each
    assert lone.observations.shape[:2] == (3, 1) and lone.step.tolist() == [0, 0, 0]


def test_gru_cell_and_chunks_are_nn_gru_steps():
    """The shared cell is nn.GRU's step; chunks from zero (and from a carried state) equal stepping,
    and a reset inside a chunk is a fresh start."""
    th.manual_seed(0)
    encoder = RoleEncoder(obs_dim=6, n_roles=3, hidden=16)
    steps = th.randn(2, 5, 4, 6)  # (batch, time, n_agents, obs_dim), one episode from t = 0
    h = th.zeros(2, 4, 16)
    carried = []
    for t in range(5):
        x = encoder.input(steps[:, t]).reshape(8, 1, -1)
        reference, _ = encoder.gru(x, h.reshape(1, 8, -1))
        h = encoder.step(steps[:, t], h)
        th.testing.assert_close(h, reference.view(2, 4, 16), atol=1e-6, rtol=0)
        carried.append(h)
        window = encoder(steps[:, : t + 1], th.full((2,), t + 1))
        th.testing.assert_close(encoder.from_states(h, h, th.full((2,), t + 1)).logits, window.logits,
                                atol=1e-5, rtol=0)
    no_reset = th.zeros(2, 5, dtype=th.bool)
    th.testing.assert_close(encoder.run_chunks(steps, th.zeros(2, 4, 16), no_reset), th.stack(carried, 1),
                            atol=1e-6, rtol=0)
    later = encoder.run_chunks(steps[:, 2:], carried[1], no_reset[:, 2:])  # from the state after step 1
    th.testing.assert_close(later, th.stack(carried[2:], 1), atol=1e-6, rtol=0)
    reset = no_reset.clone()
    reset[:, 3] = True
    fresh = encoder.run_chunks(steps[:, 3:], th.zeros(2, 4, 16), no_reset[:, 3:])
    th.testing.assert_close(encoder.run_chunks(steps, th.randn(2, 4, 16), reset)[:, 3:], fresh, atol=1e-6, rtol=0)


def test_step_runs_is_one_gru_step_of_every_run():
    th.manual_seed(1)
    encoder = RoleEncoder(obs_dim=6, n_roles=3, hidden=16)
    obs, runs = th.randn(2, 4, 6), th.randn(2, 5, 4, 16)  # (batch, n, obs), (batch, runs, n, hidden)
    stepped = encoder.step_runs(obs, runs)
    for r in range(5):
        th.testing.assert_close(stepped[:, r], encoder.step(obs, runs[:, r]), atol=1e-6, rtol=0)


def test_policy_matches_window_mode_until_the_window_slides():
    """Same weights, same observations: both memories give the same role logits for H steps."""
    window = small_model("rpmat_window", policy_kwargs=dict(history_len=4))
    carried = small_model("rpmat", policy_kwargs=dict(history_len=4))
    carried.policy.load_state_dict(window.policy.state_dict())
    th.manual_seed(3)
    obs = th.randn(6, 1, window.policy.n_agents, window.policy.obs_dim)
    memories: dict[str, WindowMemory | RecurrentMemory | None] = {"window": None, "carried": None}
    logits = {}
    for t in range(6):
        for name, model in (("window", window), ("carried", carried)):
            memories[name] = model.policy.advance_memory(memories[name], obs[t], th.tensor([t == 0]))
            logits[name] = memories[name].read(model.policy.role_encoder).logits
        assert isinstance(memories["window"], WindowMemory) and isinstance(memories["carried"], RecurrentMemory)
        if t < 4:
            th.testing.assert_close(logits["carried"], logits["window"], atol=1e-5, rtol=0)
    assert not th.allclose(logits["carried"], logits["window"], atol=1e-4)  # the window forgot t = 0, 1


def test_state_resets_at_episode_start_and_buffer_keeps_the_step_start_state():
    model = small_model("rpmat", n_epochs=1, n_envs=1, batch_size=16)
    policy = model.policy
    obs = th.randn(1, policy.n_agents, policy.obs_dim)
    fresh = policy.advance_memory(None, obs, th.tensor([True]))
    mid = policy.advance_memory(fresh, obs, th.tensor([False]))
    again = policy.advance_memory(mid, obs, th.tensor([True]))
    h = policy.role_hidden
    assert th.equal(fresh.prev_state, th.zeros(1, policy.n_agents, h)) and fresh.length.tolist() == [1]
    th.testing.assert_close(fresh.state, policy.role_encoder.step(obs, fresh.prev_state))
    assert th.equal(mid.prev_state, fresh.state) and mid.length.tolist() == [2]
    assert all(th.equal(a, b) for a, b in zip(again, fresh))
    model.learn(16)
    store = model.rollout_buffer.role_store
    state = store.start_state.reshape(16, policy.n_agents, -1)  # flattened env-major; one env
    starts = model.rollout_buffer.episode_starts.reshape(16)
    assert np.all(state[starts > 0.5] == 0) and np.all(np.abs(state[starts < 0.5]).sum(-1) > 0)
    np.testing.assert_array_equal(store.length.reshape(16) == 1, starts > 0.5)
    assert store.start_state.nbytes / 16 == policy.n_agents * policy.role_hidden * 4


def test_episodes_longer_than_the_rollout_continue_from_the_stored_state():
    """Episodes span rollouts: a rollout's first chunk starts from the state carried over from the
    last rollout, its first step keeps its Eq 7 term, and the ratios stay 1."""
    venv = DummyVecEnv([lambda: make_toy_reach(episode_length=50)])
    model = make_model("rpmat", venv, seed=0, n_steps=8, batch_size=8, n_epochs=1,
                       policy_kwargs=dict(n_embd=32, history_len=4))
    model.learn(16)
    store = model.rollout_buffer.role_store
    assert np.abs(store.start_state[0]).sum() > 0 and store.length[0] == 9  # t = 0 of the second rollout
    batch = next(model.rollout_buffer.get(8))
    role = batch.role_memory.read(model.policy.role_encoder)
    assert bool((role.length >= 2).all())
    assert max(model.first_minibatch_deviation.values()) <= 1e-5


def test_rank_and_role_losses_reach_the_gru():
    model = small_model("rpmat")
    model.learn(32)
    batch = next(model.rollout_buffer.get(32))
    policy = model.policy
    memory = batch.role_memory
    assert isinstance(memory, ChunkBatch)
    assert memory.observations.shape[1:] == (policy.history_len, policy.n_agents, policy.obs_dim)
    for name in ("rank_loss", "consist_loss"):
        model.policy.zero_grad()
        model.compute_losses(batch, 0.2, None, 0.2)[name].backward()
        assert _grad_norm(model.policy.role_encoder.gru) > 0, name


def test_checkpoint_keeps_the_memory_mode(tmp_path):
    model = small_model("rpmat", "continuous")
    model.learn(32)
    model.save(tmp_path / "model.zip")
    env = TEST_ENVS["continuous"]()
    expected = _episode_actions(model, env, seed=2)
    for loader in (RPMAT.load, PPO.load):
        loaded = loader(tmp_path / "model.zip", device="cpu")
        assert loaded.policy.role_memory == "recurrent"
        np.testing.assert_allclose(_episode_actions(loaded, env, seed=2), expected, atol=1e-6)
    resumed = RPMAT.load(tmp_path / "model.zip", env=DummyVecEnv([TEST_ENVS["continuous"]] * 2), device="cpu")
    resumed.learn(32, reset_num_timesteps=False)
    assert max(resumed.first_minibatch_deviation.values()) <= 1e-5


def test_unknown_memory_is_refused():
    with pytest.raises(ValueError, match="role_memory must be one of"):
        RPMAT("RPMATPolicy", DummyVecEnv([make_order_game]), policy_kwargs=dict(role_memory="lstm"))
    with pytest.raises(PresetKeyError, match="'role_memory' is what makes the preset 'rpmat'"):
        small_model("rpmat", policy_kwargs=dict(role_memory="lstm"))


def test_presets_name_their_memory_and_the_policy_defaults_to_rpmats():
    """``rpmat`` trains the recurrent memory, ``rpmat_window`` the window; ``RPMATPolicy``'s own
    default is the ``rpmat`` preset's."""
    kinds = {name: small_model(name).policy.role_memory for name in ("rpmat", "rpmat_window")}
    assert kinds == {"rpmat": "recurrent", "rpmat_window": "window"}
    assert inspect.signature(RPMATPolicy.__init__).parameters["role_memory"].default == "recurrent"
