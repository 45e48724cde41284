"""The transformer presets compare on equal footing: an env's settings differ only where the algorithm does.

Every transformer preset's yml file inherits ``transformer.yml``. For every env section that two or
more presets have (their own file's or one they inherit), the settings
:func:`~sb3_rpmat.experiment.load_hyperparams` gives each preset for that env may differ only in
the algorithm's own keys: the rank and role loss keywords of :class:`~sb3_rpmat.rpmat.RPMAT`, and
the order and role keywords of :class:`~sb3_rpmat.policies.RPMATPolicy`, as
:mod:`sb3_rpmat.presets` lists them (``ORDER_ALGO_KEYS``, ``ROLE_ALGO_KEYS``, ``ORDER_POLICY_KEYS``,
``ROLE_POLICY_KEYS``, ``PRESET_KEYS``). A tuned point of one preset lives in a
file of its own under ``sb3_rpmat/hyperparams/tuned/``, named with ``-conf``.
"""

from __future__ import annotations

import fnmatch
import importlib.util
import inspect
from pathlib import Path
from typing import Any

import pytest
import yaml

from sb3_rpmat.experiment import load_hyperparams
from sb3_rpmat.experiment.hyperparams import HYPERPARAMS_DIR, is_pattern, load_section_file
from sb3_rpmat.policies import RPMATPolicy
from sb3_rpmat.presets import ALGOS, ORDER_ALGO_KEYS, ORDER_POLICY_KEYS, PRESET_KEYS, ROLE_ALGO_KEYS, ROLE_POLICY_KEYS
from sb3_rpmat.rpmat import RPMAT

ROOT = Path(__file__).resolve().parent.parent
TRANSFORMER_PRESETS = [name for name, spec in ALGOS.items() if spec.algo_class is RPMAT]

#: RPMAT's keyword arguments of the rank loss (Eq 13) and of the role losses (Eq 6-7, 14)
LOSS_KEYS = (*ORDER_ALGO_KEYS, *ROLE_ALGO_KEYS)
#: RPMATPolicy's keywords that make the order (scores, Plackett-Luce) and the roles (role encoder), with
#: the ones that make a preset; ``n_roles`` and ``history_len`` size the roles and their memory, and
#: ``tokens`` says what the decoder's tokens carry of the agent that acted (MAT's for ``mat``)
ORDER_ROLE_POLICY_KEYS = (*PRESET_KEYS, *ORDER_POLICY_KEYS, *ROLE_POLICY_KEYS, "n_roles", "history_len", "tokens")

#: an env name for each pattern section, so that the loader resolves the pattern as for a real env
PATTERN_EXAMPLES = {"smax_*": ["smax_2s3z", "smax_3s5z", "smax_3s5z_vs_3s6z"]}

TUNED = HYPERPARAMS_DIR / "tuned" / "mat_halfcheetah6x1.yml"
TUNED_KEYS = {"learning_rate", "clip_range", "n_epochs", "ent_coef", "batch_size"}


def _section_names(path: Path, seen: tuple[Path, ...] = ()) -> set[str]:
    """The env section names of a hyperparameter file and of the files it inherits."""
    data = load_section_file(path, seen, f"{path} not found")
    parent = data.pop("inherit", None)
    names = _section_names(path.parent / f"{parent}.yml", (*seen, path)) if parent else set()
    return names | set(data)


def _envs_of(section: str) -> list[str]:
    if not is_pattern(section):
        return [section]
    examples = PATTERN_EXAMPLES.get(section)
    assert examples, f"add example env names for the pattern section {section!r} to PATTERN_EXAMPLES"
    assert all(fnmatch.fnmatchcase(env, section) for env in examples)
    return examples


def _shared_envs() -> list[str]:
    counts: dict[str, int] = {}
    for algo in TRANSFORMER_PRESETS:
        for name in _section_names(HYPERPARAMS_DIR / f"{algo}.yml"):
            counts[name] = counts.get(name, 0) + 1
    return sorted({env for name, count in counts.items() if count >= 2 for env in _envs_of(name)})


def _common_part(hp: dict[str, Any]) -> dict[str, Any]:
    """The settings of a resolved section that are not the algorithm's own."""
    out = {key: value for key, value in hp.items() if key not in LOSS_KEYS and key != "policy_kwargs"}
    out["policy_kwargs"] = {key: value for key, value in (hp.get("policy_kwargs") or {}).items()
                            if key not in ORDER_ROLE_POLICY_KEYS}
    return out


def test_the_algorithm_keys_are_real_keywords() -> None:
    """The key lists name RPMAT's and RPMATPolicy's parameters, so a renamed one cannot slip through."""
    assert set(LOSS_KEYS) <= set(inspect.signature(RPMAT.__init__).parameters)
    assert set(ORDER_ROLE_POLICY_KEYS) <= set(inspect.signature(RPMATPolicy.__init__).parameters)


def test_presets_share_sections() -> None:
    assert {"rpmat", "mat", "pmat", "mat_random", "rpmat_fix", "rpmat_random", "rpmat_window"} <= set(
        TRANSFORMER_PRESETS)
    assert {"default", "ant8x1", "halfcheetah6x1", "order_game", "smax_3s5z_vs_3s6z"} <= set(_shared_envs())


@pytest.mark.parametrize("env", _shared_envs())
def test_presets_differ_only_in_their_own_keys(env: str) -> None:
    resolved = {algo: _common_part(load_hyperparams(algo, env)) for algo in TRANSFORMER_PRESETS}
    reference = resolved["mat"]
    for algo, common in resolved.items():
        differing = sorted(key for key in reference.keys() | common.keys() if reference.get(key) != common.get(key))
        assert not differing, (
            f"{env}: {algo} and mat differ in {differing}, which are not the algorithm's own keys; "
            f"put a tuned point in a file of its own under sb3_rpmat/hyperparams/tuned/")


def test_tuned_mat_halfcheetah_loads_through_conf_file() -> None:
    """``train.py -conf`` reads the tuned file: mat's HalfCheetah settings with the five tuned values."""
    tuned = load_hyperparams("mat", "halfcheetah6x1", conf_file=TUNED)
    plain = load_hyperparams("mat", "halfcheetah6x1")
    assert tuned["learning_rate"] == "lin_8.972612866432509e-4"
    assert tuned["clip_range"] == pytest.approx(0.16716280041192538, rel=0, abs=0)
    assert tuned["n_epochs"] == 15
    assert tuned["ent_coef"] == pytest.approx(0.0031497471582762563, rel=0, abs=0)
    assert tuned["batch_size"] == 400
    assert {key for key in plain.keys() | tuned.keys() if plain.get(key) != tuned.get(key)} == TUNED_KEYS
    assert plain["n_envs"] * plain["n_steps"] // tuned["batch_size"] == 10  # 10 minibatches per epoch


def test_tuned_point_is_the_searched_trial() -> None:
    """The tuned file repeats the search's best trial, its learning rate made a linear decay."""
    best = yaml.safe_load((ROOT / "results/tune/mat_halfcheetah6x1/best.yml").read_text())["halfcheetah6x1"]
    tuned = load_hyperparams("mat", "halfcheetah6x1", conf_file=TUNED)
    assert float(tuned["learning_rate"].removeprefix("lin_")) == best["learning_rate"]
    for key in TUNED_KEYS - {"learning_rate"}:
        assert tuned[key] == best[key], key


def test_train_py_reads_the_tuned_file(monkeypatch: pytest.MonkeyPatch) -> None:
    """The command the file's header gives parses, and its ``-conf`` path, read from the checkout, is this file."""
    command = next(line for line in TUNED.read_text().splitlines() if "python train.py" in line)
    argv = command.split("python train.py", 1)[1].split()
    monkeypatch.chdir(ROOT)
    spec = importlib.util.spec_from_file_location("_preset_sections_train", ROOT / "train.py")
    assert spec is not None and spec.loader is not None
    train = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(train)
    args = train.parse_args(argv)
    assert (args.algo, args.env) == ("mat", "halfcheetah6x1")
    assert Path(args.conf_file).resolve() == TUNED.resolve()
    assert load_hyperparams(args.algo, args.env, args.conf_file) == load_hyperparams("mat", "halfcheetah6x1",
                                                                                     conf_file=TUNED)
