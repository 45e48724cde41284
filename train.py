"""Train one of the presets on a registered env: ``python train.py --help`` lists the flags.

    python train.py --env ant8x1                                  # RPMAT, defaults from sb3_rpmat/hyperparams/rpmat.yml
    python train.py --algo mappo --env order_game --env-kwargs n_agents:2 --seed 1
    python train.py -i logs/rpmat/ant8x1_1                        # resume from the newest complete checkpoint

The workflow is :mod:`sb3_rpmat.experiment.train`, so an installed package runs the same with
``python -m sb3_rpmat.experiment.train``.
"""

from sb3_rpmat.experiment.train import main, parse_args, run

__all__ = ["main", "parse_args", "run"]

if __name__ == "__main__":
    main()
