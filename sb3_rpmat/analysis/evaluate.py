"""Evaluate a trained run (or a checkpoint zip), show its agent order, record a video, or compare runs.

    python evaluate.py logs/rpmat/ant8x1_1                      # 32 deterministic episodes of the final model
    python evaluate.py logs/rpmat/ant8x1_1 --best --stochastic -n 10
    python evaluate.py logs/rpmat/ant8x1_1 --sample order roles   # greedy actions, sampled order and roles
    python evaluate.py logs/rpmat/order_game_1 --orders         # who acts first; leader-first rate
    python evaluate.py logs/rpmat/order_game_1 --credit --out study/   # RGCA scores vs marginal contributions (Fig. 4)
    python evaluate.py logs/rpmat/ant8x1_1 --video ant.mp4      # headless: MUJOCO_GL=egl (the default on Linux)
    python evaluate.py some.zip --env order_game --env-kwargs n_agents:2
    python evaluate.py --report logs/rpmat logs/mat logs/mappo --out report/

Every file written is printed with its path: orders.png and the credit study's files go to the
run folder (or the zip's folder) unless --out DIR says otherwise, the report to --out (default
report/). Models load with stable_baselines3.PPO.load for every algorithm of this project.
Loading a zip runs pickled code: only load checkpoints you trust.

``evaluate.py`` at the repository's root and ``python -m sb3_rpmat.analysis.evaluate`` run :func:`main`.
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path
from typing import Any

import numpy as np
import torch as th

from envs.order_game import expected_rewards
from sb3_rpmat import experiment
from sb3_rpmat.analysis import credit, credit_report, orders, report
from sb3_rpmat.experiment import ExperimentError
from sb3_rpmat.policies import GREEDY_SAMPLED, RPMATPolicy


def parse_args(argv: list[str] | None = None) -> argparse.Namespace:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    arg = parser.add_argument
    arg("path", nargs="?", help="a run folder made by train.py, or a model zip (loading runs pickled code)")
    arg("-n", "--n-episodes", type=int, default=32, help="evaluation episodes (the paper: 32)")
    arg("--stochastic", dest="deterministic", action="store_false",
        help="sample actions and order from the policy (default: greedy, the paper's evaluation)")
    arg("--sample", nargs="+", choices=GREEDY_SAMPLED, default=None, metavar="PART",
        help="with greedy actions, keep these parts of a learned-order policy sampled: order, roles "
             "(RPMATPolicy's sample_when_greedy; default: the model's own, everything greedy unless trained so)")
    replaced(parser, "--no-deterministic", "use --stochastic")
    replaced(parser, "--deterministic", "greedy actions are the default; drop it (--stochastic samples)")
    which = parser.add_mutually_exclusive_group()
    which.add_argument("--best", dest="which", action="store_const", const="best", default="final",
                       help="in a run folder, load best_model.zip instead of the final model")
    which.add_argument("--last-checkpoint", dest="which", action="store_const", const="last",
                       help="in a run folder, load the newest rl_model_<N>_steps.zip (the latest evaluation's state, "
                            "a periodic or an interrupt checkpoint)")
    arg("--env", default=None, help="env name (needed for a zip outside a run folder; else the run's)")
    arg("--env-kwargs", nargs="+", default=(), metavar="KEY:VALUE", help="env keywords over the run's")
    arg("--n-envs", type=int, default=1, help="parallel evaluation envs")
    arg("--seed", type=int, default=0, help="seed of the evaluation envs")
    arg("--device", default="cpu",
        help="torch device: cpu (default, the tested path: the networks are small), cuda, or auto (SB3's default)")
    arg("--progress", action=argparse.BooleanOptionalAction, default=True,
        help="a progress bar of the episodes done (on a terminal; else a line a minute)")
    arg("--orders", action="store_true", help="order / role statistics: a table and a heat-map, <out>/orders.png")
    replaced(parser, "--orders-png", "the heat-map is written to <out>/orders.png: use --out DIR")
    arg("--credit", action="store_true",
        help="credit study: priority scores vs marginal contributions, per role (Spearman of the role means, "
             "bootstrap CI over episodes) and per step; a table and <out>/credit.{csv,png,json,npz}")
    replaced(parser, "--credit-out", "use --out DIR")
    arg("--video", default=None, metavar="OUT",
        help="render one episode to OUT (.mp4 needs imageio-ffmpeg; .gif uses Pillow)")
    arg("--video-length", type=int, default=1000, help="at most this many frames")
    arg("--report", nargs="+", default=None, metavar="DIR",
        help="comparison report over these run folders / log roots; LABEL=DIR names DIR's runs LABEL")
    arg("--metric", choices=sorted(report.METRICS), default="return",
        help="what the report compares: evaluation return, success (SMAX win / GRF score rate), or sampled "
             "(the success rate of the same evaluations with sampled actions; runs trained with --eval-sampled)")
    arg("--no-published", action="store_true",
        help="report: leave out the papers' published curves (drawn and listed for ant8x1 and halfcheetah6x1)")
    arg("--reference", default="rpmat", metavar="ALGO",
        help="report: the algorithm whose probability of improvement over each other one is listed per env")
    arg("--labels", default=None, metavar="CSV",
        help="report: a CSV of 'label,description' saying what each label runs; the report opens with it")
    arg("--out", default=None, metavar="DIR",
        help="where to write: orders.png and the credit files (default: the run folder, or the zip's folder), "
             "the report's report.md, learning_curves.png, performance_profiles.png, final_scores.csv "
             "(default: report)")
    return parser.parse_args(argv)


def replaced(parser: argparse.ArgumentParser, flag: str, hint: str) -> None:
    """A flag that is gone: using it is an error that says what to do instead."""

    class Gone(argparse.Action):
        def __call__(self, parser: argparse.ArgumentParser, *args: object, **kwargs: object) -> None:
            parser.error(f"{flag} is gone: {hint}")

    parser.add_argument(flag, nargs=0, action=Gone, help=argparse.SUPPRESS)


def run(args: argparse.Namespace) -> dict:
    """Do what the flags ask; return what was computed (for tests)."""
    # 1. comparison report over many run folders
    if args.report:
        try:
            notes = report.read_label_notes(args.labels) if args.labels else None
        except (FileNotFoundError, ValueError) as exc:  # no labels file, or a bad one
            raise ExperimentError(str(exc)) from None
        try:
            built = report.build_report(args.report, args.out or "report", metric=args.metric,
                                         published=not args.no_published, reference=args.reference,
                                         label_notes=notes)
        except (FileNotFoundError, ImportError) as exc:  # no runs; matplotlib or rliable missing
            raise ExperimentError(str(exc)) from None
        print(built["markdown"])
        for key in ("report", "curves", "profiles", "scores", "liveness", "sampled_curves"):
            if built[key] is not None:
                print(f"wrote {built[key]}")
        return built
    if args.path is None:
        raise ExperimentError("give a run folder or a zip to evaluate, or --report DIR [DIR ...]")

    # 2. load the model and rebuild its env (frozen normalisation statistics, raw rewards)
    th.set_num_threads(1)
    run = experiment.load_run(args.path, args.which, args.env, experiment.parse_pairs(args.env_kwargs, "--env-kwargs"),
                              args.device)
    if args.sample is not None:
        if not isinstance(run.model.policy, RPMATPolicy):
            raise ExperimentError(f"--sample needs a transformer preset's policy; {run.checkpoint} holds a "
                                  f"{type(run.model.policy).__name__}")
        run.model.policy.set_sample_when_greedy(args.sample)
    venv = run.make_env(args.n_envs, args.seed)
    print(f"{run.checkpoint} ({run.algo or type(run.model.policy).__name__}) on {run.env}"
          + (f" {run.env_kwargs}" if run.env_kwargs else "")
          + (f", statistics {run.stats_path.name}" if run.stats_path else ""))

    # 3. returns, lengths and the env's own metric
    out = Path(args.out) if args.out else run.checkpoint.parent
    result: dict[str, Any] = experiment.evaluate(run.model, venv, args.n_episodes, args.deterministic,
                                                 progress=args.progress)
    returns, lengths = result["returns"], result["lengths"]
    mode = "deterministic" if args.deterministic else "stochastic"
    sampled = getattr(run.model.policy, "sample_when_greedy", ())
    if args.deterministic and sampled:
        mode += f" (sampled: {', '.join(sampled)})"
    print(f"{len(returns)} {mode} episodes: return {returns.mean():.3f} +/- {returns.std():.3f}, "
          f"length {lengths.mean():.1f} +/- {lengths.std():.1f}")
    for key, values in result["metrics"].items():
        label = {"won": "win rate", "is_success": "success rate"}.get(key, f"mean {key}")
        print(f"{label}: {values.mean():.3f}")
    if run.env == "order_game":
        game = venv.get_attr("par_env")[0]
        values = expected_rewards(len(game.possible_agents), game.n_symbols)
        per_step = returns / np.maximum(lengths, 1)
        print(f"reward per step: {per_step.mean():.3f} (order-blind {values['order_blind']:.3f}, "
              f"fixed order {values['fixed_order']:.3f}, leader first {values['leader_first']:.0f})")

    # 4. who acts when
    if args.orders:
        try:
            stats = orders.collect_order_stats(run.model, venv, args.n_episodes, args.deterministic, args.progress)
        except ValueError as exc:
            raise ExperimentError(f"--orders: {exc}") from None
        out.mkdir(parents=True, exist_ok=True)
        png = orders.plot_order_stats(stats, out / "orders.png", title=f"{run.algo or ''} {run.env}".strip())
        print(stats.markdown())
        print(f"wrote {png}")
        result["orders"] = stats

    # 5. do the priority scores track the agents' marginal contributions (paper Sec. IV-C)
    if args.credit:
        try:
            study = credit.run_credit_study(run.model, venv, args.n_episodes, args.deterministic, seed=args.seed,
                                            progress=args.progress)
        except ValueError as exc:
            raise ExperimentError(f"--credit: {exc}") from None
        seed = f", training seed {run.config['seed']}" if run.config.get("seed") is not None else ""
        files = credit_report.save_credit_study(study, out, title=f"{run.algo or ''} {run.env}{seed}".strip())
        print(study.markdown())
        for path in files.values():
            print(f"wrote {path}")
        result["credit"] = study
    venv.close()

    # 6. a video of one episode
    if args.video:
        frames = experiment.record_video(run, Path(args.video), args.video_length, args.deterministic, args.seed)
        print(f"wrote {args.video} ({frames} frames)")
        result["video_frames"] = frames
    return result


def main(argv: list[str] | None = None) -> dict:
    """``evaluate.py``'s command line: parse ``argv`` (default: ``sys.argv[1:]``), run, exit 2 on a user error."""
    args = parse_args(sys.argv[1:] if argv is None else argv)
    try:
        return run(args)
    except (ExperimentError, ImportError) as exc:  # ImportError: an optional package (matplotlib, imageio)
        print(f"evaluate.py: error: {exc}", file=sys.stderr)
        raise SystemExit(2) from None


if __name__ == "__main__":
    main()
