"""RPMAT's rollout loop: ``collect_rollouts`` over env groups, with the sampled order and the role memory.

Stable-Baselines3 keeps its rollout loop in ``common/on_policy_algorithm.py``, apart from the
PPO loss in ``ppo/ppo.py``; likewise :class:`RolloutMixin` holds the collection of a rollout and
:class:`~sb3_rpmat.rpmat.RPMAT`, which inherits it, the losses and the update. (Stepping a
trained policy for analysis, outside training, is :mod:`sb3_rpmat.analysis.playback`.)
"""

from __future__ import annotations

from typing import Any, cast

import numpy as np
import torch as th
from stable_baselines3.common.callbacks import BaseCallback
from stable_baselines3.common.on_policy_algorithm import OnPolicyAlgorithm
from stable_baselines3.common.utils import obs_as_tensor
from stable_baselines3.common.vec_env import VecEnv

from sb3_rpmat.buffers import RPMATRolloutBuffer
from sb3_rpmat.common.batched_subproc import env_groups
from sb3_rpmat.common.liveness import LivenessRecorder
from sb3_rpmat.common.spaces import env_actions
from sb3_rpmat.policies import RPMATPolicy, TensorDict
from sb3_rpmat.role_memory import RoleMemory, put_rows, take_rows


class RolloutMixin(OnPolicyAlgorithm):
    """The rollout collection of :class:`~sb3_rpmat.rpmat.RPMAT` (``class RPMAT(RolloutMixin, PPO)``).

    Uses the algorithm's ``policy`` (an :class:`~sb3_rpmat.policies.RPMATPolicy`) and the role
    memory it carries between steps (``_role_memory``), both set up by ``RPMAT``.
    """

    policy: RPMATPolicy
    _role_memory: RoleMemory | None
    _liveness: LivenessRecorder

    def _agent_rewards(self, rewards: np.ndarray, dones: np.ndarray, infos: list[dict[str, Any]]) -> np.ndarray:
        """The team reward per agent, with each agent's bootstrap at a time limit."""
        agent_rewards = np.repeat(rewards.astype(np.float32)[:, None], self.policy.n_agents, axis=1)
        for idx, done in enumerate(dones):
            terminal_obs = infos[idx].get("terminal_observation")
            if done and terminal_obs is not None and infos[idx].get("TimeLimit.truncated", False):
                # time limit: bootstrap each agent with its own value of the last observation
                term = cast(TensorDict, obs_as_tensor({k: v[None] for k, v in terminal_obs.items()}, self.device))
                agent_rewards[idx] += self.gamma * self.policy.agent_values(term)[0].cpu().numpy()
        return agent_rewards

    def collect_rollouts(  # type: ignore[override]
        self,
        env: VecEnv,
        callback: BaseCallback,
        rollout_buffer: RPMATRolloutBuffer,
        n_rollout_steps: int,
    ) -> bool:
        """Collect ``n_rollout_steps`` per env, storing the sampled order and role noise.

        Follows the structure of SB3's ``OnPolicyAlgorithm.collect_rollouts`` (callbacks, info
        buffer, time-limit bootstrapping), with per-agent values and the role memory.
        With a :class:`~sb3_rpmat.common.batched_subproc.BatchedSubprocVecEnv` of several env
        groups, the policy acts for one group's envs while the others
        step (:meth:`_collect_groups`). The decoder folds its weights once for the rollout
        (``OrderedDecoder.fixed_weights``): a callback that changes the policy's weights in the
        middle of a rollout is not seen until the next one. At the end, the order's and the roles'
        diagnostics over the rollout's steps (:mod:`sb3_rpmat.common.liveness`) go to the logger.
        """
        assert self._last_obs is not None, "No previous observation was provided"
        assert self._last_episode_starts is not None
        self.policy.set_training_mode(False)
        rollout_buffer.reset()
        rollout_buffer.start_rollout(self._role_memory)
        callback.on_rollout_start()
        groups = env_groups(env)
        self._liveness = LivenessRecorder(self.policy.learns_order)
        with self.policy.decoder.fixed_weights():  # no update inside a rollout: fold once
            done = self._collect_groups(env, callback, rollout_buffer, n_rollout_steps, groups)
        if not done:
            return False
        if getattr(self, "_logger", None) is not None:
            for key, value in self._liveness.summary(self.policy.order_logits).items():
                self.logger.record(key, value)
        obs_tensor = cast(TensorDict, obs_as_tensor(self._last_obs, self.device))  # type: ignore[arg-type]
        last_values = self.policy.agent_values(obs_tensor)
        rollout_buffer.compute_returns_and_advantage(last_values=last_values, dones=self._last_episode_starts)
        callback.update_locals(locals())
        callback.on_rollout_end()
        return True

    def _advance_memory(self, obs: th.Tensor, dones: np.ndarray, envs: slice | None = None) -> None:
        """Advance the role memory of ``envs`` (all: ``None``) with their new observations."""
        if self._role_memory is None:
            return
        starts = th.as_tensor(dones, device=self.device)
        if envs is None:
            self._role_memory = self.policy.advance_memory(self._role_memory, obs, starts)
        else:
            advanced = self.policy.advance_memory(take_rows(self._role_memory, envs), obs, starts)
            assert advanced is not None
            put_rows(self._role_memory, envs, advanced)

    def _collect_groups(
        self,
        env: VecEnv,
        callback: BaseCallback,
        rollout_buffer: RPMATRolloutBuffer,
        n_rollout_steps: int,
        groups: list[slice] | None,
    ) -> bool:
        """The rollout loop, over env groups: with one group (``groups=None``) it is SB3's loop.

        At every step, group by group: wait for the group's previous step (store it, advance its
        role memory), then act on its new observation and send the actions. With several groups of a
        :class:`~sb3_rpmat.common.batched_subproc.BatchedSubprocVecEnv` one
        group's envs step while the policy acts for the next group; the last group acts after the
        step's callbacks, so with one group nothing is in flight when a callback stops the rollout.
        Callbacks run once per step of all envs. The same transitions are stored whatever the
        grouping; only the random numbers are drawn per group.

        When a callback stops the rollout, the steps still in flight land: their observations
        become ``_last_obs`` and enter the role memory (not the buffer, which the next rollout
        resets), so that the next ``learn(reset_num_timesteps=False)`` replays exactly.
        """
        assert isinstance(self._last_obs, dict) and self._last_episode_starts is not None
        single = groups is None
        parts = [slice(0, env.num_envs)] if groups is None else groups
        obs = {key: np.array(value) for key, value in self._last_obs.items()}  # current, written per group
        starts = np.array(self._last_episode_starts, dtype=bool)
        sent: list[tuple[Any, ...] | None] = [None] * len(parts)

        def send(group: int, actions: np.ndarray) -> None:
            if single:
                env.step_async(actions)
            else:
                env.step_group_async(group, actions)  # type: ignore[attr-defined]

        def wait(group: int) -> tuple[Any, np.ndarray, np.ndarray, list[dict[str, Any]]]:
            if single:
                return env.step_wait()  # type: ignore[return-value]
            return env.step_group_wait(group)  # type: ignore[attr-defined, no-any-return]

        def land(group: int, new_obs: dict[str, np.ndarray], dones: np.ndarray) -> None:
            part = parts[group]
            for key in obs:
                obs[key][part] = new_obs[key]
            starts[part] = dones
            self._advance_memory(th.as_tensor(new_obs["obs"], device=self.device), dones, None if single else part)

        def act(group: int) -> None:
            part = parts[group]
            obs_part = {key: value[part].copy() for key, value in obs.items()}
            obs_tensor = cast(TensorDict, obs_as_tensor(obs_part, self.device))
            # views of the envs' rows: stored at the group's next wait, before its memory advances
            memory = None if self._role_memory is None else take_rows(self._role_memory, part)
            out = self.policy.act(obs_tensor, memory)
            actions = out.actions.cpu().numpy()
            send(group, env_actions(actions, self.action_space))
            sent[group] = (obs_part, actions, starts[part].copy(), out, memory)

        def receive(group: int) -> tuple[np.ndarray, np.ndarray, list[dict[str, Any]]]:
            new_obs, rewards, dones, infos = wait(group)
            record = sent[group]
            assert record is not None
            obs_part, actions, starts_part, out, memory = record
            sent[group] = None
            self._liveness.add(out.scores, out.order, out.roles, th.as_tensor(obs_part["alive"]), out.role_probs)
            rollout_buffer.add(
                obs_part, actions, self._agent_rewards(rewards, dones, infos), starts_part, out.agent_values,
                out.agent_log_probs, out.order, out.order_log_prob, out.role_noise, memory,
                envs=None if single else parts[group],
            )
            land(group, new_obs, dones)
            return rewards, dones, infos

        last = len(parts) - 1
        for group in range(len(parts)):
            act(group)
        for step in range(n_rollout_steps):
            results = []
            for group in range(len(parts)):
                results.append(receive(group))
                if group < last and step + 1 < n_rollout_steps:
                    act(group)
            if not single:
                rollout_buffer.end_step()
            rewards = np.concatenate([r for r, _, _ in results])
            dones = np.concatenate([d for _, d, _ in results])
            infos = [info for _, _, part_infos in results for info in part_infos]
            self.num_timesteps += env.num_envs
            callback.update_locals(locals())
            if not callback.on_step():
                for group, record in enumerate(sent):  # let the steps in flight land
                    if record is not None:
                        new_obs, _, group_dones, _ = wait(group)
                        land(group, new_obs, group_dones)
                self._last_obs, self._last_episode_starts = obs, starts  # type: ignore[assignment]
                return False
            self._update_info_buffer(infos, dones)
            if step + 1 < n_rollout_steps:
                act(last)
        self._last_obs, self._last_episode_starts = obs, starts  # type: ignore[assignment]
        return True
