"""The algorithm registry: one module per learned method, one table that everything reads.

    from pushavoid_trl.algorithms import get_algorithm
    algo = get_algorithm("td3")
    agent = algo.make_agent(cfg, env)
    loss, target_updater = algo.make_loss(cfg, agent, env)
    optimizers = algo.make_optimizers(cfg, loss)
    update = algo.make_update(cfg, loss, optimizers, target_updater)

``recipes/train.py`` builds its agent from here, ``pushavoid_trl.evaluation.methods.load_policy`` rebuilds a saved
actor with ``make_actor``, and the evaluator reads ``shielded`` / ``env_action`` to set up each method's env.
The algo YAMLs take their ``shield`` / ``action_space`` defaults from the OmegaConf resolver
``${algorithm:<name>,<field>}`` registered on import. Adding a method = one module + one line in ``_MODULES``.
See docs/algorithms.md.
"""
from __future__ import annotations

from omegaconf import OmegaConf

from pushavoid_trl.algorithms import ae_td3, bc, ddpg, dqn, sac, td3
from pushavoid_trl.algorithms.base import Agent, Algorithm, ConfigError, UpdateFn, optimizer_step, params

__all__ = ["ALGORITHMS", "LEARNED", "Agent", "Algorithm", "ConfigError", "UpdateFn", "get_algorithm", "optimizer_step",
           "params", "shielded"]

_MODULES = (ae_td3, td3, ddpg, sac, dqn, bc)
ALGORITHMS: dict[str, Algorithm] = {m.ALGORITHM.name: m.ALGORITHM for m in _MODULES}
LEARNED: tuple[str, ...] = tuple(ALGORITHMS)  # the methods that train and load a checkpoint


def get_algorithm(name: str) -> Algorithm:
    """The registered algorithm, or a ``ValueError`` that lists the known ones."""
    try:
        return ALGORITHMS[str(name)]
    except KeyError:
        raise ValueError(f"unknown algorithm {name!r}; expected one of {LEARNED}") from None


def shielded(name: str) -> bool:
    """Whether the paper runs ``name`` behind the action shield."""
    return get_algorithm(name).shielded


def _resolve(name: str, field: str):
    if field not in ("shielded", "action_space"):
        raise ValueError(f"${{algorithm:{name},{field}}}: field must be 'shielded' or 'action_space'")
    return getattr(get_algorithm(name), field)


# ${algorithm:td3,shielded} in the algo YAMLs: the registry is the one place that says it
OmegaConf.register_new_resolver("algorithm", _resolve, replace=True)
