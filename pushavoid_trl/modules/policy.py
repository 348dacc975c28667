"""Re-export: the evaluator's method registry lives in :mod:`pushavoid_trl.evaluation.methods` (kept for old imports)."""
from pushavoid_trl.evaluation.methods import (  # noqa: F401
    LEARNED, METHOD_ENV, PRIVILEGED_METHODS, RRT_DEFAULTS, RRT_METHODS, build_actor, load_actor, load_policy,
    make_method_env,
)
