"""Train one of the presets (RPMAT, its ablations, MAT, PMAT, MAPPO, IPPO) on a registered env.

``train.py`` at the repository's root and ``python -m sb3_rpmat.experiment.train`` run :func:`main`;
a sweep trial calls :func:`run` with its hooks.

    python train.py --env ant8x1                                  # RPMAT, defaults from sb3_rpmat/hyperparams/rpmat.yml
    python train.py --algo mappo --env order_game --env-kwargs n_agents:2 --seed 1
    python train.py --algo mat --env ant8x1 -n 2e5 --hyperparams learning_rate:lin_5e-4 "policy_kwargs:dict(n_embd=32)"
    python train.py -i logs/rpmat/ant8x1_1                        # resume from the newest complete checkpoint
    python train.py -i logs/rpmat/ant8x1_1/rl_model_400000_steps.zip -n 2e6   # from this one, to a new total

Everything lands in a run folder logs/<algo>/<env>_<k>/ (see sb3_rpmat/experiment/__init__.py).
Every evaluation saves the latest state (model, optimizer, statistics, step count), so a run
killed without warning resumes from its last evaluation; Ctrl-C / SIGTERM save one at once.
Resuming loads a zip, which runs pickled code: only load checkpoints you trust.
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

import numpy as np
import torch as th
from stable_baselines3.common.callbacks import CallbackList

from sb3_rpmat import experiment
from sb3_rpmat.experiment.errors import ExperimentError
from sb3_rpmat.experiment.hyperparams import make_model
from sb3_rpmat.presets import ALGOS, get_spec


def parse_args(argv: list[str] | None = None) -> argparse.Namespace:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    arg = parser.add_argument
    arg("--algo", default=None, help=f"algorithm preset, one of: {', '.join(ALGOS)} (default: rpmat)")
    arg("--env", default=None, help="registered env name, see envs.list_envs() (default: ant8x1)")
    arg("-n", "--n-timesteps", type=lambda s: int(float(s)), default=None,
        help="total env steps (default: the hyperparameter file's; on resume, the total to reach)")
    arg("--seed", type=int, default=None, help="random seed (default: drawn at random and saved in config.yml)")
    arg("-f", "--log-folder", default=None,
        help="root of the run folders <log-folder>/<algo>/<env>_<k>/ (default: logs)")
    arg("--n-envs", type=int, default=None, help="number of parallel training envs (default: the file's)")
    arg("--vec-env", choices=experiment.VEC_ENV_CHOICES, default=None,
        help="vectorised env: dummy (one process), subproc (SB3, a process per env), batched (worker processes "
             "with several envs each; the transformer presets act for one env group while the other steps), jax "
             "(SMAX: every env in one batched JAX state) or auto (jax for smax_*, subproc for grf_*, else dummy); "
             "default: auto, on resume the run's own (config.yml)")
    arg("--eval-freq", type=int, default=None, help="evaluate every N env steps; <= 0 disables (default: the file's)")
    arg("--eval-episodes", type=int, default=None, help="episodes per evaluation (default: the file's)")
    arg("--eval-sampled", action=argparse.BooleanOptionalAction, default=None,
        help="each evaluation also plays its episodes with sampled actions, saved beside the greedy ones in "
             "evaluations.npz (sampled_results, sampled_successes); default: the file's (on for grf_*)")
    arg("--save-freq", type=int, default=None, help="checkpoint every N env steps; <= 0 disables (default: the file's)")
    arg("-tb", "--tensorboard-log", default=None,
        help="TensorBoard root folder (default: the run folder, when tensorboard is installed)")
    arg("--hyperparams", nargs="+", default=(), metavar="KEY:VALUE",
        help="override hyperparameters; values are YAML, e.g. gamma:0.9 'policy_kwargs:dict(n_embd=32)'")
    arg("--env-kwargs", nargs="+", default=(), metavar="KEY:VALUE", help="keyword arguments for envs.make_env")
    arg("-conf", "--conf-file", default=None,
        help="hyperparameter YAML to use instead of sb3_rpmat/hyperparams/<algo>.yml")
    arg("--device", default="cpu",
        help="torch device: cpu (default, the tested path: the networks are small), cuda, or auto (SB3's default)")
    arg("-i", "--trained-agent", default=None, metavar="RUN_FOLDER_OR_ZIP",
        help="resume a run: its folder (the newest complete checkpoint) or a checkpoint zip inside it; "
             "the run's config.yml holds its settings (loading runs pickled code)")
    arg("--progress", action=argparse.BooleanOptionalAction, default=True,
        help="a progress bar with the latest mean episode return, win rate and evaluation (a line a minute "
             "when the output is not a terminal)")
    arg("--threads", type=int, default=1, help="torch CPU threads (0: torch's default; the networks are tiny)")
    arg("-v", "--verbose", type=int, nargs="?", const=1, default=0,
        help="0: the progress bar only (default), 1 (-v): also SB3's table at every rollout and each evaluation")
    return parser.parse_args(argv)


#: flags a resume takes from config.yml: (flag, attribute, the config value's key, its default)
RESUME_FIXED = (("--seed", "seed", "seed", None), ("--n-envs", "n_envs", "n_envs", 1),
                ("--eval-freq", "eval_freq", "eval_freq", 0), ("--eval-episodes", "eval_episodes", "eval_episodes", 5),
                ("--save-freq", "save_freq", "save_freq", 0), ("--eval-sampled", "eval_sampled", "eval_sampled", False))


def resume_point(args: argparse.Namespace) -> tuple[Path, Path, dict]:
    """``-i``: the checkpoint to resume from, its run folder and config; refuse the flags the run fixed."""
    given = Path(args.trained_agent)
    if not given.exists():
        raise ExperimentError(f"-i {given}: not found")
    run_dir = given if given.is_dir() else given.parent
    config = experiment.read_config(run_dir)
    hp = dict(config.get("hyperparams") or {})
    for flag, value, saved in (("--algo", args.algo, config["algo"]), ("--env", args.env, config["env"])):
        if value is not None and value != saved:
            raise ExperimentError(f"{flag} {value} differs from the run being resumed ({saved}); drop it")
    for flag, attr, key, default in RESUME_FIXED:
        value, saved = getattr(args, attr), (config if key == "seed" else hp).get(key, default)
        if value is not None and value != saved:
            raise ExperimentError(f"{flag} {value} differs from the run being resumed ({saved} in its config.yml); "
                                  "drop it, or start a new run")
    if args.log_folder is not None:
        raise ExperimentError(f"-i resumes in the run's own folder {run_dir}: drop -f")
    if args.hyperparams or args.env_kwargs or args.conf_file:
        raise ExperimentError("-i resumes with the run's config.yml: drop --hyperparams, --env-kwargs and -conf")
    if given.is_dir():
        return experiment.resume_checkpoint(run_dir, bool(hp.get("normalize"))), run_dir, config
    problem = experiment.checkpoint_problem(given, bool(hp.get("normalize")))
    if problem is not None:
        raise ExperimentError(f"cannot resume from {given}: {problem} (-i {run_dir} picks the newest complete one)")
    return given, run_dir, config


def run(args: argparse.Namespace, argv: list[str], hooks: experiment.RunHooks | None = None) -> dict:
    """Train; return {"model", "run_dir", "path", "interrupted"}. ``hooks``: what a sweep trial adds (RunHooks)."""
    if args.threads > 0:
        th.set_num_threads(args.threads)
    resume = args.trained_agent is not None

    # 1. what to train: a new run from sb3_rpmat/hyperparams/<algo>.yml, or the config of the run being resumed
    if resume:
        checkpoint, run_dir, config = resume_point(args)
        algo, env_name, seed = config["algo"], config["env"], int(config["seed"])
        hp, env_kwargs = dict(config["hyperparams"]), dict(config.get("env_kwargs") or {})
        vec_env = args.vec_env or config.get("vec_env", "auto")  # the run's own, unless told otherwise
        if args.n_timesteps is not None:
            hp["n_timesteps"] = args.n_timesteps
    else:
        algo, env_name = args.algo or "rpmat", args.env or "ant8x1"
        hp = experiment.load_hyperparams(algo, env_name, args.conf_file)
        hp = experiment.merge(hp, experiment.parse_pairs(args.hyperparams))
        for key in ("n_timesteps", "n_envs", "eval_freq", "eval_episodes", "eval_sampled", "save_freq"):
            if getattr(args, key) is not None:
                hp[key] = getattr(args, key)
        cli_env_kwargs = experiment.parse_pairs(args.env_kwargs, "--env-kwargs")
        env_kwargs = experiment.merge(hp.pop("env_kwargs", {}) or {}, cli_env_kwargs)
        experiment.validate_hyperparams(algo, hp)
        experiment.check_env_name(env_name, env_kwargs)
        seed = args.seed if args.seed is not None else int(np.random.randint(2**31 - 1))
        vec_env = args.vec_env or "auto"
        experiment.resolve_vec_env(env_name, vec_env, int(hp.get("n_envs", 1)))  # fails before the run folder exists
        run_dir = experiment.new_run_dir(args.log_folder or "logs", algo, env_name)
        experiment.save_config(run_dir, dict(algo=algo, env=env_name, env_kwargs=env_kwargs, seed=seed, vec_env=vec_env,
                                             hyperparams=hp))
    if hooks is not None:
        hooks.on_run_dir(run_dir)
    n_timesteps, n_envs = int(hp["n_timesteps"]), int(hp.get("n_envs", 1))
    algo_kwargs, policy_kwargs = experiment.model_kwargs(hp)

    # 2. the model (a resumed one keeps its num_timesteps, schedules and optimizer state)
    model = None
    if resume:
        model = experiment.load_for_training(algo, checkpoint, args.device)
        if model.num_timesteps >= n_timesteps:
            raise ExperimentError(f"{checkpoint} already has {model.num_timesteps} steps; pass -n with a larger total")
        if hp != config["hyperparams"]:  # -n: the run's total is now the new one (experiment.is_finished reads it)
            experiment.save_config(run_dir, {**config, "hyperparams": hp})
    done_steps = model.num_timesteps if model is not None else 0

    # 3. envs: monitored training envs (+ normalisation), an evaluation env sharing the statistics
    stats = experiment.vecnormalize_path(checkpoint) if resume and hp.get("normalize") else None
    overlap = get_spec(algo).algo.endswith(":RPMAT")  # the transformer presets act while envs step
    env = experiment.make_env(env_name, env_kwargs, n_envs, seed + done_steps, vec_env, monitor_dir=run_dir,
                              append_monitor=resume, normalize=bool(hp.get("normalize")),
                              normalize_kwargs=hp.get("normalize_kwargs"), stats_path=stats, overlap=overlap)
    eval_freq, save_freq = int(hp.get("eval_freq", 0)), int(hp.get("save_freq", 0))
    eval_env = None
    if eval_freq > 0:
        eval_env = experiment.make_env(env_name, env_kwargs, 1, seed + 10_000 + done_steps,
                                       normalize=bool(hp.get("normalize")), normalize_kwargs=hp.get("normalize_kwargs"),
                                       training=False)
    tensorboard_log = experiment.tensorboard_dir(args.tensorboard_log, run_dir)
    if model is None:
        try:
            model = make_model(algo, env, policy_kwargs, seed=seed, device=args.device, verbose=args.verbose,
                               tensorboard_log=tensorboard_log, **algo_kwargs)
        except (ValueError, TypeError, AssertionError) as exc:  # e.g. batch_size larger than the rollout
            experiment.remove_run_dir(run_dir)
            raise ExperimentError(f"cannot build {algo} with these hyperparameters: {exc}".splitlines()[0]) from None
    else:
        experiment.check_spaces(model, env, f"env {env_name!r}")
        model.set_env(env)
        model.tensorboard_log, model.verbose = tensorboard_log, args.verbose

    # 4. learn, with checkpoints, evaluations and Ctrl-C / SIGTERM handling
    callback, interrupt, evaluation = experiment.make_callbacks(
        run_dir, n_envs, eval_env, eval_freq, int(hp.get("eval_episodes", 5)), save_freq,
        resume_at=done_steps if resume else None, verbose=args.verbose, hooks=hooks,
        resumed_from=checkpoint if resume else None, eval_sampled=bool(hp.get("eval_sampled", False)),
    )
    experiment.append_command(run_dir, argv)
    what = f"{algo} on {env_name}" + (f" {env_kwargs}" if env_kwargs else "")
    print(f"{'resuming' if resume else 'training'} {what}, seed {seed}: {done_steps} -> {n_timesteps} steps"
          + (f" from {checkpoint.name}" if resume else "") + f", run folder {run_dir}", flush=True)
    if args.progress:
        callback = CallbackList([callback, experiment.TrainingProgress(evaluation)])
    model.learn(n_timesteps - done_steps, callback=callback, reset_num_timesteps=not resume, tb_log_name="tb")

    # 5. save and say where things went
    if interrupt.requested is not None:
        path = experiment.save_checkpoint(model, run_dir)
        if isinstance(evaluation, experiment.RunEvalCallback) and evaluation.latest.previous != path:
            evaluation.latest.discard()  # the interrupt checkpoint supersedes the latest evaluation's
        print(f"\ninterrupted at {model.num_timesteps} steps; checkpoint saved to {path}")
        print(f"resume with:\n    python train.py -i {run_dir}")
        result = dict(model=model, run_dir=run_dir, path=path, interrupted=True)
    else:
        path = experiment.save_model(model, run_dir / f"{env_name}.zip")
        if isinstance(evaluation, experiment.RunEvalCallback):
            evaluation.latest.discard()  # the final model supersedes the latest evaluation's checkpoint
        result = dict(model=model, run_dir=run_dir, path=path, interrupted=False)
    print(f"\nrun folder   {run_dir}")
    print(f"model        {path}" + ("  (+ normalisation statistics)" if model.get_vec_normalize_env() else ""))
    if evaluation is not None and evaluation.evaluations_results:
        last = evaluation.evaluations_results[-1]
        rate = ""
        if evaluation.evaluations_successes:  # SMAX's win rate, GRF's score rate: the paper's metric
            rate = f"{experiment.success_label(env_name)} {np.mean(evaluation.evaluations_successes[-1]):.2f}, "
        print(f"evaluations  {run_dir / 'evaluations.npz'}: {len(evaluation.evaluations_results)}, last at "
              f"{evaluation.evaluations_timesteps[-1]} steps: {rate}return {np.mean(last):.2f} "
              f"+/- {np.std(last):.2f}; best {evaluation.best_mean_reward:.2f} (best_model.zip)")
        sampled = evaluation.sampled.last() if isinstance(evaluation, experiment.RunEvalCallback) \
            and evaluation.sampled is not None else None
        if sampled is not None:
            sampled_rate = "" if sampled[1] is None else f"{experiment.success_label(env_name)} {sampled[1]:.2f}, "
            print(f"             with sampled actions: {sampled_rate}return {sampled[0]:.2f}")
    if tensorboard_log:
        print(f"tensorboard  tensorboard --logdir {tensorboard_log}")
    print(f"evaluate     python evaluate.py {run_dir}")
    env.close()
    if eval_env is not None:
        eval_env.close()
    return result


def main(argv: list[str] | None = None) -> dict:
    """``train.py``'s command line: parse ``argv`` (default: ``sys.argv[1:]``), train, exit 2 on a user error."""
    argv = sys.argv[1:] if argv is None else argv
    args = parse_args(argv)
    try:
        return run(args, ["train.py", *argv])
    except ExperimentError as exc:
        print(f"train.py: error: {exc}", file=sys.stderr)
        raise SystemExit(2) from None


if __name__ == "__main__":
    main()
