"""Search spaces (sb3_rpmat/hyperparams/search/*.yml), mostly without Ray: every preset's space on every env
it has a section for is valid for that preset, the MA-MuJoCo spaces hold the two known starting
points, and a search trains the preset's own settings and the files' start points first."""

from __future__ import annotations

import pytest

from sb3_rpmat.experiment import ExperimentError, load_hyperparams, make_env, make_model, model_kwargs
from sb3_rpmat.experiment.sweep.space import (
    SEARCH_DIR,
    _read_space,
    check_space,
    fix_keys,
    flatten,
    load_space,
    start_points,
)
from sb3_rpmat.presets import ALGOS

MUJOCO = ["ant8x1", "halfcheetah6x1"]


def _envs(algo: str) -> list[str]:
    return sorted((set(_read_space(SEARCH_DIR / f"{algo}.yml")) - {"default"}) | set(MUJOCO))


@pytest.mark.parametrize("algo", [name for name, spec in ALGOS.items()])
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


@pytest.mark.parametrize("algo", ["rpmat", "mat", "mappo"])
def test_the_first_point_is_what_a_plain_run_trains(algo):
    # order_game: cheap to build; the preset's point must give back the model a plain train.py run builds
    base = load_hyperparams(algo, "order_game")
    points, _ = start_points(algo, "order_game", load_space(algo, "order_game"), base)
    label, point = points[0]
    assert label == "preset"
    algo_kwargs, policy_kwargs = model_kwargs(base)
    env = make_env("order_game", {}, int(base["n_envs"]))
    model = make_model(algo, env, policy_kwargs, seed=0, **algo_kwargs)
    size = model.n_envs * model.n_steps
    built = {"rollout": f"{model.n_envs}x{model.n_steps}", "minibatches": size // model.batch_size}
    for key in point:
        if key.startswith("policy_kwargs."):
            built[key] = getattr(model.policy, key.split(".", 1)[1])
        elif key not in built:
            value = getattr(model, key)
            built[key] = value(1.0) if callable(value) else value
    env.close()
    if algo == "mappo":  # gamma 0 there: its lambda 0 lies below the space's [0.9, 0.99], tried at 0.9
        assert built.pop("gae_lambda") == 0.0 and point.pop("gae_lambda") == 0.9
    assert point == pytest.approx(built)


@pytest.mark.parametrize("algo", ["rpmat", "mappo"])
def test_ant_searches_start_at_the_preset_then_harls_mappo(algo):
    base = load_hyperparams(algo, "ant8x1")
    (first, preset), (second, harl) = start_points(algo, "ant8x1", load_space(algo, "ant8x1"), base)[0]
    assert (first, second) == ("preset", "start 1")
    expected = dict(learning_rate=5e-5, clip_range=0.05, n_epochs=10, rollout="40x100", minibatches=40) \
        if algo == "rpmat" else dict(learning_rate=3e-4, clip_range=0.2, n_epochs=10, rollout="8x256", minibatches=32)
    assert {k: preset[k] for k in expected} == expected
    assert {k: harl[k] for k in expected} == dict(learning_rate=5e-4, clip_range=0.1, n_epochs=5, rollout="20x200",
                                                 minibatches=1)
    # what the HARL point does not give is the preset's
    assert {k: v for k, v in harl.items() if k not in expected and k != "ent_coef"} == \
        {k: v for k, v in preset.items() if k not in expected and k != "ent_coef"}
    # a key --hyperparams fixes leaves both points
    fixed = fix_keys(load_space(algo, "ant8x1"), {"n_epochs": 3})
    assert all("n_epochs" not in p for _, p in start_points(algo, "ant8x1", fixed, {**base, "n_epochs": 3})[0])


def test_start_points_outside_the_space_fail_and_a_preset_outside_a_choice_is_dropped(tmp_path):
    space_file = tmp_path / "space.yml"
    base = load_hyperparams("mat", "order_game")

    def points(text):
        space_file.write_text(text)
        return start_points("mat", "order_game", load_space("mat", "order_game", space_file), base, space_file)

    rates = "default:\n  learning_rate: {loguniform: [1.0e-5, 1.0e-3]}\n  n_epochs: {int: [2, 4]}\n"
    found, notes = points(rates + "  start:\n    - {learning_rate: 1.0e-4}\n")
    assert [dict(p) for _, p in found] == [{"learning_rate": base["learning_rate"], "n_epochs": 4},
                                           {"learning_rate": 1e-4, "n_epochs": 4}]
    assert notes == [f"the preset's settings: n_epochs={base['n_epochs']} lies outside [2, 4]; tried as 4"]
    with pytest.raises(ExperimentError, match="start point 1: learning_rate=0.01 lies outside"):
        points(rates + "  start:\n    - {learning_rate: 1.0e-2}\n")
    with pytest.raises(ExperimentError, match="start point 1: clip_range is not searched"):
        points(rates + "  start:\n    - {clip_range: 0.1}\n")
    rollouts = "default:\n  rollout: {choice: ['4x8', '8x8']}\n  learning_rate: {uniform: [1.0e-4, 1.0e-3]}\n"
    found, notes = points(rollouts + "  start:\n    - {rollout: '8x8', learning_rate: 2.0e-4}\n")
    assert [p for _, p in found] == [{"rollout": "8x8", "learning_rate": 2e-4}]
    assert "not a point of this space" in notes[-1]
    with pytest.raises(ExperimentError, match="start point 1 needs learning_rate"):
        points(rollouts + "  start:\n    - {rollout: '8x8'}\n")


def test_optuna_trains_the_start_points_first():
    pytest.importorskip("ray.tune", reason="needs ray[tune]: pip install -e '.[sweep]'")
    from ray.tune.search.optuna import OptunaSearch

    from sb3_rpmat.experiment.sweep import search_point
    from sb3_rpmat.experiment.sweep.space import to_domains

    space = load_space("rpmat", "ant8x1")
    points, _ = start_points("rpmat", "ant8x1", space, load_hyperparams("rpmat", "ant8x1"))
    search = OptunaSearch(seed=0, points_to_evaluate=[search_point(p) for _, p in points])
    search.set_search_properties("eval_return", "max", {"algo": "rpmat", "seed": 0, "hp": to_domains(space)})
    suggested = [search.suggest(f"trial_{k}")["hp"] for k in range(3)]
    for (_, point), got in zip(points, suggested):
        assert flatten(got) == point
    assert suggested[2]["learning_rate"] not in (points[0][1]["learning_rate"], points[1][1]["learning_rate"])


def test_a_stopped_sweep_keeps_ashas_stopped_trials_apart_from_the_interrupted_ones(tmp_path):
    pytest.importorskip("ray.tune", reason="needs ray[tune]: pip install -e '.[sweep]'")
    import json

    from ray.tune import Result

    from sb3_rpmat.experiment.sweep import summary as sweep_summary
    from sb3_rpmat.experiment.sweep.trial import STATE_FILE

    results = []
    for k, state in enumerate(["stopped", "interrupted", "running"]):
        run_dir = tmp_path / f"run_{k}"
        run_dir.mkdir()
        (run_dir / STATE_FILE).write_text(json.dumps({"status": state}))
        metrics = {"trial_id": f"t_0000{k}", "timesteps": 1000 * (k + 1), "eval_return": 1.0, "run_dir": str(run_dir)}
        results.append(Result(metrics=metrics, checkpoint=None, error=None, path=str(run_dir)))
    done = {"trial_id": "t_00003", "finished": True, "timesteps": 4000, "eval_return": 2.0, "run_dir": None}
    results.append(Result(metrics=done, checkpoint=None, error=None, path=str(tmp_path / "run_3")))
    results.append(Result(metrics={}, checkpoint=None, error=None, path=str(tmp_path / "run_4")))
    status = [row.status for row in sweep_summary.rows(results, interrupted=True)]
    assert status == ["stopped early", "interrupted", "interrupted", "finished", "not run"]
    # a sweep that ran to its end calls every unfinished trial with metrics stopped early (ASHA)
    assert [row.status for row in sweep_summary.rows(results[:3])] == ["stopped early"] * 3
