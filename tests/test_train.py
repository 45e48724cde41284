"""train.py and the experiment helpers: run folders, hyperparameters, checkpoints, interrupt and resume."""

from __future__ import annotations

import fnmatch
import os
import shutil
import signal
import subprocess
import sys
import time
from pathlib import Path

import gymnasium
import numpy as np
import pytest
import yaml
from stable_baselines3 import PPO
from stable_baselines3.common.callbacks import BaseCallback
from stable_baselines3.common.vec_env import VecEnvWrapper, VecNormalize

import envs
from sb3_rpmat import experiment
from sb3_rpmat.experiment import ExperimentError, make_model
from sb3_rpmat.presets import ALGOS

ROOT = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(ROOT))
import train  # noqa: E402

#: a few hundred steps of the 2-agent order game, 2 envs, one epoch per update
TINY = ["--env", "order_game", "--env-kwargs", "n_agents:2", "episode_length:4", "--hyperparams", "n_envs:2",
        "n_steps:32", "batch_size:32", "n_epochs:1", "--eval-freq", "128", "--eval-episodes", "2",
        "--no-progress", "--verbose", "0", "--seed", "0"]


def rollout_actions(model_a, model_b, venv, steps: int = 3) -> None:
    """Deterministic predict of both models agree along a trajectory (state threaded through)."""
    obs, starts = venv.reset(), np.ones(venv.num_envs, dtype=bool)
    state_a = state_b = None
    for _ in range(steps):
        act_a, state_a = model_a.predict(obs, state=state_a, episode_start=starts, deterministic=True)
        act_b, state_b = model_b.predict(obs, state=state_b, episode_start=starts, deterministic=True)
        np.testing.assert_array_equal(act_a, act_b)
        obs, _, starts, _ = venv.step(act_a)


@pytest.mark.parametrize("algo", list(ALGOS))
def test_train_run_folder_and_ppo_load(algo, tmp_path):
    result = train.main(["--algo", algo, "-n", "256", "--save-freq", "128", "-f", str(tmp_path), *TINY])
    run_dir = result["run_dir"]
    assert run_dir == tmp_path / algo / "order_game_1"
    for name in ("order_game.zip", "best_model.zip", "evaluations.npz", "0.monitor.csv", "1.monitor.csv",
                 "config.yml", "command.txt", "rl_model_128_steps.zip", "rl_model_256_steps.zip"):
        assert (run_dir / name).is_file(), name
    config = yaml.safe_load((run_dir / "config.yml").read_text())
    assert (config["algo"], config["env"], config["seed"]) == (algo, "order_game", 0)
    assert config["env_kwargs"] == {"n_agents": 2, "episode_length": 4}
    assert config["hyperparams"]["n_steps"] == 32 and config["hyperparams"]["n_envs"] == 2
    with np.load(run_dir / "evaluations.npz") as data:
        assert data["timesteps"].tolist() == [128, 256]
        assert data["results"].shape == (2, 2)
    monitor = (run_dir / "0.monitor.csv").read_text().splitlines()
    assert len(monitor) == 2 + 256 // 2 // 4  # comment + header + one line per 4-step episode
    assert result["model"].num_timesteps == 256

    loaded = experiment.load_run(run_dir)  # PPO.load, whatever the algorithm
    assert type(loaded.model) is PPO and loaded.algo == algo
    assert loaded.checkpoint == run_dir / "order_game.zip"
    trained = result["model"].policy.state_dict()
    for key, value in loaded.model.policy.state_dict().items():
        np.testing.assert_array_equal(value.numpy(), trained[key].numpy(), err_msg=key)
    rollout_actions(result["model"], loaded.model, loaded.make_env(n_envs=3, seed=1))


@pytest.mark.parametrize("vec_env", ["dummy", "batched"])
def test_ant_run_normalisation_keeps_agent_ids(tmp_path, vec_env):
    # running statistics on (MuJoCo's MAT settings have them off: the env z-scores each agent's obs)
    result = train.main(["--env", "ant8x1", "-n", "64", "--hyperparams", "n_envs:2", "n_steps:16", "batch_size:16",
                         "normalize:true", "n_epochs:1", "--eval-freq", "0", "--save-freq", "0", "--no-progress",
                         "--verbose", "0", "--seed", "1", "-f", str(tmp_path), "--vec-env", vec_env])
    run_dir = result["run_dir"]
    assert result["model"].num_timesteps == 64
    assert len((run_dir / "1.monitor.csv").read_text().splitlines()) >= 2  # the workers' Monitor files
    assert run_dir == tmp_path / "rpmat" / "ant8x1_1"
    assert (run_dir / "ant8x1.zip").is_file() and (run_dir / "vecnormalize.pkl").is_file()
    loaded = experiment.load_run(run_dir)
    assert loaded.stats_path == run_dir / "vecnormalize.pkl"
    venv = loaded.make_env(n_envs=2, seed=3)
    assert isinstance(venv, VecNormalize) and not venv.training and not venv.norm_reward
    trained_rms = result["model"].get_vec_normalize_env().obs_rms["obs"]
    np.testing.assert_allclose(venv.obs_rms["obs"].mean, trained_rms.mean)
    obs = venv.reset()
    np.testing.assert_array_equal(obs["obs"][:, :, -8:], np.broadcast_to(np.eye(8), (2, 8, 8)))  # ids intact
    assert np.abs(obs["obs"][:, :, :-8]).max() > 0  # the rest is normalised, not zeroed
    rollout_actions(result["model"], loaded.model, venv, steps=2)


class SendSignalAt(BaseCallback):
    """Send ``signum`` to this process once ``num_timesteps`` reaches ``at``."""

    def __init__(self, at: int, signum: int) -> None:
        super().__init__()
        self.at, self.signum = at, signum

    def _on_step(self) -> bool:
        if self.num_timesteps == self.at:
            os.kill(os.getpid(), self.signum)
        return True


def test_sigterm_stops_learning_cleanly():
    venv = experiment.make_env("order_game", {"n_agents": 2, "episode_length": 4}, n_envs=2, seed=0)
    model = make_model("mat", venv, n_steps=8, batch_size=16, n_epochs=1)
    interrupt = experiment.InterruptCallback()
    before = signal.getsignal(signal.SIGTERM)
    model.learn(10_000, callback=[interrupt, SendSignalAt(40, signal.SIGTERM)])
    assert interrupt.requested == signal.SIGTERM
    assert 40 <= model.num_timesteps <= 42  # stopped at the next env step
    assert signal.getsignal(signal.SIGTERM) is before  # handlers restored


class WinsInEnvZero(VecEnvWrapper):
    """``is_success`` at the end of each episode, as SuccessInfo adds it: env 0 always wins, env 1 never."""

    def reset(self):
        return self.venv.reset()

    def step_wait(self):
        obs, rewards, dones, infos = self.venv.step_wait()
        for i in np.flatnonzero(dones):
            infos[i]["is_success"] = float(i == 0)
        return obs, rewards, dones, infos


def test_progress_shows_return_and_win_rate(capsys, monkeypatch):
    """The bar's values, as plain lines (no terminal): steps out of the total, mean return, win rate, evaluation."""
    from sb3_rpmat.experiment import progress

    monkeypatch.setattr(progress, "_tqdm", lambda: None)
    venv = WinsInEnvZero(experiment.make_env("order_game", {"n_agents": 2, "episode_length": 4}, n_envs=2, seed=0))
    model = make_model("mat", venv, n_steps=8, batch_size=16, n_epochs=1)
    callback = experiment.TrainingProgress(interval=0.0)
    model.learn(64, callback=callback)
    lines = capsys.readouterr().out.splitlines()
    assert lines[0].startswith("2/64 steps (3%)") and lines[-1].startswith("64/64 steps (100%)"), lines[-1]
    mean_return = np.mean([info["r"] for info in model.ep_info_buffer])
    assert f"return {mean_return:.3g}" in lines[-1] and "win 0.5" in lines[-1]
    assert "rollout/" not in "".join(lines)  # verbose 0: no SB3 table


def test_progress_shows_the_latest_evaluations_win_rates():
    from types import SimpleNamespace

    from sb3_rpmat.experiment.callbacks import SampledEvaluation

    sampled = SampledEvaluation(None, Path("unused.npz"), 4)  # type: ignore[arg-type]
    evaluation = SimpleNamespace(evaluations_results=[[1.0, 3.0]], evaluations_successes=[[0.0, 0.0]],
                                 sampled=sampled)
    callback = experiment.TrainingProgress(evaluation)  # type: ignore[arg-type]
    callback.model = SimpleNamespace(ep_info_buffer=[], ep_success_buffer=[])
    assert callback.postfix() == {"eval": 2.0, "eval_win": 0.0}
    sampled.history["sampled_results"].append([1.0, 2.0])
    sampled.history["sampled_successes"].append([1.0, 0.0])
    assert callback.postfix() == {"eval": 2.0, "eval_win": 0.0, "sampled_win": 0.5}


def _wait_for(path: Path, proc: subprocess.Popen, timeout: float = 120) -> None:
    deadline = time.time() + timeout
    while not path.exists():
        if proc.poll() is not None or time.time() > deadline:
            proc.kill()
            out = proc.communicate()[0]
            pytest.fail(f"train.py ended or stalled before writing {path.name}:\n{out[-2000:]}")
        time.sleep(0.2)


def test_eval_sampled_plays_each_evaluation_again_with_sampled_actions(tmp_path, monkeypatch):
    """--eval-sampled: every evaluation plays as many episodes with sampled actions, saved beside the
    greedy ones row for row; without it only greedy actions are evaluated."""
    from stable_baselines3.common.base_class import BaseAlgorithm

    greedy_flags: list[bool] = []
    predict = BaseAlgorithm.predict

    def spy(self, *args, deterministic=False, **kwargs):
        greedy_flags.append(bool(deterministic))
        return predict(self, *args, deterministic=deterministic, **kwargs)

    monkeypatch.setattr(BaseAlgorithm, "predict", spy)
    result = train.main(["--algo", "mat", "-n", "256", "--eval-sampled", "-f", str(tmp_path), *TINY])
    # 2 evaluations x 2 episodes x 4 steps, once greedy and once sampled (rollouts do not call predict)
    assert greedy_flags.count(True) == greedy_flags.count(False) == 16
    with np.load(result["run_dir"] / "evaluations.npz") as data:
        assert data["timesteps"].tolist() == [128, 256]
        assert data["sampled_results"].shape == data["results"].shape == (2, 2)
        np.testing.assert_array_equal(data["sampled_ep_lengths"], np.full((2, 2), 4))
    assert yaml.safe_load((result["run_dir"] / "config.yml").read_text())["hyperparams"]["eval_sampled"] is True

    greedy_flags.clear()
    result = train.main(["--algo", "mat", "-n", "128", "-f", str(tmp_path), *TINY])
    assert greedy_flags and all(greedy_flags)
    with np.load(result["run_dir"] / "evaluations.npz") as data:
        assert "sampled_results" not in data.files


def test_ctrl_c_saves_checkpoint_and_resume_continues(tmp_path):
    cmd = [sys.executable, str(ROOT / "train.py"), "--algo", "rpmat", "-n", "1000000", "--save-freq", "0",
           "-f", str(tmp_path), *TINY]
    proc = subprocess.Popen(cmd, cwd=ROOT, stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True)
    run_dir = tmp_path / "rpmat" / "order_game_1"
    _wait_for(run_dir / "evaluations.npz", proc)
    time.sleep(1.0)
    proc.send_signal(signal.SIGINT)
    out = proc.communicate(timeout=120)[0]
    assert proc.returncode == 0, out[-2000:]
    assert "Traceback" not in out
    resume_line = next(line for line in out.splitlines() if line.strip().startswith("python train.py -i"))
    assert Path(resume_line.split("-i", 1)[1].strip()) == run_dir
    checkpoint = Path(next(line for line in out.splitlines() if "checkpoint saved to" in line).rsplit(" ", 1)[1])
    assert checkpoint.is_file() and checkpoint.parent == run_dir
    steps = int(experiment.CHECKPOINT_RE.match(checkpoint.name)["steps"])
    assert 0 < steps < 1_000_000
    with np.load(run_dir / "evaluations.npz") as data:
        evals_before = data["timesteps"].tolist()
    monitor_before = len((run_dir / "0.monitor.csv").read_text().splitlines())

    target = steps + 300
    result = train.main(["-i", str(checkpoint), "-n", str(target), "--no-progress", "--verbose", "0"])
    model = result["model"]
    assert result["run_dir"] == run_dir and not result["interrupted"]
    assert model.num_timesteps >= target > steps  # the step count continued
    assert model._total_timesteps == target  # schedules run over the whole run, not the resumed part
    assert abs(model._current_progress_remaining - (1 - model.num_timesteps / model._total_timesteps)) < 1e-9
    with np.load(run_dir / "evaluations.npz") as data:
        evals_after = data["timesteps"].tolist()
    assert evals_after[: len(evals_before)] == [t for t in evals_before if t <= steps]
    assert len(evals_after) > len(evals_before) and np.all(np.diff(evals_after) > 0)
    assert all(t % 128 == 0 for t in evals_after), evals_after  # on the run's grid, not shifted by the resume
    assert len((run_dir / "0.monitor.csv").read_text().splitlines()) > monitor_before  # appended, not replaced
    assert len((run_dir / "command.txt").read_text().splitlines()) == 2
    assert (run_dir / "order_game.zip").is_file()


def _timesteps(run_dir: Path) -> list[int]:
    try:
        with np.load(run_dir / "evaluations.npz") as data:
            return data["timesteps"].tolist()
    except (OSError, ValueError, KeyError):  # not there yet
        return []


def test_sigkill_loses_at_most_one_evaluation_interval(tmp_path, capsys):
    """A run killed without warning resumes (-i RUN_FOLDER) from its last evaluation's checkpoint, skipping a
    damaged newest one, and its evaluations.npz continues on the grid: no gap, no duplicate."""
    cmd = [sys.executable, str(ROOT / "train.py"), "--algo", "rpmat", "-n", "1000000", "--save-freq", "256",
           "--eval-sampled", "-f", str(tmp_path), *TINY]
    proc = subprocess.Popen(cmd, cwd=ROOT, stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True)
    run_dir = tmp_path / "rpmat" / "order_game_1"
    deadline = time.time() + 120
    while not (run_dir / "rl_model_384_steps.zip").exists():  # the third evaluation's
        if proc.poll() is not None or time.time() > deadline:
            proc.kill()
            pytest.fail(f"train.py ended or stalled before its third evaluation:\n{proc.communicate()[0][-2000:]}")
        time.sleep(0.02)
    proc.send_signal(signal.SIGKILL)
    proc.communicate(timeout=60)
    found = sorted(int(experiment.CHECKPOINT_RE.match(p.name)["steps"]) for p in run_dir.glob("*_steps.zip"))
    assert found and all(s % 128 == 0 for s in found), found
    assert not (run_dir / "order_game.zip").exists()
    # a kill lands anywhere; every checkpoint on disk is complete, and the newest is the last evaluation's
    # (or the one in the making, whose evaluation already counts)
    assert all(experiment.checkpoint_problem(p) is None for p in run_dir.glob("*_steps.zip"))
    assert found[-1] in _timesteps(run_dir)
    assert max(_timesteps(run_dir)) - found[-1] <= 128
    newest = run_dir / f"rl_model_{found[-1]}_steps.zip"
    newest.write_bytes(newest.read_bytes()[: newest.stat().st_size // 2])  # damaged on purpose
    assert 256 in found[:-1]  # periodic: kept
    resume_at, target = found[-2], found[-2] + 512

    copy = tmp_path / "all_damaged"
    shutil.copytree(run_dir, copy)
    for p in copy.glob("*_steps.zip"):
        p.write_bytes(b"PK")
    with pytest.raises(SystemExit):
        train.main(["-i", str(copy), "-n", str(target), "--no-progress"])
    err = capsys.readouterr().err.strip().splitlines()
    assert err[-1].startswith("train.py: error:") and "no usable checkpoint" in err[-1]

    result = train.main(["-i", str(run_dir), "-n", str(target), "--no-progress"])
    out, err = capsys.readouterr()
    assert err.strip().splitlines() == [f"warning: skipping {newest}: truncated or not a model zip"]
    assert f": {resume_at} -> {target} steps from rl_model_{resume_at}_steps.zip" in out
    assert result["model"].num_timesteps == target
    assert _timesteps(run_dir) == list(range(128, target + 1, 128))  # strictly increasing, no gap, no duplicate
    with np.load(run_dir / "evaluations.npz") as data:
        assert data["results"].shape == (target // 128, 2)
        assert data["sampled_results"].shape == (target // 128, 2)  # dropped and continued with the greedy rows
    # the final model supersedes the latest evaluation's checkpoint; the periodic ones stay
    left = sorted(int(experiment.CHECKPOINT_RE.match(p.name)["steps"]) for p in run_dir.glob("*_steps.zip"))
    assert left == list(range(256, target + 1, 256)) and (run_dir / "order_game.zip").is_file()
    assert not list(run_dir.glob(".*"))  # no temporary files left


@pytest.mark.parametrize(
    "extra, message",
    [
        (["--hyperparams", "n_stepz:8"], "unknown keyword argument(s) n_stepz; known: "),
        (["--hyperparams", "policy_kwargs:dict(n_embdd=8)"], "unknown keyword argument(s) n_embdd; known: "),
        (["--algo", "mat", "--hyperparams", "rank_coef:5"], "'mat' does not use rank_coef"),
        (["--hyperparams", "policy_kwargs:{order: fixed}"], "policy_kwargs 'order' is what makes the preset"),
        (["--hyperparams", "seed:3"], "set by a train.py flag"),
        (["--hyperparams", "gamma"], "expects key:value"),
        (["--algo", "nope"], "unknown algorithm 'nope'"),
        (["--env", "nope"], "unknown environment 'nope'"),
        (["--env-kwargs", "n_agentz:2"], "n_agentz"),
        (["--hyperparams", "policy_kwargs:dict(n_roles=1)"], "cannot build rpmat"),  # RoleEncoder needs >= 2
    ],
)
def test_bad_input_is_one_line_and_nonzero(extra, message, tmp_path, capsys):
    argv = ["--env", "order_game", "-n", "64", "--no-progress", "--verbose", "0", "-f", str(tmp_path), *extra]
    with pytest.raises(SystemExit) as exc:
        train.main(argv)
    assert exc.value.code != 0
    err = capsys.readouterr().err.strip()
    assert message in err and len(err.splitlines()) == 1
    assert not any(p.is_dir() for p in tmp_path.glob("*/*"))  # no run folder left behind


def test_bad_input_subprocess_has_no_traceback(tmp_path):
    proc = subprocess.run([sys.executable, str(ROOT / "train.py"), "--algo", "nope", "-f", str(tmp_path)],
                          cwd=ROOT, capture_output=True, text=True, timeout=120)
    assert proc.returncode == 2
    assert proc.stderr.strip().splitlines()[-1].startswith("train.py: error: unknown algorithm 'nope'")
    assert "Traceback" not in proc.stderr


def test_resume_refuses_other_settings(tmp_path, capsys):
    result = train.main(["--algo", "mat", "-n", "64", "--eval-freq", "0", "--save-freq", "0", "-f", str(tmp_path),
                         *[a for a in TINY if a not in ("--eval-freq", "128")]])
    for extra, message in ((["--env", "ant8x1"], "differs from the run"), (["--hyperparams", "gamma:0.5"], "drop"),
                           (["-n", "32"], "larger total"), (["--seed", "1"], "--seed 1 differs"),
                           (["--n-envs", "4"], "--n-envs 4 differs"), (["--eval-freq", "64"], "--eval-freq 64 differs"),
                           (["--eval-episodes", "3"], "(2 in its config.yml)"), (["--save-freq", "8"], "(0 in its"),
                           (["-f", str(tmp_path)], "drop -f")):
        with pytest.raises(SystemExit):
            train.main(["-i", str(result["path"]), "--no-progress", "--verbose", "0", *extra])
        err = capsys.readouterr().err.strip()
        assert message in err and len(err.splitlines()) == 1, err
    # the run's own values are no change: accepted (the -n then says what is wrong)
    with pytest.raises(SystemExit):
        train.main(["-i", str(result["run_dir"]), "--seed", "0", "--n-envs", "2", "--eval-freq", "0", "-n", "64"])
    assert "already has 64 steps" in capsys.readouterr().err


def test_a_resume_to_a_larger_total_rewrites_it_and_the_old_final_zip_no_longer_counts(tmp_path):
    args = ["--eval-freq", "0", "--save-freq", "0", "--no-progress", "--verbose", "0"]
    tiny = [a for a in TINY if a not in ("--eval-freq", "128")]
    first = train.main(["--algo", "mat", "-n", "64", "-f", str(tmp_path), *tiny, *args])
    run_dir = first["run_dir"]
    assert experiment.is_finished(run_dir)
    copy = tmp_path / "copy" / "mat" / run_dir.name  # the 2M runs' workflow: copy a finished run, resume the copy
    shutil.copytree(run_dir, copy)
    second = train.main(["-i", str(copy / "order_game.zip"), "-n", "96", *args])
    assert second["run_dir"] == copy and second["model"].num_timesteps >= 96
    assert experiment.read_config(copy)["hyperparams"]["n_timesteps"] == 96
    assert experiment.read_config(run_dir)["hyperparams"]["n_timesteps"] == 64  # the original is untouched
    assert experiment.is_finished(copy)
    shutil.copy(run_dir / "order_game.zip", copy / "order_game.zip")  # mid-resume: the final zip is the old one
    assert not experiment.is_finished(copy)
    (copy / "order_game.zip").write_bytes(b"not a zip")
    assert not experiment.is_finished(copy) and experiment.saved_steps(copy / "order_game.zip") is None


# ------------------------------------------------------------------------- hyperparameters
@pytest.mark.parametrize("algo", list(ALGOS))
def test_every_hyperparameter_section_is_valid(algo):
    sections = experiment._read_sections(experiment.HYPERPARAMS_DIR / f"{algo}.yml")
    assert "default" in sections
    known = envs.list_envs()
    unknown_envs = {name for name in set(sections) - set(known) - {"default"}
                    if not (experiment.is_pattern(name) and fnmatch.filter(known, name))}
    assert not unknown_envs, f"sections for unregistered envs: {unknown_envs}"
    for env in envs.list_envs():
        hp = experiment.load_hyperparams(algo, env)
        experiment.validate_hyperparams(algo, hp)
        assert hp["n_steps"] * hp["n_envs"] >= hp["batch_size"], env
    assert experiment.load_hyperparams(algo, "order_game")["gamma"] == 0.0


def test_pattern_sections_sit_between_default_and_the_env_section(tmp_path):
    conf = tmp_path / "mat.yml"
    conf.write_text(
        "default: {gamma: 0.9, n_epochs: 2, policy_kwargs: {n_embd: 16, n_block: 1}}\n"
        '"smax_*": {gamma: 0.5, n_epochs: 3, policy_kwargs: {n_embd: 32}}\n'
        '"smax_3*": {n_epochs: 4}\n'
        "smax_3m: {gamma: 0.1}\n"
    )
    hp = experiment.load_hyperparams("mat", "smax_3m", conf_file=conf)
    assert hp["gamma"] == 0.1 and hp["n_epochs"] == 4  # own section, then the later pattern
    assert hp["policy_kwargs"] == {"n_embd": 32, "n_block": 1}  # merged key by key
    assert experiment.load_hyperparams("mat", "smax_2s3z", conf_file=conf)["n_epochs"] == 3
    assert experiment.load_hyperparams("mat", "ant8x1", conf_file=conf) == {
        "gamma": 0.9, "n_epochs": 2, "policy_kwargs": {"n_embd": 16, "n_block": 1}}
    # the shipped files: every SMAX map, however registered, gets the SMAC layout of the transformers
    rpmat = experiment.load_hyperparams("rpmat", "smax_27m_vs_30m")
    assert rpmat["clip_range_rank"] == 0.2 and rpmat["rank_coef"] == 0.1
    assert rpmat["policy_kwargs"]["score_scale"] == 5.0 and rpmat["policy_kwargs"]["n_roles"] == 4  # merged
    assert experiment.load_hyperparams("mat", "smax_27m_vs_30m")["batch_size"] == 800


def test_parse_values_and_schedules():
    pairs = experiment.parse_pairs(["learning_rate:1e-4", "gamma:0", "reveal:first", "net:[64, 64]",
                                    "policy_kwargs:dict(net_arch=[32], activation_fn=nn.ReLU)", "x:{a: 1e-3}"])
    assert pairs == {"learning_rate": 1e-4, "gamma": 0, "reveal": "first", "net": [64, 64],
                     "policy_kwargs": {"net_arch": [32], "activation_fn": "nn.ReLU"}, "x": {"a": 1e-3}}
    algo_kwargs, policy_kwargs = experiment.model_kwargs({"learning_rate": "lin_2e-4", "n_envs": 4,
                                                          "policy_kwargs": pairs["policy_kwargs"]})
    assert algo_kwargs["learning_rate"](1.0) == pytest.approx(2e-4) and algo_kwargs["learning_rate"](0.5) == 1e-4
    import torch.nn as nn

    assert policy_kwargs["activation_fn"] is nn.ReLU and "n_envs" not in algo_kwargs
    with pytest.raises(ExperimentError, match="dict"):
        experiment.parse_value("dict(1, 2)")


def test_success_info_copies_the_env_metric():
    class Battle(gymnasium.Env):
        observation_space = gymnasium.spaces.Discrete(1)
        action_space = gymnasium.spaces.Discrete(1)

        def reset(self, *, seed=None, options=None):
            return 0, {}

        def step(self, action):
            return 0, 0.0, True, False, {"won": 1.0}

    env = experiment.SuccessInfo(Battle())
    env.reset()
    assert env.step(0)[-1]["is_success"] == 1.0


def test_run_folders_count_up(tmp_path):
    first = experiment.new_run_dir(tmp_path, "rpmat", "ant8x1")
    (tmp_path / "rpmat" / "ant8x1_7").mkdir()
    (tmp_path / "rpmat" / "ant8x1x_9").mkdir()
    assert first.name == "ant8x1_1"
    assert experiment.new_run_dir(tmp_path, "rpmat", "ant8x1").name == "ant8x1_8"
    assert experiment.vecnormalize_path(first / "rl_model_40_steps.zip").name == "rl_model_vecnormalize_40_steps.pkl"
    assert experiment.vecnormalize_path(first / "best_model.zip").name == "best_model_vecnormalize.pkl"
    assert experiment.vecnormalize_path(first / "ant8x1.zip").name == "vecnormalize.pkl"


def test_a_preset_default_that_is_not_its_identity_can_be_changed():
    hp = {**experiment.load_hyperparams("pmat", "order_game"), "policy_kwargs": {"score_form": "paper"}}
    experiment.validate_hyperparams("pmat", hp)  # pmat's score_form is a default, not what makes it pmat
    with pytest.raises(experiment.ExperimentError, match="what makes the preset"):
        experiment.validate_hyperparams("pmat", {**hp, "policy_kwargs": {"roles": "learned"}})


def _innermost(venv):
    while isinstance(venv, VecEnvWrapper):
        venv = venv.venv
    return venv


def test_a_resume_keeps_the_runs_vec_env_clock_and_no_type_warning(tmp_path, recwarn):
    from stable_baselines3.common.vec_env import DummyVecEnv, SubprocVecEnv

    first = train.main(["--algo", "mat", "-n", "64", "-f", str(tmp_path), "--vec-env", "subproc", *TINY])
    assert experiment.read_config(first["run_dir"])["vec_env"] == "subproc"
    monitor = first["run_dir"] / "0.monitor.csv"
    times_before = [float(row.split(",")[2]) for row in monitor.read_text().splitlines()[2:]]
    time.sleep(1.5)
    assert not [w for w in recwarn if "not of the same type" in str(w.message)]  # its eval env is a DummyVecEnv
    second = train.main(["-i", str(first["path"]), "-n", "128", "--no-progress", "--verbose", "0"])
    assert isinstance(_innermost(second["model"].get_env()), SubprocVecEnv)  # not auto's dummy for order_game
    # the resumed Monitors (in the worker processes) count from the run's first start: t keeps rising
    times = [float(row.split(",")[2]) for row in monitor.read_text().splitlines()[2:]]
    assert len(times) > len(times_before) and times[len(times_before)] > max(times_before) + 1.5
    third = train.main(["-i", str(second["path"]), "-n", "192", "--vec-env", "dummy", "--no-progress",
                        "--verbose", "0"])
    assert isinstance(_innermost(third["model"].get_env()), DummyVecEnv)  # told otherwise: the transitions are the same
    with pytest.raises(SystemExit):  # an env the choice cannot step fails before any run folder exists
        train.main(["--algo", "mat", "-f", str(tmp_path / "bad"), "--vec-env", "jax", *TINY])
    assert not (tmp_path / "bad").exists()
