"""The role encoder's memory (Eq 5): what it carries between env steps, what the rollout buffer
stores of it, and how training rebuilds it.

Two kinds (``RPMATPolicy(role_memory=...)``), each with the same three pieces:

* **window** (the default). Acting, :class:`WindowMemory`: the last ``H`` observations, the GRU
  run started at each and the window's length. Stored per step, :class:`WindowStore`: the
  window's length (and once per rollout the ``H - 1`` observations before it). Training,
  :class:`WindowBatch`: each sample's window, the GRU rerun over it from zero.
* **recurrent**. Acting, :class:`RecurrentMemory`: the GRU state after the current observation
  and before it, the episode steps so far. Stored per step, :class:`RecurrentStore`: the state
  before the step and the episode steps. Training, :class:`ChunkBatch`: chunks of consecutive
  steps of one env, the GRU run once over each from the state stored at its start.

Acting memories have ``advance`` (one env step: the role GRU's step happens here) and ``read``
(role logits from the carried states, no GRU run); training inputs have ``read`` (the same logits,
recomputed with gradients) and ``[rows]`` (a subset of the minibatch's samples); stores have
``start`` (a rollout begins), ``add`` (one step), ``finish`` (the rollout is complete),
``sample_order`` (the order minibatches are cut from) and ``batch`` (a minibatch's input).
Training sees exactly the role logits the rollout saw (tested to 1e-5 through the PPO ratios).

Recurrent chunks: each env's rollout is cut into chunks of ``history_len`` consecutive steps
(the last one shorter when ``history_len`` does not divide ``n_steps``); minibatches are
``batch_size`` samples of shuffled chunks, so a chunk that straddles two minibatches is split in
two pieces, each run from the state stored before its first step. The state resets before a
step whose episode (or memory) starts there. Back-propagation is truncated at the piece's start.
"""

from __future__ import annotations

from dataclasses import dataclass, replace
from typing import NamedTuple, TypeVar, Union, cast

import numpy as np
import torch as th

from sb3_rpmat.nn.role_encoder import RoleEncoder, RoleOutput

ROLE_MEMORIES = ("window", "recurrent")


def _next_length(length: th.Tensor, episode_start: th.Tensor | None, cap: int | None) -> th.Tensor:
    """Episode steps in the memory after one more step (1 where an episode starts)."""
    length = length + 1 if cap is None else (length + 1).clamp_max(cap)
    if episode_start is not None:
        length = th.where(episode_start.bool(), th.ones_like(length), length)
    return length


# acting -----------------------------------------------------------------------------------------
class WindowMemory(NamedTuple):
    """Window memory when acting: the last ``H`` observations and the GRU run started at each.

    ``runs[:, p]`` is the GRU state after running from zero over ``observations[:, p:]``; a new
    observation advances every run by one step (one batched GRU step over ``H`` runs) and starts a
    run from zero. The role logits of a window of ``length`` steps are those of the run started
    ``length - 1`` steps ago: the number :meth:`RoleEncoder.forward` computes from the window alone.
    """

    observations: th.Tensor  # (batch, H, n, obs_dim), right-aligned: newest last
    runs: th.Tensor  # (batch, H, n, hidden)
    length: th.Tensor  # (batch,) long, steps of the current episode in the window, 1..H (0: empty)

    @classmethod
    def empty(cls, obs: th.Tensor, hidden: int, horizon: int) -> WindowMemory:
        """A window of zeros with no step in it, for ``obs`` ``(batch, n, obs_dim)``."""
        batch, n, obs_dim = obs.shape
        return cls(obs.new_zeros(batch, horizon, n, obs_dim), obs.new_zeros(batch, horizon, n, hidden),
                   th.zeros(batch, dtype=th.long, device=obs.device))

    def advance(self, encoder: RoleEncoder, obs: th.Tensor, episode_start: th.Tensor | None) -> WindowMemory:
        """Append ``obs`` ``(batch, n, obs_dim)``; ``episode_start`` ``(batch,)`` restarts the length."""
        fresh_run = self.runs.new_zeros(self.runs.shape[0], 1, *self.runs.shape[2:])
        runs = th.cat([self.runs[:, 1:], fresh_run], dim=1)  # runs from before an episode: never read
        return WindowMemory(th.cat([self.observations[:, 1:], obs.unsqueeze(1)], dim=1),
                            encoder.step_runs(obs, runs), _next_length(self.length, episode_start, self.runs.shape[1]))

    def read(self, encoder: RoleEncoder) -> RoleOutput:
        """Role logits of the window: the carried run of its length (acting reads no ``prev_logits``)."""
        horizon = self.runs.shape[1]
        rows = th.arange(self.runs.shape[0], device=self.runs.device)
        logits = encoder.logits(self.runs[rows, horizon - self.length.clamp(1, horizon)])  # (batch, n, d)
        return RoleOutput(logits, logits, self.length)


class RecurrentMemory(NamedTuple):
    """Recurrent memory when acting: the GRU state carried through the episode, one step per env step."""

    state: th.Tensor  # (batch, n, hidden) after the current observation
    prev_state: th.Tensor  # (batch, n, hidden) before it: zeros at the memory's first step
    length: th.Tensor  # (batch,) long, episode steps so far, the current one included (0: empty)

    @classmethod
    def empty(cls, obs: th.Tensor, hidden: int, horizon: int) -> RecurrentMemory:
        """A zero state with no step in it (``horizon`` is the window's: not used)."""
        zeros = obs.new_zeros(*obs.shape[:2], hidden)
        return cls(zeros, zeros, th.zeros(obs.shape[0], dtype=th.long, device=obs.device))

    def advance(self, encoder: RoleEncoder, obs: th.Tensor, episode_start: th.Tensor | None) -> RecurrentMemory:
        """One GRU step on ``obs`` ``(batch, n, obs_dim)``, from zero where ``episode_start`` ``(batch,)``."""
        prev = self.state
        if episode_start is not None:
            prev = th.where(episode_start.bool().view(-1, 1, 1), th.zeros_like(prev), prev)
        return RecurrentMemory(encoder.step(obs, prev), prev, _next_length(self.length, episode_start, None))

    def read(self, encoder: RoleEncoder) -> RoleOutput:
        """Role logits from the carried state (and the previous step's, from the state before)."""
        return encoder.from_states(self.state, self.prev_state, self.length)


RoleMemory = Union[WindowMemory, RecurrentMemory]
M = TypeVar("M", bound=RoleMemory)


def memory_type(kind: str) -> type[WindowMemory] | type[RecurrentMemory]:
    """The acting memory of ``kind`` (``"window"`` or ``"recurrent"``)."""
    if kind not in ROLE_MEMORIES:
        raise ValueError(f"role_memory must be one of {ROLE_MEMORIES}, got {kind!r}")
    return WindowMemory if kind == "window" else RecurrentMemory


def take_rows(memory: M, part: slice) -> M:
    """The memory of the envs ``part`` (views of the same tensors)."""
    return cast(M, type(memory)(*(field[part] for field in memory)))


def put_rows(memory: RoleMemory, part: slice, rows: RoleMemory) -> None:
    """Write ``rows`` (what :func:`take_rows` gave, advanced) back into the envs ``part`` of ``memory``."""
    for mine, theirs in zip(memory, rows):
        mine[part] = theirs


# training -------------------------------------------------------------------------------------
@dataclass(frozen=True)
class WindowBatch:
    """Window memory, training input: each sample's window rebuilt from the stored observations."""

    observations: th.Tensor  # (B, H, n, obs_dim), right-aligned
    length: th.Tensor  # (B,) long

    def read(self, encoder: RoleEncoder) -> RoleOutput:
        """The GRU from zero over each window's episode steps (Eq 5); ``prev_logits`` one step shorter."""
        return encoder(self.observations, self.length)

    def __getitem__(self, rows: slice | th.Tensor) -> WindowBatch:
        return WindowBatch(self.observations[rows], self.length[rows])


@dataclass(frozen=True)
class ChunkBatch:
    """Recurrent memory, training input: the minibatch's pieces of chunks, and where each sample sits.

    ``C`` pieces of consecutive steps of one env, zero-padded to the longest (``L``); the GRU runs
    once over each from the state stored before its first step, reset before the steps whose
    memory starts there (``length == 1``). Sample ``i`` is step ``step[i]`` of piece ``chunk[i]``.
    """

    observations: th.Tensor  # (C, L, n, obs_dim)
    start_state: th.Tensor  # (C, n, hidden) the stored state before each piece's first step
    length: th.Tensor  # (C, L) long, the stored episode steps so far (1 in the padding)
    chunk: th.Tensor  # (B,) long
    step: th.Tensor  # (B,) long

    def read(self, encoder: RoleEncoder) -> RoleOutput:
        """Role logits of every sample and of the step before it (the rollout's, for Eq 7)."""
        states = encoder.run_chunks(self.observations, self.start_state, self.length == 1)  # (C, L, n, hidden)
        # logits of the state before each piece's first step, then after each of its steps: (C, L + 1, n, d)
        logits = encoder.logits(th.cat([self.start_state.unsqueeze(1), states], dim=1)).flatten(0, 1)
        now = self.chunk * (states.shape[1] + 1) + self.step + 1
        return RoleOutput(logits.index_select(0, now), logits.index_select(0, now - 1),
                          self.length[self.chunk, self.step])

    def __getitem__(self, rows: slice | th.Tensor) -> ChunkBatch:
        return replace(self, chunk=self.chunk[rows], step=self.step[rows])


RoleBatch = Union[WindowBatch, ChunkBatch]


# rollout buffer ---------------------------------------------------------------------------------
class WindowStore:
    """The window memory's part of the rollout buffer.

    Per step only the window's length: the windows are rebuilt from the stored observations plus
    the ``H - 1`` observations that preceded the rollout (``prefix``), so no window is stored.

    :param buffer_size: steps per env ``T``; :param n_envs: ``E``; :param n_agents: ``n``;
    :param obs_dim: per-agent observation size; :param horizon: the window ``H``
    """

    def __init__(self, buffer_size: int, n_envs: int, n_agents: int, obs_dim: int, horizon: int) -> None:
        self.buffer_size, self.n_envs, self.horizon = buffer_size, n_envs, horizon
        self.length: np.ndarray = np.zeros((buffer_size, n_envs), dtype=np.int64)
        self.prefix = np.zeros((n_envs, horizon - 1, n_agents, obs_dim), dtype=np.float32)
        self.source = np.zeros((0, n_agents, obs_dim), dtype=np.float32)  # env-major [prefix ; obs] rows

    def start(self, memory: RoleMemory) -> None:
        """A rollout begins with ``memory`` holding the current observation: keep the ones before it."""
        self.prefix[...] = cast(WindowMemory, memory).observations[:, :-1].cpu().numpy()

    def add(self, pos: int, part: slice, memory: RoleMemory) -> None:
        """The memory step ``pos`` of the envs ``part`` acted with."""
        self.length[pos, part] = memory.length.cpu().numpy()

    def finish(self, observations: np.ndarray) -> None:
        """The rollout is complete (``observations`` ``(T, E, n, obs_dim)``): flatten env-major."""
        steps = np.swapaxes(observations, 0, 1)  # (E, T, n, d)
        self.source = np.concatenate([self.prefix, steps], axis=1).reshape(-1, *steps.shape[2:])
        self.length = self.length.swapaxes(0, 1).reshape(-1)

    def sample_order(self) -> np.ndarray:
        """Flat indices ``e * T + t`` in random order (one permutation, as SB3)."""
        return np.random.permutation(self.buffer_size * self.n_envs)

    def batch(self, inds: np.ndarray, observations: np.ndarray, device: th.device) -> WindowBatch:
        """The windows ending at the samples ``inds`` (``observations``: not needed, the source has them)."""
        # the window ending at step t of env e is rows [t, t + H) of env e's [prefix ; obs] block of T + H - 1 rows
        env, step = np.divmod(inds, self.buffer_size)
        first = env * (self.buffer_size + self.horizon - 1) + step
        rows = first[:, None] + np.arange(self.horizon)[None, :]
        return WindowBatch(th.as_tensor(self.source[rows], device=device),
                           th.as_tensor(self.length[inds], device=device))


class RecurrentStore:
    """The recurrent memory's part of the rollout buffer: the state each step started from.

    :param buffer_size: steps per env ``T``; :param n_envs: ``E``; :param n_agents: ``n``;
    :param hidden: the GRU state size; :param chunk_len: steps per training chunk (``history_len``)
    """

    def __init__(self, buffer_size: int, n_envs: int, n_agents: int, hidden: int, chunk_len: int) -> None:
        self.buffer_size, self.n_envs, self.chunk_len = buffer_size, n_envs, chunk_len
        self.length: np.ndarray = np.zeros((buffer_size, n_envs), dtype=np.int64)
        self.start_state: np.ndarray = np.zeros((buffer_size, n_envs, n_agents, hidden), dtype=np.float32)

    def start(self, memory: RoleMemory) -> None:
        """Nothing to keep: the state stored at each step carries what came before the rollout."""

    def add(self, pos: int, part: slice, memory: RoleMemory) -> None:
        """The memory step ``pos`` of the envs ``part`` acted with: its state before the step."""
        self.length[pos, part] = memory.length.cpu().numpy()
        self.start_state[pos, part] = cast(RecurrentMemory, memory).prev_state.cpu().numpy()

    def finish(self, observations: np.ndarray) -> None:
        """The rollout is complete: flatten env-major (``e * T + t``), as the buffer's other fields."""
        self.length = self.length.swapaxes(0, 1).reshape(-1)
        self.start_state = self.start_state.swapaxes(0, 1).reshape(-1, *self.start_state.shape[2:])

    def sample_order(self) -> np.ndarray:
        """Flat indices, chunk after chunk: each env's steps cut into ``chunk_len`` steps, chunks shuffled."""
        T, L = self.buffer_size, self.chunk_len
        offsets = np.arange(0, T, L)
        first = (np.arange(self.n_envs)[:, None] * T + offsets[None, :]).ravel()  # each chunk's first index
        count = np.tile(np.minimum(L, T - offsets), self.n_envs)
        perm = np.random.permutation(len(first))
        first, count = first[perm], count[perm]
        within = np.arange(count.sum()) - np.repeat(np.cumsum(count) - count, count)
        return np.repeat(first, count) + within

    def batch(self, inds: np.ndarray, observations: np.ndarray, device: th.device) -> ChunkBatch:
        """Pieces of consecutive steps among the samples ``inds`` (any order works: a lone step is a
        piece of one), from ``observations`` ``(E * T, n, obs_dim)`` flattened env-major."""
        t = inds % self.buffer_size
        new = np.ones(len(inds), dtype=bool)
        new[1:] = (inds[1:] != inds[:-1] + 1) | (t[1:] % self.chunk_len == 0)
        chunk = np.cumsum(new) - 1
        first = np.flatnonzero(new)
        step = np.arange(len(inds)) - first[chunk]
        width = int(step.max()) + 1
        obs = np.zeros((len(first), width, *observations.shape[1:]), dtype=np.float32)
        obs[chunk, step] = observations[inds]
        length = np.ones((len(first), width), dtype=np.int64)
        length[chunk, step] = self.length[inds]
        return ChunkBatch(
            observations=th.as_tensor(obs, device=device),
            start_state=th.as_tensor(self.start_state[inds[first]], device=device),
            length=th.as_tensor(length, device=device),
            chunk=th.as_tensor(chunk, device=device),
            step=th.as_tensor(step, device=device),
        )


RoleStore = Union[WindowStore, RecurrentStore]


def make_store(kind: str, buffer_size: int, n_envs: int, n_agents: int, obs_dim: int, hidden: int,
               history_len: int) -> RoleStore:
    """The rollout buffer's part for the memory ``kind``."""
    if memory_type(kind) is WindowMemory:
        return WindowStore(buffer_size, n_envs, n_agents, obs_dim, history_len)
    return RecurrentStore(buffer_size, n_envs, n_agents, hidden, history_len)
