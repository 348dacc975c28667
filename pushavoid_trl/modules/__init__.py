"""Actor / critic builders, policies and exploration."""

__all__ = ["load_policy"]


def __getattr__(name: str):
    # lazy: evaluation/methods.py reads the algorithm registry, which itself builds its networks from modules.models
    if name == "load_policy":
        from pushavoid_trl.evaluation.methods import load_policy

        return load_policy
    raise AttributeError(f"module 'pushavoid_trl.modules' has no attribute {name!r}")
