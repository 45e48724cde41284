"""Search spaces (hyperparams/search/*.yml) without Ray: every preset's space on every env it has a
section for is valid for that preset, and the MA-MuJoCo spaces hold the two known starting points."""

from __future__ import annotations

import pytest

from sb3_rpmat.experiment import load_hyperparams
from sb3_rpmat.experiment.sweep_space import SEARCH_DIR, _read_space, check_space, load_space
from sb3_rpmat.presets import ALGOS

MUJOCO = ["ant8x1", "halfcheetah6x1"]


def _envs(algo: str) -> list[str]:
    return sorted((set(_read_space(SEARCH_DIR / f"{algo}.yml")) - {"default"}) | set(MUJOCO))


@pytest.mark.parametrize("algo", [name for name, spec in ALGOS.items() if spec.alias_of is None])
def test_every_space_is_valid_for_its_preset(algo):
    for env in _envs(algo):
        check_space(algo, load_space(algo, env), load_hyperparams(algo, env), f"{algo}/{env}")


def _holds(space: dict, point: dict) -> bool:
    for key, value in point.items():
        (kind, args), = space[key].items()
        if kind == "choice":
            if value not in args:
                return False
        elif not args[0] <= value <= args[1]:
            return False
    return True


@pytest.mark.parametrize("env", MUJOCO)
@pytest.mark.parametrize("algo", ["rpmat", "mat", "mappo"])
def test_mujoco_spaces_hold_mats_settings_and_harls_mappo(algo, env):
    space = load_space(algo, env)
    harl = dict(learning_rate=5e-4, clip_range=0.1, n_epochs=5, rollout="20x200", minibatches=1)
    assert _holds(space, harl)
    if algo != "mappo":
        mat = dict(learning_rate=5e-5, clip_range=0.05, n_epochs=10, ent_coef=1e-3, rollout="40x100", minibatches=40)
        assert _holds(space, mat)
