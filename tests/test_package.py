"""The package as users get it: make_model with a hyperparameter section, and a built wheel that
carries its hyperparameter and search-space files and works outside the checkout."""

from __future__ import annotations

import importlib.util
import json
import os
import shutil
import subprocess
import sys
import zipfile
from pathlib import Path

import pytest

import sb3_rpmat
from sb3_rpmat import load_hyperparams, make_model
from sb3_rpmat.common.errors import PresetKeyError
from sb3_rpmat.experiment import EXPERIMENT_KEYS, ExperimentError, make_env, validate_hyperparams

ROOT = Path(__file__).resolve().parent.parent
TINY_GAME = {"n_agents": 2, "episode_length": 4}
HAS_RAY = importlib.util.find_spec("ray") is not None


@pytest.fixture
def game():
    env = make_env("order_game", TINY_GAME, n_envs=2, seed=0)
    yield env
    env.close()


# ------------------------------------------------------------------ make_model(env_name=...)
def test_make_model_applies_the_env_section_of_the_file(game):
    hp = load_hyperparams("rpmat", "order_game")
    model = make_model("rpmat", game, env_name="order_game")
    # the file's algorithm keys (the order game's section over the transformer default)
    assert (model.n_steps, model.batch_size, model.n_epochs) == (hp["n_steps"], hp["batch_size"], hp["n_epochs"])
    assert (model.gamma, model.gae_lambda, model.normalize_advantage) == (0.0, 0.0, False)
    assert model.learning_rate == pytest.approx(hp["learning_rate"])
    assert model.rank_coef == hp["rank_coef"]  # from rpmat.yml itself, not the inherited transformer.yml
    # policy kwargs: the preset's, then the file's default section, then the env's section
    assert model.policy_kwargs == {"order": "learned", "roles": "learned", "role_memory": "recurrent",
                                   **hp["policy_kwargs"]}
    assert model.policy_kwargs["score_scale"] == 5.0 and model.policy_kwargs["n_roles"] == 4
    # the experiment keys describe the env and the run: the model keeps the env it was given
    assert hp["n_envs"] == 16 and model.n_envs == 2
    assert not any(hasattr(model, key) for key in EXPERIMENT_KEYS if key != "n_envs")


def test_make_model_explicit_arguments_override_the_file(game):
    model = make_model("rpmat", game, policy_kwargs={"n_embd": 16, "score_scale": 2.0}, env_name="order_game",
                       n_steps=8, batch_size=16, gamma=0.5)
    assert (model.n_steps, model.batch_size, model.gamma) == (8, 16, 0.5)
    assert model.n_epochs == load_hyperparams("rpmat", "order_game")["n_epochs"]  # not given: the file's
    # merged key by key: what is given wins, the file's other keys stay
    assert model.policy_kwargs["n_embd"] == 16 and model.policy_kwargs["score_scale"] == 2.0
    assert model.policy_kwargs["n_roles"] == 4 and model.policy_kwargs["order"] == "learned"
    assert model.policy.n_embd == 16


def test_make_model_without_env_name_applies_the_default_section(game):
    """No env name: the file's default section, so the model is what train.py starts from, not the class defaults."""
    default = load_hyperparams("rpmat", None)
    model = make_model("rpmat", game, n_steps=8, batch_size=16)
    for key in ("n_epochs", "ent_coef", "vf_coef", "gamma", "gae_lambda", "huber_delta", "rank_coef", "consist_coef"):
        assert getattr(model, key) == default[key], key
    assert model.learning_rate == pytest.approx(default["learning_rate"])
    assert model.clip_range(1.0) == pytest.approx(default["clip_range"]) and model.ent_coef == default["ent_coef"]
    assert model.policy_kwargs == {"order": "learned", "roles": "learned", "role_memory": "recurrent",
                                   **default["policy_kwargs"]}
    assert (model.n_steps, model.batch_size) == (8, 16)  # given: over the file's


def test_default_section_alone_leaves_the_env_sections_out():
    assert load_hyperparams("rpmat", None) == load_hyperparams("rpmat", "no_such_env")
    assert load_hyperparams("rpmat", None)["n_steps"] != load_hyperparams("rpmat", "order_game")["n_steps"]


@pytest.mark.parametrize("policy_kwargs", [{"order": "fixed", "roles": "none"}, {"roles": "agent_id"}])
def test_make_model_refuses_the_keys_that_make_another_preset(game, policy_kwargs):
    with pytest.raises(PresetKeyError, match="is what makes the preset 'rpmat'"):
        make_model("rpmat", game, policy_kwargs=policy_kwargs)


@pytest.mark.parametrize("name, algo_kwargs, policy_kwargs, refused", [
    ("mat", {"rank_coef": 5.0}, {}, "rank_coef"),  # no learned order: no rank loss
    ("mat", {}, {"n_roles": 7}, "n_roles"),  # no roles
    ("mat_random", {}, {"score_scale": 2.0}, "score_scale"),  # a uniform order has no scores
    ("pmat", {"distinct_coef": 0.1}, {}, "distinct_coef"),  # no role encoder: no role losses
    ("rpmat_fix", {}, {"role_hidden": 32}, "role_hidden"),
    ("rpmat_random", {"consist_coef": 0.1}, {}, "consist_coef"),
])
def test_make_model_refuses_keys_the_preset_does_not_use(game, name, algo_kwargs, policy_kwargs, refused):
    listed = "n_embd" if policy_kwargs else "n_steps"  # what the preset uses, of the policy or the algorithm
    with pytest.raises(PresetKeyError, match=rf"{name!r} does not use {refused} .*; it uses: .*{listed}") as info:
        make_model(name, game, policy_kwargs=policy_kwargs, **algo_kwargs)
    assert isinstance(info.value, TypeError)  # as Python's own error for a keyword a function does not take


def test_keys_a_preset_uses_are_accepted(game):
    model = make_model("rpmat_random", game, n_steps=8, batch_size=16, rank_coef=2.0, policy_kwargs={"n_roles": 3})
    assert model.rank_coef == 2.0 and model.policy.n_roles == 3  # random roles have n_roles; the order is learned
    pmat = make_model("pmat", game, n_steps=8, batch_size=16, policy_kwargs={"score_form": "paper"})
    assert pmat.policy.score_form == "paper"  # a preset's default, not its identity


def test_the_hyperparameter_file_check_is_the_same(game):
    """validate_hyperparams refuses what make_model refuses, with the same message."""
    cases = [("mat", {"rank_coef": 5.0}, {}), ("mat", {}, {"n_roles": 7}), ("rpmat", {}, {"order": "fixed"}),
             ("mappo", {"n_stepz": 8}, {})]
    for name, algo_kwargs, policy_kwargs in cases:
        with pytest.raises(ExperimentError) as from_model:
            make_model(name, game, policy_kwargs=policy_kwargs, **algo_kwargs)
        with pytest.raises(ExperimentError) as from_file:
            validate_hyperparams(name, {**load_hyperparams(name, None), **algo_kwargs, "policy_kwargs": policy_kwargs})
        assert str(from_model.value) == str(from_file.value)


def test_inherited_settings_a_preset_does_not_use_are_left_out():
    """transformer.yml's order game sets score_scale for every transformer preset; mat has no scores."""
    assert load_hyperparams("rpmat", "order_game")["policy_kwargs"]["score_scale"] == 5.0
    assert "score_scale" not in load_hyperparams("mat", "order_game")["policy_kwargs"]
    assert "distinct_coef" in load_hyperparams("rpmat", None)  # rpmat_fix inherits rpmat.yml, has no role encoder
    assert "distinct_coef" not in load_hyperparams("rpmat_fix", None)
    for name in sb3_rpmat.ALGOS:  # and every preset's file passes the check
        for env in ("order_game", "ant8x1", "smax_3s5z", "grf_3v1", None):
            validate_hyperparams(name, load_hyperparams(name, env))


def test_make_model_env_without_a_section_gets_the_default_one(game):
    default = load_hyperparams("mat", "no_such_env")
    model = make_model("mat", game, env_name="no_such_env", n_steps=8, batch_size=16)
    assert model.n_epochs == default["n_epochs"] and model.clip_range(1.0) == pytest.approx(default["clip_range"])
    assert model.policy_kwargs["n_embd"] == default["policy_kwargs"]["n_embd"]


def test_make_model_rejects_an_unknown_algorithm(game):
    with pytest.raises(KeyError, match="unknown algorithm 'nope'"):
        make_model("nope", game, env_name="order_game")
    with pytest.raises(ExperimentError, match="unknown algorithm"):
        load_hyperparams("nope", "order_game")


# ------------------------------------------------------------------------- import sb3_rpmat
#: what ``import sb3_rpmat`` may not load: the workflow, the env registry and the extras' packages
NOT_ON_IMPORT = ("envs", "pettingzoo", "yaml", "matplotlib", "pandas", "jax", "ray", "gfootball", "jaxmarl")
NOT_ON_IMPORT_SUBPACKAGES = ("sb3_rpmat.experiment", "sb3_rpmat.analysis")


def _modules_after(code: str) -> list[str]:
    proc = subprocess.run([sys.executable, "-c", f"{code}\nimport sys, json; print(json.dumps(sorted(sys.modules)))"],
                          capture_output=True, text=True, check=True, timeout=120, env={**os.environ,
                                                                                        "OMP_NUM_THREADS": "1"})
    return json.loads(proc.stdout.strip().splitlines()[-1])


def test_import_loads_the_algorithm_without_the_workflow():
    modules = _modules_after("import sb3_rpmat; from sb3_rpmat import RPMAT, RPMATPolicy, MAPPOPolicy, PlackettLuce")
    top = {name.split(".")[0] for name in modules}
    assert not top & set(NOT_ON_IMPORT), sorted(top & set(NOT_ON_IMPORT))
    loaded = [m for m in modules if m.startswith(NOT_ON_IMPORT_SUBPACKAGES)]
    assert not loaded, loaded
    assert {"sb3_rpmat.rpmat", "sb3_rpmat.policies", "sb3_rpmat.presets"} <= set(modules)


def test_workflow_names_import_on_first_use():
    """``from sb3_rpmat import make_model`` still works: it brings the workflow (and the yml parser) in."""
    modules = _modules_after("from sb3_rpmat import make_model, load_hyperparams, get_spec, ALGOS")
    assert {"sb3_rpmat.experiment.hyperparams", "yaml"} <= set(modules)
    from sb3_rpmat.experiment import hyperparams

    assert sb3_rpmat.make_model is hyperparams.make_model and sb3_rpmat.load_hyperparams is hyperparams.load_hyperparams
    assert set(sb3_rpmat.__all__) <= set(dir(sb3_rpmat))
    with pytest.raises(AttributeError, match="no attribute 'nope'"):
        sb3_rpmat.nope  # noqa: B018


def test_the_analysis_depends_on_the_workflow_not_back():
    modules = _modules_after("import sb3_rpmat.experiment.train, sb3_rpmat.experiment.evaluations")
    assert not [m for m in modules if m.startswith("sb3_rpmat.analysis")]


# ---------------------------------------------------------------------------------- the wheel
_OUTSIDE = """
import json, sys
import numpy as np
import envs, sb3_rpmat
from sb3_rpmat import load_hyperparams, make_model
from sb3_rpmat.experiment import HYPERPARAMS_DIR, make_env
out = {"sb3_rpmat": sb3_rpmat.__file__, "envs": envs.__file__, "dir": str(HYPERPARAMS_DIR),
       "hp": {algo: load_hyperparams(algo, "ant8x1") for algo in sb3_rpmat.ALGOS}}
if sys.argv[1] == "ray":
    from sb3_rpmat.experiment.sweep.space import load_space
    out["spaces"] = {algo: load_space(algo, "ant8x1") for algo in sb3_rpmat.ALGOS}
env = make_env("order_game", {"n_agents": 2, "episode_length": 4}, n_envs=2, seed=0)
model = make_model("rpmat", env, env_name="order_game")
actions, _ = model.predict(env.reset(), deterministic=True)
out["model"] = {"n_steps": model.n_steps, "score_scale": model.policy_kwargs["score_scale"],
                "actions": list(np.shape(actions))}
print(json.dumps(out))
"""


def _build_wheel(tmp_path: Path) -> Path:
    """A wheel of the package's sources, built in a copy of them (the checkout gets no build/ folder)."""
    src = tmp_path / "src"
    ignore = shutil.ignore_patterns("__pycache__", "*.pyc")
    for name in ("sb3_rpmat", "envs"):
        shutil.copytree(ROOT / name, src / name, ignore=ignore)
    for name in ("setup.cfg", "pyproject.toml", "README.md"):
        shutil.copy2(ROOT / name, src / name)
    subprocess.run([sys.executable, "-m", "pip", "wheel", "-q", "--no-deps", "--no-build-isolation", "--no-index",
                    "-w", str(tmp_path / "dist"), str(src)], check=True, capture_output=True, text=True)
    (wheel,) = (tmp_path / "dist").glob("sb3_rpmat-*.whl")
    return wheel


def test_wheel_ships_the_hyperparameters_and_works_outside_the_checkout(tmp_path):
    pytest.importorskip("setuptools", reason="building the wheel without isolation needs setuptools (the test extra)")
    wheel = _build_wheel(tmp_path)
    names = set(zipfile.ZipFile(wheel).namelist())
    shipped = {str(p.relative_to(ROOT)) for p in (ROOT / "sb3_rpmat" / "hyperparams").rglob("*.yml")}
    assert shipped and shipped <= names, f"not in the wheel: {sorted(shipped - names)}"
    assert "sb3_rpmat/hyperparams/search/rpmat.yml" in names and "envs/order_game.py" in names

    site = tmp_path / "site"
    subprocess.run([sys.executable, "-m", "pip", "install", "-q", "--no-deps", "--no-index", "--target", str(site),
                    str(wheel)], check=True, capture_output=True, text=True)
    elsewhere = tmp_path / "elsewhere"  # not the checkout: nothing there to import from the cwd
    elsewhere.mkdir()
    env = {**os.environ, "PYTHONPATH": str(site), "OMP_NUM_THREADS": "1"}  # ahead of the checkout's editable install
    proc = subprocess.run([sys.executable, "-c", _OUTSIDE, "ray" if HAS_RAY else "-"], cwd=elsewhere, env=env,
                          capture_output=True, text=True, timeout=300)
    assert proc.returncode == 0, proc.stderr[-3000:]
    out = json.loads(proc.stdout.strip().splitlines()[-1])
    for key in ("sb3_rpmat", "envs", "dir"):  # the installed copy, not the checkout
        assert Path(out[key]).resolve().is_relative_to(site.resolve()), (key, out[key])
    assert out["hp"] == json.loads(json.dumps({algo: load_hyperparams(algo, "ant8x1") for algo in sb3_rpmat.ALGOS}))
    assert out["hp"]["rpmat"]["n_envs"] == 40 and out["hp"]["rpmat"]["rank_coef"] == 1.0
    if HAS_RAY:
        from sb3_rpmat.experiment.sweep.space import load_space

        assert out["spaces"] == json.loads(json.dumps({algo: load_space(algo, "ant8x1") for algo in sb3_rpmat.ALGOS}))
    hp = load_hyperparams("rpmat", "order_game")
    assert out["model"] == {"n_steps": hp["n_steps"], "score_scale": 5.0, "actions": [2, 2]}


_SWEEP_OUTSIDE = """
import json, sys
import ray
import sb3_rpmat.experiment.train
from sb3_rpmat.experiment import sweep
ray.init(address="local", num_cpus=1, include_dashboard=False, log_to_driver=False)
options = sweep.SweepOptions(algos=["mappo"], envs=["order_game"], seeds=[0], n_timesteps=128, eval_freq=64,
                             eval_episodes=2, save_freq=0, log_folder=sys.argv[1],
                             hyperparams=["n_envs:2", "n_steps:32", "batch_size:64", "n_epochs:1"])
result = sweep.run_sweep(options)
print(json.dumps({"train": sb3_rpmat.experiment.train.__file__,
                  "rows": [[row.status, row.timesteps, str(row.run_dir)] for row in result.rows]}))
"""


@pytest.mark.sweep
@pytest.mark.skipif(not HAS_RAY, reason="needs the sweep extra (ray)")
def test_wheel_runs_a_one_trial_sweep_outside_the_checkout(tmp_path):
    """A sweep trial imports the training run from the installed package: no train.py beside it."""
    pytest.importorskip("setuptools", reason="building the wheel without isolation needs setuptools (the test extra)")
    site = tmp_path / "site"
    subprocess.run([sys.executable, "-m", "pip", "install", "-q", "--no-deps", "--no-index", "--target", str(site),
                    str(_build_wheel(tmp_path))], check=True, capture_output=True, text=True)
    assert not (site / "train.py").exists()
    elsewhere = tmp_path / "elsewhere"
    elsewhere.mkdir()
    env = {**os.environ, "PYTHONPATH": str(site), "OMP_NUM_THREADS": "1"}
    proc = subprocess.run([sys.executable, "-c", _SWEEP_OUTSIDE, str(tmp_path / "logs")], cwd=elsewhere, env=env,
                          capture_output=True, text=True, timeout=400)
    assert proc.returncode == 0, proc.stderr[-3000:]
    out = json.loads(proc.stdout.strip().splitlines()[-1])
    assert Path(out["train"]).resolve().is_relative_to(site.resolve())
    ((status, timesteps, run_dir),) = out["rows"]
    assert (status, timesteps) == ("finished", 128)
    assert (Path(run_dir) / "order_game.zip").is_file()
    assert "train.py" in (Path(run_dir) / "command.txt").read_text()  # the command that repeats the trial
