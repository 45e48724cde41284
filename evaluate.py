"""Evaluate a trained run, show its agent order, record a video, or compare runs: ``python evaluate.py --help``.

    python evaluate.py logs/rpmat/ant8x1_1                      # 32 deterministic episodes of the final model
    python evaluate.py logs/rpmat/order_game_1 --orders         # who acts first; leader-first rate
    python evaluate.py --report logs/rpmat logs/mat logs/mappo --out report/

The work is :mod:`sb3_rpmat.analysis.evaluate`, so an installed package runs the same with
``python -m sb3_rpmat.analysis.evaluate``.
"""

from sb3_rpmat.analysis.evaluate import main, parse_args, run

__all__ = ["main", "parse_args", "run"]

if __name__ == "__main__":
    main()
