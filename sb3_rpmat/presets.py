"""Named algorithm presets: RPMAT, its ablations, MAT, PMAT, and the MAPPO / IPPO baselines.

Every name maps to one algorithm class, one policy class and the keyword arguments that make the
variant, so that ``train.py --algo NAME`` and :func:`~sb3_rpmat.experiment.make_model` treat all of them
alike. The
variants of the transformer are settings of the same :class:`~sb3_rpmat.policies.RPMATPolicy`:

=============== =========== =========== ========================================================
name            order       roles       paper
=============== =========== =========== ========================================================
rpmat           learned     learned     RPMAT (role encoder + RGCA + Plackett-Luce); the role GRU's
                                        state is carried through the episode (recurrent memory)
rpmat_window    learned     learned     RPMAT whose role GRU reruns over the last ``history_len``
                                        observations at every step (the window memory)
pmat            learned     none        PMAT: scores from the observation encoding only (PMAT's
                                        scorer, ``score_form="pmat"``)
rpmat_fix       learned     agent_id    RPMAT-Fix: static one-hot ids as role vectors
rpmat_random    learned     random      RPMAT-Random: random role vectors every step
mat             fixed       none        MAT: agents act in index order
mat_random      random      none        MAT-Random: a uniformly random order every step
=============== =========== =========== ========================================================

The decoder's tokens say who took the previous action (``RPMATPolicy(tokens=...)``) in every
preset whose order is not fixed: the acting agent's ``o_hat`` and role vector for ``rpmat`` and
its ablations, its ``o_hat`` for ``pmat`` and ``mat_random``; ``mat`` keeps MAT's action-only
token. These are defaults a hyperparameter file or ``policy_kwargs`` may change.


A preset also says which keyword arguments it uses (:meth:`AlgoSpec.used_keys`): MAT has no rank
loss and no role encoder, so ``rank_coef`` or ``n_roles`` would do nothing there.
:func:`check_kwargs` refuses them, and the keys that would make the preset another one; the
hyperparameter files and :func:`~sb3_rpmat.experiment.make_model` go through it alike.

This module imports no workflow (no yml parser, no env registry): the algorithm and policy
classes are imported when a preset is used.
"""

from __future__ import annotations

import importlib
import inspect
from collections.abc import Mapping
from dataclasses import dataclass, field
from typing import Any

from stable_baselines3.common.base_class import BaseAlgorithm

from sb3_rpmat.common.errors import PresetKeyError, UnknownPresetError

#: The policy keywords that make a transformer preset what it is; a preset's other policy keywords
#: (``score_form`` for ``pmat``) are defaults that ``--hyperparams`` may change.
PRESET_KEYS = ("order", "roles", "role_memory")

#: RPMAT's keywords that only a learned order uses: the rank loss (Eq 13) and the order entropy
ORDER_ALGO_KEYS = ("rank_coef", "order_ent_coef", "order_entropy_target", "clip_range_rank", "rank_advantage")
#: RPMATPolicy's keywords that only a learned order uses: the priority scores and their logits
ORDER_POLICY_KEYS = ("score_scale", "score_form", "encoder_rank_grad", "sample_when_greedy", "order_lr_scale")
#: RPMAT's keywords that only a role encoder uses: the role losses (Eq 6, 7, 14) and the usage balance
ROLE_ALGO_KEYS = ("distinct_coef", "consist_coef", "balance_coef", "distinct_form", "role_info_coef")
#: RPMATPolicy's keywords that only a role encoder uses (``n_roles`` also sizes random roles).
#: ``history_len`` stays accepted by every transformer preset, so that one small-model setting
#: serves all of them in tests and benchmarks.
ROLE_POLICY_KEYS = ("role_hidden", "role_memory", "gumbel_tau", "role_assign")
#: constructor parameters that :func:`~sb3_rpmat.experiment.make_model` fills itself
_BUILT_IN = frozenset({"self", "policy", "env", "policy_kwargs", "observation_space", "action_space",
                       "lr_schedule", "use_sde"})


def _init_params(cls: type, follow_kwargs: bool) -> set[str]:
    """Named ``__init__`` parameters of ``cls``; with ``follow_kwargs`` also the parents' that ``**kwargs`` reaches."""
    names: set[str] = set()
    for klass in cls.__mro__:
        if "__init__" not in vars(klass):
            continue
        params = inspect.signature(vars(klass)["__init__"]).parameters.values()
        named = {p.name for p in params if p.kind in (p.POSITIONAL_OR_KEYWORD, p.KEYWORD_ONLY)} - {"self"}
        names |= named
        forwards = any(p.kind is p.VAR_KEYWORD for p in params)
        if not forwards or (named and not follow_kwargs):
            break
    return names


@dataclass(frozen=True)
class AlgoSpec:
    """One selectable algorithm.

    :param algo: ``"module:Class"`` of the SB3 algorithm (imported lazily)
    :param policy: ``"module:Class"`` of the policy
    :param policy_kwargs: policy keyword arguments that define the variant
    :param algo_kwargs: algorithm keyword arguments that define the variant
    :param learns_order: whether the order comes from the policy (for ``evaluate.py --orders``)
    :param description: one line for listings
    """

    algo: str
    policy: str
    policy_kwargs: dict[str, Any] = field(default_factory=dict)
    algo_kwargs: dict[str, Any] = field(default_factory=dict)
    learns_order: bool = False
    description: str = ""

    @staticmethod
    def _load(path: str) -> Any:
        module, name = path.split(":")
        return getattr(importlib.import_module(module), name)

    @property
    def algo_class(self) -> type[BaseAlgorithm]:
        return self._load(self.algo)

    @property
    def policy_class(self) -> type:
        return self._load(self.policy)

    def accepted_keys(self) -> tuple[frozenset[str], frozenset[str]]:
        """``(algorithm keywords, policy keywords)`` that the preset's classes take."""
        algo = frozenset(_init_params(self.algo_class, follow_kwargs=True) - _BUILT_IN)
        policy = frozenset(_init_params(self.policy_class, follow_kwargs=False) - _BUILT_IN)
        return algo, policy

    def unused_keys(self) -> dict[str, str]:
        """The keywords the classes take that this preset leaves unused, each with the reason."""
        order, roles = self.policy_kwargs.get("order"), self.policy_kwargs.get("roles")
        if order is None:  # not a transformer preset: its classes use all they take
            return {}
        unused: dict[str, str] = {}
        if order != "learned":
            why = f"its order is {order}: no priority scores, no rank loss"
            unused.update(dict.fromkeys((*ORDER_ALGO_KEYS, *ORDER_POLICY_KEYS), why))
        if roles != "learned":
            why = f"its roles are {roles}: no role encoder, no role losses"
            unused.update(dict.fromkeys((*ROLE_ALGO_KEYS, *ROLE_POLICY_KEYS), why))
            if roles != "random":
                unused["n_roles"] = why
        return unused

    def used_keys(self) -> tuple[frozenset[str], frozenset[str]]:
        """``(algorithm keywords, policy keywords)`` that make a difference to this preset."""
        algo, policy = self.accepted_keys()
        unused = set(self.unused_keys())
        return algo - unused, policy - unused

    def drop_unused(self, section: Mapping[str, Any]) -> dict[str, Any]:
        """``section`` (a hyperparameter file's) without the keywords this preset leaves unused."""
        unused = self.unused_keys()
        out = {key: value for key, value in section.items() if key not in unused}
        if isinstance(section.get("policy_kwargs"), Mapping):
            out["policy_kwargs"] = {k: v for k, v in section["policy_kwargs"].items() if k not in unused}
        return out


_TRANSFORMER: dict[str, Any] = dict(algo="sb3_rpmat.rpmat:RPMAT", policy="sb3_rpmat.policies:RPMATPolicy")

ALGOS: dict[str, AlgoSpec] = {
    "rpmat": AlgoSpec(**_TRANSFORMER, policy_kwargs=dict(order="learned", roles="learned", role_memory="recurrent"),
                      learns_order=True, description="RPMAT: role encoder + RGCA priority + Plackett-Luce order"),
    "rpmat_window": AlgoSpec(**_TRANSFORMER, policy_kwargs=dict(order="learned", roles="learned", role_memory="window"),
                             learns_order=True,
                             description="RPMAT whose role GRU reruns over the last history_len observations"),
    "pmat": AlgoSpec(**_TRANSFORMER, policy_kwargs=dict(order="learned", roles="none", score_form="pmat",
                                                        tokens="agent"),
                     learns_order=True,
                     description="PMAT: learned order from observation encodings only, PMAT's scorer and scores"),
    "rpmat_fix": AlgoSpec(**_TRANSFORMER, policy_kwargs=dict(order="learned", roles="agent_id"), learns_order=True,
                          description="RPMAT-Fix: RGCA queried with static one-hot agent ids"),
    "rpmat_random": AlgoSpec(**_TRANSFORMER, policy_kwargs=dict(order="learned", roles="random"),
                             learns_order=True, description="RPMAT-Random: RGCA queried with random roles"),
    "mat": AlgoSpec(**_TRANSFORMER, policy_kwargs=dict(order="fixed", roles="none", tokens="action"),
                    description="MAT: agents act in index order"),
    "mat_random": AlgoSpec(**_TRANSFORMER, policy_kwargs=dict(order="random", roles="none", tokens="agent"),
                           description="MAT-Random: a uniformly random order every step"),
    "mappo": AlgoSpec(algo="stable_baselines3:PPO", policy="sb3_rpmat.mappo:MAPPOPolicy",
                      description="MAPPO: shared actor, centralized critic on the global state (plain SB3 PPO)"),
    "ippo": AlgoSpec(algo="stable_baselines3:PPO", policy="sb3_rpmat.mappo:IPPOPolicy",
                     description="IPPO: shared actor, decentralized critic on local observations (plain SB3 PPO)"),
}


def get_spec(name: str) -> AlgoSpec:
    """The preset called ``name``.

    :raises UnknownPresetError: for an unknown name, listing the known ones (a ``KeyError`` and an
        :class:`~sb3_rpmat.common.errors.ExperimentError`)
    """
    try:
        return ALGOS[name]
    except KeyError:
        raise UnknownPresetError(f"unknown algorithm {name!r}; known: {', '.join(ALGOS)}") from None


def check_kwargs(name: str, algo_kwargs: Mapping[str, Any], policy_kwargs: Mapping[str, Any],
                 where: str = "") -> None:
    """Refuse keyword arguments that the preset ``name`` would not take, would leave unused, or that
    would make it another preset.

    :param name: a key of :data:`ALGOS`
    :param algo_kwargs: the algorithm's keyword arguments
    :param policy_kwargs: the policy's keyword arguments
    :param where: where the keywords come from, to start the message (``"--hyperparams: "``)
    :raises PresetKeyError: naming the first such group of keys, and listing the keys the preset uses
    """
    spec = get_spec(name)
    for key, value in policy_kwargs.items():
        if key in PRESET_KEYS and key in spec.policy_kwargs and spec.policy_kwargs[key] != value:
            raise PresetKeyError(
                f"{where}policy_kwargs {key!r} is what makes the preset {name!r} ({key}={spec.policy_kwargs[key]!r}); "
                f"pick another preset instead (known: {', '.join(ALGOS)})"
            )
    (algo_taken, policy_taken), (algo_used, policy_used) = spec.accepted_keys(), spec.used_keys()
    unused = spec.unused_keys()
    for part, given, cls, taken, uses in (("", algo_kwargs, spec.algo_class, algo_taken, algo_used),
                                          ("policy_kwargs of ", policy_kwargs, spec.policy_class, policy_taken,
                                           policy_used)):
        unknown = sorted(set(given) - taken)
        if unknown:
            raise PresetKeyError(
                f"{where}{part}{name!r} ({cls.__name__}): unknown keyword argument(s) {', '.join(unknown)}; "
                f"known: {', '.join(sorted(uses))}"
            )
        idle = sorted(set(given) & set(unused))
        if idle:
            raise PresetKeyError(
                f"{where}{part}{name!r} does not use {', '.join(idle)} ({unused[idle[0]]}); "
                f"it uses: {', '.join(sorted(uses))}"
            )
