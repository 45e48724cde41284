"""Progress output: a bar on a terminal, a line now and then in a log file, without tqdm a line too.

:class:`Progress` counts anything (env steps, episodes); :class:`TrainingProgress` is the training
callback that ``train.py`` adds, with the latest mean episode return, win rate and evaluation.
"""

from __future__ import annotations

import sys
import time
from collections.abc import Mapping
from typing import Any, TextIO

import numpy as np
from stable_baselines3.common.callbacks import BaseCallback, EvalCallback


def _tqdm() -> Any:
    try:
        from tqdm import tqdm
    except ImportError:
        return None
    return tqdm


class Progress:
    """``done / total`` of something: a tqdm bar when ``file`` is a terminal and tqdm is installed,
    otherwise a plain line at most every ``interval`` seconds (and none when nothing is slow).

    :param total: what there is to do
    :param unit: what is counted ("steps", "episodes")
    :param initial: already done (a resumed run)
    :param desc: a label in front
    :param interval: seconds between plain lines
    :param file: where to write (default: stderr for the bar, stdout for lines)
    """

    def __init__(self, total: int, unit: str, initial: int = 0, desc: str | None = None, interval: float = 60.0,
                 file: TextIO | None = None) -> None:
        self.total, self.unit, self.n, self.desc, self.interval = int(total), unit, int(initial), desc, interval
        self.postfix: dict[str, str] = {}
        self._start, self._start_n = time.monotonic(), self.n
        self._last_line = self._start
        tqdm, stream = _tqdm(), file or sys.stderr
        self.bar = None
        if tqdm is not None and getattr(stream, "isatty", lambda: False)():
            self.bar = tqdm(total=self.total, initial=self.n, unit=f" {unit}", desc=desc, file=stream,
                            dynamic_ncols=True, unit_scale=self.total >= 10_000, smoothing=0.05)
        self.file = file or sys.stdout

    def update(self, n: int = 1, postfix: Mapping[str, Any] | None = None) -> None:
        """Count ``n`` more; ``postfix``: values shown after the count (replace the earlier ones)."""
        self.n += n
        if postfix is not None:
            self.postfix = {k: v if isinstance(v, str) else f"{v:.3g}" for k, v in postfix.items()}
        if self.bar is not None:
            if postfix is not None:
                self.bar.set_postfix(self.postfix, refresh=False)
            self.bar.update(n)
            return
        now = time.monotonic()
        if now - self._last_line >= self.interval:
            self._last_line = now
            print(self.line(now), file=self.file, flush=True)

    def line(self, now: float | None = None) -> str:
        """``  1,200/10,000 steps (12%), 310 steps/s, 28 s left, return 0.5``"""
        elapsed = max((now or time.monotonic()) - self._start, 1e-9)
        rate = (self.n - self._start_n) / elapsed
        left = f", {(self.total - self.n) / rate:.0f} s left" if rate > 0 else ""
        extra = "".join(f", {k} {v}" for k, v in self.postfix.items())
        label = f"{self.desc}: " if self.desc else ""
        return (f"{label}{self.n:,}/{self.total:,} {self.unit} ({100 * self.n / max(self.total, 1):.0f}%), "
                f"{rate:.3g} {self.unit}/s{left}{extra}")

    def close(self) -> None:
        if self.bar is not None:
            self.bar.close()
            self.bar = None


class TrainingProgress(BaseCallback):
    """The training progress: env steps out of the run's total, with the latest mean training episode
    return (SB3's ``ep_rew_mean``), win rate (``is_success`` of the env's won / score, when it reports one)
    and the latest evaluation's return, win rate (``eval_win``) and, with ``--eval-sampled``, the win
    rate with sampled actions (``sampled_win``).

    :param evaluation: the run's ``EvalCallback`` (its last mean return is shown), or ``None``
    :param interval: seconds between plain lines when the output is not a terminal
    """

    def __init__(self, evaluation: EvalCallback | None = None, interval: float = 60.0) -> None:
        super().__init__()
        self.evaluation, self.interval = evaluation, interval
        self.progress: Progress | None = None
        self._seen = 0

    def _on_training_start(self) -> None:
        total = int(self.locals["total_timesteps"])  # learn() has added the steps done already
        self._seen = self.model.num_timesteps
        self.progress = Progress(total, "steps", initial=self._seen, interval=self.interval)

    def postfix(self) -> dict[str, float]:
        """``return``, ``win``, ``eval``, ``eval_win`` and ``sampled_win`` as far as known."""
        values: dict[str, float] = {}
        if self.model.ep_info_buffer:
            values["return"] = float(np.mean([info["r"] for info in self.model.ep_info_buffer]))
        if self.model.ep_success_buffer:
            values["win"] = float(np.mean(self.model.ep_success_buffer))
        if self.evaluation is not None and self.evaluation.evaluations_results:
            values["eval"] = float(np.mean(self.evaluation.evaluations_results[-1]))
            if self.evaluation.evaluations_successes:
                values["eval_win"] = float(np.mean(self.evaluation.evaluations_successes[-1]))
            sampled = getattr(self.evaluation, "sampled", None)
            last = sampled.last() if sampled is not None else None
            if last is not None and last[1] is not None:
                values["sampled_win"] = last[1]
        return values

    def _on_step(self) -> bool:
        assert self.progress is not None
        done, self._seen = self.model.num_timesteps - self._seen, self.model.num_timesteps
        self.progress.update(done, self.postfix() if self.n_calls % 64 == 0 else None)
        return True

    def _on_rollout_end(self) -> None:
        if self.progress is not None:
            self.progress.update(0, self.postfix())

    def _on_training_end(self) -> None:
        if self.progress is not None:
            self.progress.close()
            self.progress = None
