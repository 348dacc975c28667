"""Policy and value networks for every agent, built from torchrl modules.

All agents share one MDP: ``observation`` (425,) f32 in, and either the preference vector
``action`` Bounded(-1, 1, (8,)) (TD3, AE-TD3, DDPG, SAC; the shield or an argmax turns it into a
primitive) or a discrete ``action`` over the 8 primitives (DQN). Sizes come from config; the
defaults are the paper's (MLP (512, 512) ReLU, tanh actor, linear critic).
"""

from __future__ import annotations

from collections.abc import Sequence

from tensordict.nn import (
    NormalParamExtractor,
    TensorDictModule,
    TensorDictSequential,
)
from tensordict.utils import NestedKey
from torch import nn
from torchrl.data import Bounded, TensorSpec
from torchrl.modules import (
    MLP,
    AdditiveGaussianModule,
    EGreedyModule,
    OrnsteinUhlenbeckProcessModule,
    ProbabilisticActor,
    QValueActor,
    TanhModule,
    TanhNormal,
    ValueOperator,
)

__all__ = [
    "make_td3_actor",
    "make_qvalue",
    "make_sac_actor",
    "make_dqn_actor",
    "make_exploration",
    "make_egreedy",
]

_ACTIVATIONS: dict[str, type[nn.Module]] = {"relu": nn.ReLU, "tanh": nn.Tanh, "elu": nn.ELU}


def _activation(name: str) -> type[nn.Module]:
    try:
        return _ACTIVATIONS[name]
    except KeyError:
        raise ValueError(f"unknown activation {name!r}; expected one of {sorted(_ACTIVATIONS)}") from None


def _bounded(spec: TensorSpec) -> Bounded:
    if not isinstance(spec, Bounded):
        raise TypeError(f"a continuous agent needs a Bounded action spec, got {type(spec).__name__}")
    return spec


def make_td3_actor(
    obs_dim: int,
    action_spec: TensorSpec,
    num_cells: Sequence[int] = (512, 512),
    activation: str = "relu",
    *,
    obs_key: NestedKey = "observation",
    action_key: NestedKey = "action",
    previous_primitive_key: NestedKey | None = None,
    history_length: int = 1,
    cage_sensor_key: NestedKey | None = None,
    cage_sensor_width: int = 1,
) -> TensorDictSequential:
    """Deterministic actor: MLP -> tanh squashed into the action bounds (TD3, AE-TD3, DDPG).

    The MLP writes an unbounded ``param``; ``TanhModule`` maps it into ``action_spec`` so the
    output is always a valid preference vector, which is what the BC target (+-1) lives in.
    ``previous_primitive_key`` (e.g. ``"previous_primitive"``) adds the last executed primitive, one-hot over
    the action's dims, as a second input (torchrl's ``MLP`` concatenates its inputs); ``history_length`` K says
    the key holds the last K of them (``primitive_history``, ``K * act_dim`` wide). ``cage_sensor_key`` adds the
    ``cage_sensor_width``-wide cage sensor (``transforms.cage_sensor``) as the last input.
    """
    spec = _bounded(action_spec)
    act_dim = spec.shape[-1]
    in_keys = [obs_key] if previous_primitive_key is None else [obs_key, previous_primitive_key]
    if cage_sensor_key is not None:
        in_keys.append(cage_sensor_key)
    mlp = MLP(
        in_features=obs_dim + (0 if previous_primitive_key is None else act_dim * int(history_length))
        + (0 if cage_sensor_key is None else int(cage_sensor_width)),
        out_features=act_dim,
        num_cells=list(num_cells),
        activation_class=_activation(activation),
    )
    return TensorDictSequential(
        TensorDictModule(mlp, in_keys=in_keys, out_keys=["param"]),
        TanhModule(in_keys=["param"], out_keys=[action_key], spec=spec),
    )


def make_qvalue(
    obs_dim: int,
    act_dim: int,
    num_cells: Sequence[int] = (512, 512),
    activation: str = "relu",
    *,
    obs_key: NestedKey = "observation",
    action_key: NestedKey = "action",
) -> ValueOperator:
    """Q(o, a) with a linear output. One module: TD3/SAC losses replicate it into twin critics."""
    mlp = MLP(
        in_features=obs_dim + act_dim,
        out_features=1,
        num_cells=list(num_cells),
        activation_class=_activation(activation),
    )
    return ValueOperator(mlp, in_keys=[obs_key, action_key])


def make_sac_actor(
    obs_dim: int,
    action_spec: TensorSpec,
    num_cells: Sequence[int] = (512, 512),
    activation: str = "relu",
    *,
    obs_key: NestedKey = "observation",
    action_key: NestedKey = "action",
) -> ProbabilisticActor:
    """SAC's stochastic actor: MLP -> (loc, scale) -> TanhNormal inside the action bounds."""
    spec = _bounded(action_spec)
    act_dim = spec.shape[-1]
    mlp = MLP(
        in_features=obs_dim,
        out_features=2 * act_dim,
        num_cells=list(num_cells),
        activation_class=_activation(activation),
    )
    net = nn.Sequential(mlp, NormalParamExtractor(scale_mapping="biased_softplus_1.0"))
    module = TensorDictModule(net, in_keys=[obs_key], out_keys=["loc", "scale"])
    return ProbabilisticActor(
        module,
        in_keys=["loc", "scale"],
        out_keys=[action_key],
        spec=spec,
        distribution_class=TanhNormal,
        distribution_kwargs={"low": spec.space.low, "high": spec.space.high},
        return_log_prob=False,
    )


def make_dqn_actor(
    obs_dim: int,
    action_spec: TensorSpec,
    num_cells: Sequence[int] = (512, 512),
    activation: str = "relu",
    *,
    obs_key: NestedKey = "observation",
    action_mask_key: NestedKey | None = "action_mask",
) -> QValueActor:
    """Q-values over the 8 primitives; with ``action_mask_key`` the greedy choice skips masked ones."""
    n = action_spec.space.n
    mlp = MLP(
        in_features=obs_dim,
        out_features=n,
        num_cells=list(num_cells),
        activation_class=_activation(activation),
    )
    return QValueActor(mlp, in_keys=[obs_key], spec=action_spec, action_mask_key=action_mask_key)


def make_exploration(
    kind: str,
    action_spec: TensorSpec,
    *,
    sigma_init: float = 0.1,
    sigma_end: float = 0.1,
    annealing_num_steps: int = 1,
    theta: float = 0.15,
) -> nn.Module:
    """Exploration noise for the deterministic actors: ``gaussian`` (TD3) or ``ou`` (DDPG).

    Call ``.step(frames)`` after each collected batch to anneal it; its state is a buffer,
    so it is saved with the policy's ``state_dict``.
    """
    spec = _bounded(action_spec)
    if kind == "gaussian":
        return AdditiveGaussianModule(
            spec=spec,
            sigma_init=sigma_init,
            sigma_end=sigma_end,
            annealing_num_steps=max(1, int(annealing_num_steps)),
        )
    if kind == "ou":
        return OrnsteinUhlenbeckProcessModule(
            spec=spec,
            sigma=sigma_init,
            theta=theta,
            annealing_num_steps=max(1, int(annealing_num_steps)),
        )
    raise ValueError(f"unknown exploration noise {kind!r}; expected 'gaussian' or 'ou'")


def make_egreedy(
    action_spec: TensorSpec,
    *,
    eps_init: float = 1.0,
    eps_end: float = 0.05,
    annealing_num_steps: int = 1000,
    action_mask_key: NestedKey | None = "action_mask",
) -> EGreedyModule:
    """Epsilon-greedy over the 8 primitives; random picks respect ``action_mask`` when given."""
    return EGreedyModule(
        spec=action_spec,
        eps_init=eps_init,
        eps_end=eps_end,
        annealing_num_steps=max(1, int(annealing_num_steps)),
        action_mask_key=action_mask_key,
    )


def count_parameters(module: nn.Module) -> int:
    """Number of trainable scalars (used in logs and the benchmark header)."""
    return sum(p.numel() for p in module.parameters() if p.requires_grad)

