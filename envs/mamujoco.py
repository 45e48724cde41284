"""Multi-Agent MuJoCo (gymnasium-robotics ``mamujoco_v1``) factories.

The partitions built into gymnasium-robotics are used as they are (Ant ``2x4``/``4x2``,
HalfCheetah ``2x3``/``6x1``, ...). Partitions it lacks are built here from its own graph:
Ant ``8x1`` is one joint per agent, taken from the ``4x2`` graph, so hips observe 29 values
and ankles 32 with ``agent_obsk=1``; the state is the 105-dim Ant-v5 observation.
All agents share the reward and end together; episodes truncate at 1000 steps.
"""

from __future__ import annotations

import inspect
from collections.abc import Callable
from typing import Any

import gymnasium
import numpy as np
from gymnasium import spaces

from envs.notices import mujoco_warnings_dropped, quiet_robotics

quiet_robotics()  # without its Adroit notice
from gymnasium_robotics.envs.multiagent_mujoco.mujoco_multi import MultiAgentMujocoEnv  # noqa: E402


class _KeepObs(gymnasium.Wrapper):
    """Keeps the single-agent observation that MaMuJoCo's ``step``/``reset`` compute and drop."""

    def __init__(self, env: gymnasium.Env) -> None:
        super().__init__(env)
        self.last_obs: np.ndarray | None = None

    def reset(self, **kwargs: Any) -> tuple[Any, dict[str, Any]]:
        obs, info = self.env.reset(**kwargs)
        self.last_obs = obs
        return obs, info

    def step(self, action: Any) -> tuple[Any, Any, bool, bool, dict[str, Any]]:
        out = self.env.step(action)
        self.last_obs = out[0]
        return out


class MaMuJoCoEnv(MultiAgentMujocoEnv):
    """``MultiAgentMujocoEnv`` that reuses the single-agent observation each step computes.

    Upstream, every step builds the single-agent observation (and drops it), then builds each
    agent's observation again joint by joint (≈190 µs of a ≈450 µs Ant 8x1 step), and
    ``state()`` builds the single-agent observation a third time. Here the observation of the
    last ``step``/``reset`` is kept: ``state()`` returns it and, with ``slice_obs``, each
    agent's observation is cut out of it with upstream's own index map
    (``observation_factorization``). That is exact only where the per-agent observation items
    are plain copies of single-agent observation items: Ant and HalfCheetah with the default
    env options, checked against upstream by the tests. :func:`make_mamujoco` enables it there
    only.

    The agents' actions go to the single-agent action through one precomputed index array
    (upstream assigns them one entry at a time, checking each): the same float64 action, built
    only when every action entry belongs to exactly one agent, as upstream asserts.

    :param slice_obs: cut the agents' observations out of the single-agent observation
    """

    def __init__(self, *args: Any, slice_obs: bool = False, **kwargs: Any) -> None:
        super().__init__(*args, **kwargs)
        self._keep = _KeepObs(self.single_agent_env)  # type: ignore[has-type]
        self.single_agent_env = self._keep
        mapping = self.observation_factorization if slice_obs else None
        self._obs_index: dict[str, np.ndarray] | None = None
        if mapping is not None:
            self._obs_index = {a: np.asarray(mapping[a], dtype=np.intp) for a in self.possible_agents}
        self._act_dest: np.ndarray | None = None
        if self.agent_obsk is not None:
            dest = np.array([int(part.act_ids) for partition in self.agent_action_partitions for part in partition],
                            dtype=np.intp)
            size = self.single_agent_env.action_space.shape[0]  # type: ignore[index]
            if np.array_equal(np.sort(dest), np.arange(size)):
                self._act_dest = dest

    def map_local_actions_to_global_action(self, actions: dict[str, np.ndarray]) -> np.ndarray:
        """The single-agent action: each agent's action entries at their place in it (float64)."""
        if self._act_dest is None:
            return super().map_local_actions_to_global_action(actions)
        out = np.empty(len(self._act_dest))
        out[self._act_dest] = np.concatenate([np.reshape(actions[a], -1) for a in self.possible_agents])
        return out

    def _get_obs(self) -> dict[str, np.ndarray]:
        full = self._keep.last_obs
        if self._obs_index is None or full is None:
            return super()._get_obs()
        return {a: full[idx] for a, idx in self._obs_index.items()}

    def state(self) -> np.ndarray:
        full = self._keep.last_obs
        if full is None:  # before the first reset
            return super().state()
        return np.array(full)


# Scenarios whose per-agent observations are exact slices of the single-agent observation
# (with default env options): MaMuJoCoEnv(slice_obs=True) is used for them.
SLICEABLE = frozenset({"Ant", "HalfCheetah"})

#: Gymnasium MuJoCo tasks whose model has a ``track`` camera (it follows the body's centre of mass);
#: rendering uses it unless ``camera_id`` / ``camera_name`` is given (the default free camera
#: stays put, and a running cheetah leaves the picture within seconds).
TRACK_CAMERA = frozenset({"Ant", "HalfCheetah", "Hopper", "Humanoid", "HumanoidStandup", "Swimmer", "Walker2d"})
#: MuJoCo keywords that only choose the picture: they leave the observations sliceable
CAMERA_KEYS = frozenset({"camera_id", "camera_name", "default_camera_config", "width", "height"})
#: half-size (m) of the floor drawn when rendering: the models draw 40 m, which a walking ant leaves
#: within an episode; 1000 m is 20 m/s for a whole 1000-step episode of 0.05 s steps
RENDER_FLOOR = 1000.0


def extend_floor(model: Any, half_size: float = RENDER_FLOOR) -> bool:
    """Draw the model's ``floor`` plane out to ``half_size`` metres, with the same checker size, and let the
    world's lights follow the centre of mass (so that the shadows do too). Only the picture changes: a plane's
    collisions are infinite whatever its size, and lights and textures are not physics.

    :param model: a ``mujoco.MjModel`` (edited in place)
    :return: whether it has a plane named ``floor`` (and was changed)
    """
    import mujoco

    floor = mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_GEOM, "floor")
    if floor < 0 or model.geom_type[floor] != mujoco.mjtGeom.mjGEOM_PLANE or model.geom_size[floor][0] <= 0:
        return False
    scale = max(half_size / float(model.geom_size[floor][:2].min()), 1.0)
    model.geom_size[floor][:2] *= scale
    material = model.geom_matid[floor]
    if material >= 0 and not model.mat_texuniform[material]:  # repeats over the plane, not per metre
        model.mat_texrepeat[material] *= scale
    for light in np.flatnonzero(model.light_bodyid == 0):
        if model.light_mode[light] == mujoco.mjtCamLight.mjCAMLIGHT_FIXED:
            model.light_mode[light] = mujoco.mjtCamLight.mjCAMLIGHT_TRACKCOM
    return True


def _one_joint_per_agent(scenario: str, base_conf: str) -> Callable[[], dict[str, Any]]:
    """A factorization with one agent per joint, from a built-in partition's graph."""

    def build() -> dict[str, Any]:
        from gymnasium_robotics.envs.multiagent_mujoco.obsk import get_parts_and_edges

        parts, edges, globals_ = get_parts_and_edges(scenario, base_conf)
        return {
            "partition": [(node,) for part in parts for node in part],
            "edges": edges,
            "globals": globals_,
        }

    return build


# (scenario, agent_conf) -> builder of an ``agent_factorization``
CUSTOM_PARTITIONS: dict[tuple[str, str], Callable[[], dict[str, Any]]] = {
    ("Ant", "8x1"): _one_joint_per_agent("Ant", "4x2"),
}


def _check_mujoco_kwargs(scenario: str, kwargs: dict[str, Any]) -> None:
    """Reject keywords the underlying Gymnasium MuJoCo env does not take, naming the accepted ones."""
    if not kwargs:
        return
    from gymnasium.envs.mujoco.mujoco_env import MujocoEnv
    from gymnasium.envs.registration import load_env_creator

    try:
        creator = load_env_creator(str(gymnasium.spec(f"{scenario}-v5").entry_point))
    except Exception:  # not a Gymnasium MuJoCo task (e.g. ManySegmentAnt): let MaMuJoCo decide
        return
    named = set()
    for fn in (creator, MujocoEnv.__init__):
        named |= {
            p.name
            for p in inspect.signature(fn).parameters.values()
            if p.kind not in (inspect.Parameter.VAR_KEYWORD, inspect.Parameter.VAR_POSITIONAL)
        }
    named -= {"self", "model_path", "observation_space", "render_mode"}
    named |= {"max_episode_steps"}  # taken by gymnasium.make
    bad = sorted(set(kwargs) - named)
    if bad:
        accepted = ["agent_conf", "agent_obsk", "fast", "render_mode", "scenario"] + sorted(named)
        raise TypeError(f"MaMuJoCo {scenario}: unexpected keyword argument(s) {bad}; accepted: {accepted}")


def make_mamujoco(
    scenario: str = "Ant",
    agent_conf: str = "8x1",
    agent_obsk: int = 1,
    render_mode: str | None = None,
    fast: bool = True,
    **mujoco_kwargs: Any,
) -> Any:
    """Build a MaMuJoCo parallel env.

    :param scenario: the Gymnasium MuJoCo task, e.g. ``"Ant"``, ``"HalfCheetah"``
    :param agent_conf: partition, e.g. ``"8x1"``, ``"4x2"``, ``"6x1"``; custom ones are in
        :data:`CUSTOM_PARTITIONS`
    :param agent_obsk: observation depth: 0 = own joints, 1 = plus neighbouring joints, ...
    :param render_mode: ``"rgb_array"``, ``"depth_array"``, ``"human"`` or ``None``
        (headless rendering needs ``MUJOCO_GL=egl``); the :data:`TRACK_CAMERA` tasks render
        from their ``track`` camera unless ``camera_id`` / ``camera_name`` is given, over a
        floor drawn :data:`RENDER_FLOOR` metres out (:func:`extend_floor`)
    :param fast: build :class:`MaMuJoCoEnv` (``state()`` reuses the step's observation and,
        for the :data:`SLICEABLE` scenarios without ``mujoco_kwargs`` other than the
        :data:`CAMERA_KEYS`, the agents' observations
        are sliced from it: same values, about 1.6x the steps per second on Ant 8x1);
        ``False`` builds upstream's ``MultiAgentMujocoEnv`` (the benchmark's baseline)
    :param mujoco_kwargs: passed to the Gymnasium MuJoCo env (e.g. ``ctrl_cost_weight``)
    :return: a :class:`MaMuJoCoEnv` (PettingZoo ``ParallelEnv``) with ``state_space`` and
        ``render_mode`` set
    """
    if isinstance(agent_obsk, bool) or not isinstance(agent_obsk, (int, np.integer)) or agent_obsk < 0:
        raise ValueError(f"agent_obsk must be an integer >= 0, got {agent_obsk!r}.")
    _check_mujoco_kwargs(scenario, mujoco_kwargs)
    if render_mode is not None and scenario in TRACK_CAMERA and not {"camera_id", "camera_name"} & set(mujoco_kwargs):
        mujoco_kwargs = {**mujoco_kwargs, "camera_name": "track"}
    builder = CUSTOM_PARTITIONS.get((scenario, agent_conf))
    factorization = builder() if builder is not None else None
    try:
        args = (scenario, agent_conf)
        kwargs = dict(agent_obsk=int(agent_obsk), agent_factorization=factorization, render_mode=render_mode)
        with mujoco_warnings_dropped():  # HalfCheetah's XML: settotalmass, once per env
            if fast:
                slice_obs = scenario in SLICEABLE and not set(mujoco_kwargs) - CAMERA_KEYS
                env = MaMuJoCoEnv(*args, slice_obs=slice_obs, **kwargs, **mujoco_kwargs)
            else:
                env = MultiAgentMujocoEnv(*args, **kwargs, **mujoco_kwargs)
    except Exception as exc:
        if "UNKNOWN partitioning" in str(exc):
            custom = sorted(c for s, c in CUSTOM_PARTITIONS if s == scenario)
            raise ValueError(
                f"MaMuJoCo {scenario}: unknown agent_conf {agent_conf!r} (custom ones here: {custom}; "
                "built-in ones: see gymnasium_robotics' obsk.get_parts_and_edges)."
            ) from exc
        raise
    state_dim = int(np.prod(env.single_agent_env.observation_space.shape or (0,)))
    env.state_space = spaces.Box(-np.inf, np.inf, (state_dim,), dtype=np.float64)
    env.render_mode = render_mode
    if render_mode is not None:
        extend_floor(env.single_agent_env.unwrapped.model)  # type: ignore[attr-defined]
    fps = env.single_agent_env.metadata.get("render_fps")
    if fps is not None:
        env.metadata = {**env.metadata, "render_fps": fps}
    return env
