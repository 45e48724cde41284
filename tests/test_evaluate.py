"""evaluate.py: loading runs and zips with PPO.load, metrics, order statistics, videos, bad input."""

from __future__ import annotations

import os
import shutil
import subprocess
import sys
import zipfile
from pathlib import Path

import numpy as np
import pytest
import torch as th
import yaml
from stable_baselines3.common.vec_env import DummyVecEnv

import envs
from sb3_rpmat import experiment
from sb3_rpmat.analysis import orders
from sb3_rpmat.experiment import ExperimentError, make_model
from sb3_rpmat.nn.role_encoder import RoleOutput

ROOT = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(ROOT))
import evaluate  # noqa: E402
import train  # noqa: E402

GAME = {"n_agents": 2, "episode_length": 4}


def _train(algo: str, folder: Path) -> Path:
    argv = ["--algo", algo, "--env", "order_game", "--env-kwargs", "n_agents:2", "episode_length:4", "-n", "256",
            "--hyperparams", "n_envs:2", "n_steps:32", "batch_size:32", "n_epochs:1", "--eval-freq", "128",
            "--eval-episodes", "2", "--save-freq", "128", "--no-progress", "--verbose", "0", "--seed", "0",
            "-f", str(folder)]
    return train.main(argv)["run_dir"]


@pytest.fixture(scope="module")
def runs(tmp_path_factory) -> dict[str, Path]:
    folder = tmp_path_factory.mktemp("logs")
    return {algo: _train(algo, folder) for algo in ("rpmat", "mappo")}


def test_evaluate_run_folder(runs, capsys):
    result = evaluate.main([str(runs["rpmat"]), "-n", "6"])
    assert len(result["returns"]) == 6 and set(result["lengths"].tolist()) == {4}
    assert np.all((result["returns"] >= 0) & (result["returns"] <= 4))  # reward per step is in [0, 1]
    out = capsys.readouterr().out
    assert "6 deterministic episodes: return" in out and "reward per step" in out


def test_evaluate_with_a_sampled_order_and_greedy_actions(runs, capsys):
    result = evaluate.main([str(runs["rpmat"]), "-n", "4", "--sample", "roles", "order"])
    assert len(result["returns"]) == 4
    assert "4 deterministic (sampled: order, roles) episodes" in capsys.readouterr().out


@pytest.mark.parametrize("flags, checkpoint", [([], "order_game.zip"), (["--best"], "best_model.zip"),
                                                (["--last-checkpoint"], "rl_model_256_steps.zip")])
def test_which_checkpoint(runs, flags, checkpoint):
    run = experiment.load_run(runs["mappo"], {"--best": "best", "--last-checkpoint": "last"}.get(
        flags[0] if flags else "", "final"))
    assert run.checkpoint.name == checkpoint
    result = evaluate.main([str(runs["mappo"]), "-n", "2", "--stochastic", *flags])
    assert len(result["returns"]) == 2


def test_zip_inside_and_outside_a_run_folder(runs, tmp_path, capsys):
    assert len(evaluate.main([str(runs["rpmat"] / "rl_model_128_steps.zip"), "-n", "2"])["returns"]) == 2
    bare = tmp_path / "model.zip"
    shutil.copy(runs["rpmat"] / "order_game.zip", bare)
    with pytest.raises(SystemExit):
        evaluate.main([str(bare)])
    assert "pass --env" in capsys.readouterr().err
    result = evaluate.main([str(bare), "--env", "order_game", "--env-kwargs", "n_agents:2", "episode_length:4",
                            "-n", "2"])
    assert len(result["returns"]) == 2


def _bad_run_folder(runs: Path, tmp_path: Path, algo: str) -> Path:
    copy = tmp_path / "copy"
    shutil.copytree(runs, copy)
    config = yaml.safe_load((copy / "config.yml").read_text())
    config["algo"] = algo
    (copy / "config.yml").write_text(yaml.safe_dump(config))
    return copy


def _not_a_model(tmp_path: Path) -> Path:
    path = tmp_path / "broken.zip"
    with zipfile.ZipFile(path, "w") as zf:
        zf.writestr("data", "{not json")
    return path


@pytest.mark.parametrize(
    "make_argv, message",
    [
        (lambda runs, tmp: [str(tmp / "missing.zip")], "not found"),
        (lambda runs, tmp: [str(tmp / "garbage.zip"), "--env", "order_game"], "is not a model zip"),
        (lambda runs, tmp: [str(_not_a_model(tmp)), "--env", "order_game"], "cannot load"),
        (lambda runs, tmp: [str(runs["rpmat"]), "--env-kwargs", "n_agents:3"], "observation space mismatch"),
        (lambda runs, tmp: [str(runs["rpmat"]), "--env", "spread"], "space mismatch"),
        (lambda runs, tmp: [str(_bad_run_folder(runs["rpmat"], tmp, "nope"))], "unknown algorithm 'nope'"),
        (lambda runs, tmp: [str(tmp)], "no config.yml"),
        (lambda runs, tmp: [str(runs["mappo"]), "--orders"], "no order to report"),
        (lambda runs, tmp: [str(runs["mappo"]), "--sample", "order"], "--sample needs a transformer preset"),
        (lambda runs, tmp: [str(runs["rpmat"]), "-n", "1", "--video", str(tmp / "v.gif")], "cannot render"),
        (lambda runs, tmp: [], "give a run folder"),
        (lambda runs, tmp: ["--report", str(tmp)], "no evaluations.npz"),
    ],
)
def test_bad_input_is_one_line_and_nonzero(runs, tmp_path, capsys, make_argv, message):
    (tmp_path / "garbage.zip").write_bytes(b"this is not a zip file")
    with pytest.raises(SystemExit) as exc:
        evaluate.main(make_argv(runs, tmp_path))
    assert exc.value.code != 0
    err = capsys.readouterr().err.strip()
    assert message in err and len(err.splitlines()) == 1, err


def test_bad_input_subprocess_has_no_traceback(tmp_path):
    proc = subprocess.run([sys.executable, str(ROOT / "evaluate.py"), str(tmp_path / "missing.zip")],
                          cwd=ROOT, capture_output=True, text=True, timeout=120)
    assert proc.returncode == 2
    assert proc.stderr.strip().splitlines()[-1] == f"evaluate.py: error: {tmp_path / 'missing.zip'} not found"
    assert "Traceback" not in proc.stderr


# ----------------------------------------------------------------------------- order statistics
def _order_env(n_envs: int = 3, seed: int = 5, **game):
    return experiment.make_env("order_game", {**GAME, **game}, n_envs=n_envs, seed=seed)


def _hand_count_leader_first(n_envs: int, seed: int, n_steps_per_env: int, first_agent: int) -> int:
    """Steps whose leader is ``first_agent``: the leaders do not depend on the actions, so replay the envs."""
    venv = _order_env(n_envs, seed)
    venv.reset()
    count = 0
    for _ in range(n_steps_per_env):
        leaders = [e.unwrapped.par_env.leader for e in venv.envs]
        count += sum(int(leader == first_agent) for leader in leaders)
        venv.step(np.zeros((n_envs, 2), dtype=np.int64))
    return count


def test_orders_fixed_order_is_diagonal_and_leader_first_matches_hand_count():
    venv = _order_env()
    model = make_model("mat", venv, n_steps=8, batch_size=8)
    stats = orders.collect_order_stats(model, venv, n_episodes=6)
    steps_per_env = stats.n_steps // 3
    np.testing.assert_array_equal(stats.agent_position, np.diag([stats.n_steps] * 2))  # agent k at position k
    assert stats.role_position is None
    assert stats.leader_steps == stats.n_steps
    assert stats.leader_first == _hand_count_leader_first(3, 5, steps_per_env, first_agent=0)
    # a fixed order tells nothing about the leader: the best guess is the more frequent leader
    led_by_0 = stats.leader_first / stats.leader_steps
    assert stats.leader_from_first_rate == pytest.approx(max(led_by_0, 1 - led_by_0))


def test_orders_counts_are_permutations_and_fix_roles_are_agent_ids(tmp_path):
    venv = _order_env()
    model = make_model("rpmat_fix", venv, n_steps=8, batch_size=8)
    stats = orders.collect_order_stats(model, venv, n_episodes=6, deterministic=False)
    assert stats.n_episodes >= 6 and stats.n_steps % 4 == 0
    for axis in (0, 1):  # every step puts each agent at one position and one agent at each position
        np.testing.assert_array_equal(stats.agent_position.sum(axis=axis), [stats.n_steps] * 2)
    np.testing.assert_array_equal(stats.role_position, stats.agent_position)  # RPMAT-Fix: role = agent id
    assert 0.0 <= stats.leader_first_rate <= 1.0
    assert "leader-first rate" in stats.markdown() and "| agent 1 |" in stats.markdown()
    png = orders.plot_order_stats(stats, tmp_path / "orders.png", title="rpmat_fix")
    assert png.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"


def test_evaluate_orders_flag_writes_heat_map(runs, tmp_path, capsys):
    result = evaluate.main([str(runs["rpmat"]), "-n", "4", "--orders", "--out", str(tmp_path / "out")])
    stats = result["orders"]
    assert stats.role_position is not None and stats.role_position.sum() == stats.n_steps * 2
    png = tmp_path / "out" / "orders.png"
    assert png.is_file() and not (runs["rpmat"] / "orders.png").exists()
    out = capsys.readouterr().out
    assert "leader-first rate" in out and f"wrote {png}" in out.splitlines()


@pytest.mark.parametrize("flag, hint", [("--no-deterministic", "use --stochastic"),
                                        ("--deterministic", "drop it"),
                                        ("--orders-png", "--out DIR"), ("--credit-out", "--out DIR")])
def test_gone_flags_say_what_to_use(runs, capsys, flag, hint):
    with pytest.raises(SystemExit) as exc:
        evaluate.main([str(runs["rpmat"]), flag])
    assert exc.value.code == 2
    err = capsys.readouterr().err.strip().splitlines()[-1]
    assert f"{flag} is gone" in err and hint in err


def test_evaluation_progress_counts_episodes(runs, capsys, monkeypatch):
    """Without a terminal (or without tqdm) the progress is a line; with interval 0 one per episode."""
    from sb3_rpmat.experiment import progress

    monkeypatch.setattr(progress, "_tqdm", lambda: None)
    monkeypatch.setattr(progress.Progress.__init__, "__defaults__", (0, None, 0.0, None))  # interval 0
    run = experiment.load_run(runs["rpmat"])
    result = experiment.evaluate(run.model, run.make_env(n_envs=2), n_episodes=4, progress=True)
    lines = [line for line in capsys.readouterr().out.splitlines() if line.startswith("evaluation: ")]
    assert [line.split()[1] for line in lines] == ["1/4", "2/4", "3/4", "4/4"]
    assert lines[-1].endswith(f"return {result['returns'].mean():.3g}")


# ------------------------------------------------------------------------------------- video
def test_video_gif_of_ant(tmp_path):
    pytest.importorskip("imageio")
    venv = DummyVecEnv([lambda: envs.make_env("ant8x1")])
    run_dir = tmp_path / "rpmat" / "ant8x1_1"
    run_dir.mkdir(parents=True)
    make_model("rpmat", venv, n_steps=8, batch_size=8).save(run_dir / "ant8x1.zip")
    experiment.save_config(run_dir, {"algo": "rpmat", "env": "ant8x1", "env_kwargs": {}, "seed": 0,
                                     "hyperparams": {}})
    run = experiment.load_run(run_dir)
    try:
        frames = experiment.record_video(run, tmp_path / "ant.gif", max_frames=3)
    except ExperimentError as exc:  # no EGL on this machine
        pytest.skip(f"headless rendering unavailable: {exc}")
    assert frames == 3 and (tmp_path / "ant.gif").read_bytes()[:3] == b"GIF"
    try:
        import imageio_ffmpeg  # noqa: F401
    except ImportError:
        with pytest.raises(ExperimentError, match="imageio-ffmpeg"):
            experiment.record_video(run, tmp_path / "ant.mp4", max_frames=2)
        return
    import imageio.v2 as imageio

    # MP4 (the video extra): the frames read back, at the env's rate, and far smaller than the GIF
    assert experiment.record_video(run, tmp_path / "ant.mp4", max_frames=12) == 12
    reader = imageio.get_reader(str(tmp_path / "ant.mp4"))
    assert reader.count_frames() == 12
    assert reader.get_meta_data()["fps"] == pytest.approx(run.make_env(n_envs=1).get_attr("metadata")[0]["render_fps"])
    experiment.record_video(run, tmp_path / "ant12.gif", max_frames=12)
    assert (tmp_path / "ant.mp4").stat().st_size < (tmp_path / "ant12.gif").stat().st_size / 3


def _mujoco_env(env) -> object:
    while not hasattr(env, "single_agent_env"):
        env = env.par_env
    return env.single_agent_env.unwrapped


def _lower_quarter_spread(env, x: float) -> float:
    """Brightness spread in the lower quarter of a frame with the torso moved ``x`` metres forward."""
    sim = _mujoco_env(env)
    qpos = sim.data.qpos.copy()
    qpos[0] = x
    sim.set_state(qpos, sim.data.qvel)
    try:
        frame = np.asarray(env.render(), dtype=float)
    except Exception as exc:  # no EGL / OpenGL on this machine
        pytest.skip(f"headless rendering unavailable: {type(exc).__name__}: {exc}")
    return float(frame[3 * frame.shape[0] // 4:].mean(axis=-1).std())


def test_ant_video_floor_reaches_as_far_as_an_episode_goes(monkeypatch):
    """The Ant model draws a 40 m floor; rendered 150 m out, the torso must still stand on a checker floor
    (bright and dark squares in the lower part of the frame), not over the skybox's smooth grey."""
    import mujoco

    monkeypatch.setenv("MUJOCO_GL", os.environ.get("MUJOCO_GL", "egl"))
    ours, stock = (envs.make_env("ant8x1", render_mode="rgb_array") for _ in range(2))
    for env in (ours, stock):
        env.reset(seed=0)
    model = _mujoco_env(stock).model
    floor = mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_GEOM, "floor")
    assert model.geom_size[floor][0] >= 1000  # 20 m/s for a whole episode
    model.geom_size[floor][:2] = 40  # the model's own floor (before the renderer starts: it keeps the plane)
    assert _lower_quarter_spread(ours, 0.0) > 50  # checker squares: black and light grey-green
    assert _lower_quarter_spread(ours, 150.0) > 50  # 150 m out too
    assert _lower_quarter_spread(stock, 150.0) < 25  # where the model's own floor leaves the skybox's gradient
    for env in (ours, stock):
        env.close()


def test_the_rendered_floor_changes_no_physics():
    plain, rendered = envs.make_env("ant8x1"), envs.make_env("ant8x1", render_mode="rgb_array")
    obs_a, _ = plain.reset(seed=3)
    obs_b, _ = rendered.reset(seed=3)
    rng = np.random.default_rng(0)
    contacts = 0
    for _ in range(60):  # the ant falls, lands on the floor and pushes against it
        action = rng.uniform(-1, 1, plain.action_space.shape).astype(plain.action_space.dtype)
        obs_a, reward_a, *_ = plain.step(action)
        obs_b, reward_b, *_ = rendered.step(action)
        np.testing.assert_array_equal(obs_a["obs"], obs_b["obs"])
        assert reward_a == reward_b
        contacts += _mujoco_env(rendered).data.ncon
    assert contacts > 0  # it touched the floor
    plain.close()
    rendered.close()


@pytest.mark.parametrize("seed", [0, 1, 2])
@pytest.mark.parametrize("algo", ["rpmat_window", "rpmat"])
def test_untrained_role_history_does_not_order_by_the_leader_yet(algo, seed):
    """Following the step-0 leader is learned, not built in: RPMAT's role encoder reads the history
    from the start, but untrained its greedy order changes with the step-0 leader in at most a
    quarter of the observations, where training gets it to >= 0.75 (``test_learning.py``; the
    README's runs: 0.83)."""
    model = make_model(algo, _order_env(reveal="first"), n_steps=8, batch_size=8, seed=seed)
    assert orders.order_follows_the_leader(model, GAME["n_agents"], 4) <= 0.25


def test_random_roles_do_not_count_as_following_the_leader(monkeypatch):
    """rpmat_random draws its roles afresh at every call, and here the order is set by role 0 alone,
    so two calls order the agents differently whatever the history. The probe acts both histories
    from one random state: it must read 0 (the history plays no part), and leave the caller's torch
    stream where it was."""
    model = make_model("rpmat_random", _order_env(reveal="first"), n_steps=8, batch_size=8, seed=0)
    monkeypatch.setattr(model.policy.scorer, "forward", lambda roles, o_hat, alive=None: roles[..., 0])
    obs = {key: th.as_tensor(value) for key, value in model.env.reset().items()}
    draws = {tuple(model.policy.act(obs, None, deterministic=True).order[0].tolist()) for _ in range(20)}
    assert len(draws) > 1  # the roles, and so the order, do change from call to call
    th.manual_seed(5)
    expected = th.rand(3)
    th.manual_seed(5)
    assert orders.order_follows_the_leader(model, GAME["n_agents"], 4) == 0.0
    assert th.equal(th.rand(3), expected)


def test_order_follows_the_leader_when_roles_read_the_first_step(monkeypatch):
    """A role encoder that reads the step-0 leader flag, and scores = role 0: the order must follow it."""
    model = make_model("rpmat_window", _order_env(reveal="first"), n_steps=8, batch_size=8, seed=3)
    policy = model.policy
    flag_column = 4  # one-hot of 4 symbols, then the flag

    def flag_roles(obs, memory, role_noise, sample):
        # the window memory's observations (B, H, n, obs_dim), right-aligned: step 0 sits at H - length
        window, length = memory.observations, memory.length
        first_step = window[th.arange(window.shape[0]), window.shape[1] - length]
        logits = th.zeros(*first_step.shape[:2], policy.n_roles)
        logits[..., 0] = 20.0 * first_step[..., flag_column]
        return logits, RoleOutput(logits, logits, length), None

    monkeypatch.setattr(policy, "_role_vectors", flag_roles)
    monkeypatch.setattr(policy.scorer, "forward", lambda roles, o_hat, alive=None: roles[..., 0])
    assert orders.order_follows_the_leader(model, GAME["n_agents"], 4) == 1.0
