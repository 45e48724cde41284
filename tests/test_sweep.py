"""sweep.py on Ray Tune: parallel grids, a killed worker, re-runs, Ctrl-C, and a search whose best section trains.

Tiny budgets on the order game and spread; one local Ray with 2 CPUs for the module (the
subprocess test starts its own). The grid speed test times both schedules in the same run;
it needs the machine to itself (``pytest -p no:xdist tests/test_sweep.py -m slow``).
"""

from __future__ import annotations

import dataclasses
import json
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest
import yaml

# Ray starts a local cluster per module: these run alone (`make sweep-check`), not beside the
# xdist workers of `make test`, where two clusters on two cores starved each other.
pytestmark = pytest.mark.sweep

ray = pytest.importorskip("ray", reason="the sweep tests need the sweep extra: pip install -e '.[sweep]'")
pytest.importorskip("ray.tune", reason="the sweep tests need ray[tune]: pip install -e '.[sweep]'")
pytest.importorskip("optuna", reason="the sweep tests need optuna: pip install -e '.[sweep]'")

from ray.tune import Callback  # noqa: E402
from stable_baselines3 import PPO  # noqa: E402

from sb3_rpmat.experiment import load_hyperparams, sweep  # noqa: E402
from sb3_rpmat.experiment.sweep import summary as sweep_summary  # noqa: E402
from sb3_rpmat.experiment.sweep.space import to_hyperparams  # noqa: E402

ROOT = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(ROOT))
import train  # noqa: E402

#: 4 envs x 64 steps per update, two epochs of two minibatches, an evaluation every 1024 steps
TINY = dict(hyperparams=["n_envs:4", "n_steps:64", "batch_size:128", "n_epochs:2"], eval_freq=1024,
            eval_episodes=2, save_freq=0)
QUIET = ["--no-progress", "--verbose", "0"]


@pytest.fixture(scope="module")
def local_ray():
    """One local Ray for the module, sized like CI: 2 CPUs, so two 1-CPU trials at a time."""
    ray.init(address="local", num_cpus=2, include_dashboard=False, log_to_driver=False)
    yield
    ray.shutdown()


def grid(folder: Path, **kwargs) -> sweep.SweepOptions:
    return sweep.SweepOptions(log_folder=str(folder), **{**TINY, **kwargs})


def run_folders(folder: Path) -> list[Path]:
    return sorted(p.parent for p in folder.glob("*/*/config.yml") if p.parent.parent.name != "sweeps")


def steps_of(run_dir: Path) -> int:
    config = yaml.safe_load((run_dir / "config.yml").read_text())
    return PPO.load(run_dir / f"{config['env']}.zip", device="cpu").num_timesteps


def most_at_once(folders: list[Path]) -> int:
    """The most runs alive at one moment: each run lives from its config.yml (written first) to its final zip."""
    events = []
    for run_dir in folders:
        env = yaml.safe_load((run_dir / "config.yml").read_text())["env"]
        events += [((run_dir / "config.yml").stat().st_mtime, 1), ((run_dir / f"{env}.zip").stat().st_mtime, -1)]
    alive = most = 0
    for _, change in sorted(events):  # at the same instant an end (-1) sorts before a start
        alive += change
        most = max(most, alive)
    return most


@pytest.mark.slow
def test_grid_runs_as_many_trials_at_a_time_as_asked(local_ray, tmp_path):
    """2 algos x 2 envs x 2 seeds: the same eight runs one and two at a time (2 CPUs). How much faster two
    at a time is depends on the load, so the wall times are printed, not asserted."""
    options = dict(algos=["rpmat", "mappo"], envs=["order_game", "spread"], seeds=[0, 1], n_timesteps=2048)
    walls = {}
    for concurrent in (1, 2):
        start = time.perf_counter()
        result = sweep.run_sweep(grid(tmp_path / f"c{concurrent}", concurrent=concurrent, **options))
        walls[concurrent] = time.perf_counter() - start
        assert [r.status for r in result.rows] == ["finished"] * 8
        assert {r.config for r in result.rows} == {f"{a} {e} seed {s}" for a in ("rpmat", "mappo")
                                                  for e in ("order_game", "spread") for s in (0, 1)}
        folders = run_folders(tmp_path / f"c{concurrent}")
        assert len(folders) == 8 and all(steps_of(p) == 2048 for p in folders)
        assert most_at_once(folders) == concurrent
    print(f"grid of 8: one at a time {walls[1]:.1f} s, two at a time {walls[2]:.1f} s, ratio {walls[2] / walls[1]:.2f}")


class KillWorkerOnce(Callback):
    """SIGKILL the worker of the first trial that reports an evaluation before its last step."""

    def on_trial_result(self, iteration, trials, trial, result, **info):
        if not result.get("finished") and not os.environ.get("SWEEP_TEST_KILLED"):
            os.environ["SWEEP_TEST_KILLED"] = f"{result['pid']}:{result['timesteps']}"
            os.kill(result["pid"], signal.SIGKILL)


def test_killed_worker_resumes_from_its_checkpoint_to_the_full_step_count(local_ray, tmp_path, monkeypatch):
    monkeypatch.delenv("SWEEP_TEST_KILLED", raising=False)
    result = sweep.run_sweep(grid(tmp_path, algos=["mappo"], envs=["order_game"], n_timesteps=4096),
                             callbacks=[KillWorkerOnce()])
    pid, killed_at = map(int, os.environ["SWEEP_TEST_KILLED"].split(":"))
    assert killed_at == 1024
    (row,) = result.rows
    assert (row.status, row.timesteps) == ("finished", 4096)
    (run_dir,) = run_folders(tmp_path)  # the restarted trial went on in its own folder
    assert steps_of(run_dir) == 4096
    commands = (run_dir / "command.txt").read_text().splitlines()
    assert len(commands) == 2 and "-i" in commands[1] and commands[1].split("-i ")[1].startswith(
        str(run_dir / "rl_model_1024_steps.zip"))
    with np.load(run_dir / "evaluations.npz") as data:
        assert data["timesteps"].tolist() == [1024, 2048, 3072, 4096]  # none lost, none repeated
    state = json.loads((run_dir / "sweep.json").read_text())
    assert state["status"] == "finished" and state["timesteps"] == 4096
    assert not list(run_dir.glob("rl_model_*")), "the trial's own evaluation checkpoints are cleaned up"


def test_second_invocation_of_the_same_grid_runs_nothing(local_ray, tmp_path):
    options = grid(tmp_path, algos=["mappo"], envs=["order_game", "spread"], seeds=[0], n_timesteps=1024)
    first = sweep.run_sweep(options)
    assert len(first.started) == 2 and [r.status for r in first.rows] == ["finished"] * 2
    folders = run_folders(tmp_path)
    stamps = {p: (p / "evaluations.npz").stat().st_mtime_ns for p in folders}
    second = sweep.run_sweep(options)
    assert second.name == first.name and second.started == []
    assert [(r.trial, r.status, r.timesteps, r.run_dir) for r in second.rows] == \
           [(r.trial, r.status, r.timesteps, r.run_dir) for r in first.rows]
    assert run_folders(tmp_path) == folders
    assert {p: (p / "evaluations.npz").stat().st_mtime_ns for p in folders} == stamps
    assert all(len((p / "command.txt").read_text().splitlines()) == 1 for p in folders)
    assert (second.folder / "summary.md").read_text().count("| finished |") == 2
    # a rerun that asks for another concurrency would silently keep the old one: refused, nothing touched
    with pytest.raises(sweep.ExperimentError, match=r"--concurrent 1 \(it started with None\)"):
        sweep.run_sweep(dataclasses.replace(options, concurrent=1))
    assert {p: (p / "evaluations.npz").stat().st_mtime_ns for p in folders} == stamps


def test_search_writes_a_section_that_train_reproduces(local_ray, tmp_path):
    options = sweep.SweepOptions(
        tune=True, algos=["rpmat"], envs=["order_game"], seeds=[0], trials=4, n_timesteps=1024, eval_freq=512,
        eval_episodes=2, save_freq=0, hyperparams=["n_epochs:2"], log_folder=str(tmp_path / "logs"))
    result = sweep.run_sweep(options)
    assert len(result.rows) == 4 and result.best is not None
    assert {r.status for r in result.rows} <= {"finished", "stopped early"}
    best = result.best
    assert best.final_return == max(r.final_return for r in result.rows if r.status == "finished")
    # the trial trained what Optuna sampled (n_epochs fixed by --hyperparams)
    (row,) = [r for r in result.rows if r.trial.endswith(best.trial.rsplit("_", 1)[-1])]
    sampled = {k: v for k, v in (w.split("=", 1) for w in row.config.split()[4:])}
    hp = best.config["hyperparams"]
    assert hp["n_epochs"] == 2 and "n_epochs" not in sampled
    assert f"{hp['learning_rate']:.3g}" == sampled["learning_rate"]
    assert f"{hp['n_envs']}x{hp['n_steps']}" == sampled["rollout"]
    assert hp["batch_size"] == hp["n_envs"] * hp["n_steps"] // int(sampled["minibatches"])
    assert f"{hp['policy_kwargs']['score_scale']:.3g}" == sampled["policy_kwargs.score_scale"]
    # the first trial trained the preset's own settings, and the summary says so
    assert [r.origin for r in result.rows] == ["preset", "sampled", "sampled", "sampled"]
    preset = load_hyperparams("rpmat", "order_game")
    assert f"learning_rate={preset['learning_rate']:.3g}" in result.rows[0].config.split()
    assert "| preset |" in (result.folder / "summary.md").read_text()
    # curves.png draws each trial's own evaluations: the last point is the summary's final return
    curves = sweep_summary.trial_curves(result.rows)
    assert [row.trial for row, _ in curves] == [r.trial for r in result.rows]
    for row, run in curves:
        assert run.path == Path(row.run_dir) and run.timesteps[-1] == row.timesteps
        assert run.values[-1] == pytest.approx(row.final_return)
    assert (result.folder / "curves.png").stat().st_size > 10_000

    # -conf best.yml and the --hyperparams command both give a run with the trial's configuration
    conf = train.main(["--algo", "rpmat", "--env", "order_game", "--seed", "0", "-conf", str(best.path),
                       "-f", str(tmp_path / "conf"), *QUIET])
    pairs = train.main([*best.command, "-f", str(tmp_path / "pairs"), *QUIET])
    for run in (conf, pairs):
        config = yaml.safe_load((run["run_dir"] / "config.yml").read_text())
        assert config["hyperparams"] == best.config["hyperparams"]
        assert (config["algo"], config["env"], config["seed"], config["env_kwargs"]) == \
               (best.config["algo"], best.config["env"], best.config["seed"], best.config["env_kwargs"])
    assert yaml.safe_load(best.path.read_text()) == {"order_game": best.config["hyperparams"]}
    assert to_hyperparams({"rollout": "16x32", "minibatches": 4}, {}) == {"n_envs": 16, "n_steps": 32,
                                                                          "batch_size": 128}


def test_search_refuses_to_overwrite_and_bad_spaces_fail_early(local_ray, tmp_path):
    bad = tmp_path / "space.yml"
    bad.write_text("default:\n  learning_rat: {loguniform: [1.0e-5, 1.0e-3]}\n")
    options = sweep.SweepOptions(tune=True, algos=["mappo"], envs=["order_game"], space=str(bad),
                                 log_folder=str(tmp_path), n_timesteps=1024, eval_freq=512)
    with pytest.raises(sweep.ExperimentError, match=r"unknown keyword argument\(s\) learning_rat"):
        sweep.run_sweep(options)
    with pytest.raises(sweep.ExperimentError, match="nothing to resume"):
        sweep.run_sweep(sweep.SweepOptions(tune=True, algos=["mappo"], envs=["order_game"], resume=True,
                                           log_folder=str(tmp_path)))
    with pytest.raises(sweep.ExperimentError, match="one --algo"):
        sweep.run_sweep(sweep.SweepOptions(tune=True, algos=["mappo", "rpmat"], log_folder=str(tmp_path)))


@pytest.mark.slow
def test_ctrl_c_saves_every_trial_and_the_same_command_finishes_them(tmp_path):
    """sweep.py in its own process: SIGINT after the first evaluations, then the same command again."""
    command = [sys.executable, str(ROOT / "sweep.py"), "--algos", "mappo", "--envs", "order_game", "--seeds", "0", "1",
               "-n", "40000", "-f", str(tmp_path), "--hyperparams", "n_envs:4", "n_steps:64", "batch_size:128",
               "n_epochs:2", "--eval-freq", "1024", "--eval-episodes", "2", "--save-freq", "0"]
    env = dict(os.environ, OMP_NUM_THREADS="1")
    proc = subprocess.Popen(command, stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True, env=env)
    deadline = time.monotonic() + 120
    while len([p for p in tmp_path.glob("mappo/*/evaluations.npz")]) < 2:
        assert time.monotonic() < deadline and proc.poll() is None, "no evaluations within 120 s"
        time.sleep(0.5)
    proc.send_signal(signal.SIGINT)
    out, _ = proc.communicate(timeout=180)
    assert proc.returncode == 0, out
    assert "2 trial(s) saved their checkpoints" in out and "interrupted" in out
    folders = run_folders(tmp_path)
    assert len(folders) == 2
    saved = {}
    for run_dir in folders:
        state = json.loads((run_dir / "sweep.json").read_text())
        assert state["status"] == "interrupted"
        with np.load(run_dir / "evaluations.npz") as data:
            last_eval = int(data["timesteps"][-1])
        (checkpoint,) = [p for p in run_dir.glob("rl_model_*_steps.zip") if p.name != state["own_checkpoint"]]
        saved[run_dir] = int(checkpoint.name.split("_")[2])
        assert last_eval <= saved[run_dir] < 40000  # the interrupt checkpoint: nothing since the evaluation lost

    out = subprocess.run(command, capture_output=True, text=True, env=env, timeout=300).stdout
    assert "continuing" in out
    assert run_folders(tmp_path) == folders
    for run_dir in folders:  # train.py -i goes on from the interrupt step in whole rollouts (4 x 64 steps)
        assert 40000 <= steps_of(run_dir) < 40000 + 256
        commands = (run_dir / "command.txt").read_text().splitlines()
        assert len(commands) == 2 and f"rl_model_{saved[run_dir]}_steps.zip" in commands[1]
