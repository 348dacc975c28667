"""The action shield as three TorchRL transforms: look-ahead mask, masked argmax, override penalty.

Paper section 2.5 (Figure 5). The transforms are generic: they know nothing of the robot or the scene. Each has
one job and declares what it writes in its spec transforms; they talk only through those public keys:

* :class:`ShieldMask` (forward, reset and every step): given a **predictor** ``td -> configs (..., A, H, dof)``
  (the configuration after each of the ``A`` primitives at each of ``H`` look-ahead steps; for the orchard the
  env's own differential IK), a **capsule model** ``configs (..., dof) -> (a (..., C, 3), b (..., C, 3),
  radius (C,))`` (the robot's bounding capsules) and the keys of a semantic Gaussian map
  (``gaussians/mean, cov, sem, valid``, optionally ``opacity``, ``hits``), it writes ``action_mask`` (A,) bool
  (True = feasible) and the per-primitive Mahalanobis margin ``shield/margin`` (A,) (``sqrt(q_min) - k`` over the
  swept capsules and the local rigid Gaussians, ``+inf`` when nothing is near), and owns the cache and its
  bookkeeping (``shield/cache/*``, ``shield/recomputed``, ``shield/recompute_count``, ``shield/n_local``). The
  cache's break actions read the primitive the env executed from the step's (inner) ``action``.
* :class:`MaskedArgmax` (inverse + action spec): the policy's preference vector (``Bounded(-1, 1, (A,))``, the
  outer action) becomes the primitive index (the inner ``Categorical(A)`` action) by a masked argmax over
  ``action_mask`` with ties broken by ``shield/margin``; it reports ``shield/overridden``, ``shield/all_masked``
  and ``shield/action_index``. In ``"index"`` mode the action spec is left alone and a masked index is replaced.
* :class:`OverridePenalty`: adds the mild negative reward on the steps whose ``shield/overridden`` is True.

``make_shield(...)`` (and its compatible spelling ``ActionShield(...)``) returns the composed default, a
``Compose(ShieldMask, MaskedArgmax, OverridePenalty)``. See ``docs/shield.md``.
"""

from __future__ import annotations

import math
from collections.abc import Callable
from typing import Literal

import torch
from tensordict import TensorDictBase
from tensordict.utils import NestedKey
from torchrl.data import Binary, Bounded, Categorical, Composite, Unbounded
from torchrl.envs.transforms import Compose, Transform

from pushavoid_trl.gaussians.collision import (
    Inflation,
    inflated_precision,
    segment_min_quadratic,
    select_local_gaussians,
    select_near_capsules,
)

__all__ = ["ActionShield", "DEFAULT_MAP_KEYS", "MaskedArgmax", "OverridePenalty", "ShieldMask", "make_shield"]

Predictor = Callable[[TensorDictBase], torch.Tensor]
CapsuleModel = Callable[[torch.Tensor], tuple[torch.Tensor, torch.Tensor, torch.Tensor]]
MaskFn = Callable[[TensorDictBase], tuple[torch.Tensor, torch.Tensor, torch.Tensor]]

DEFAULT_MAP_KEYS: dict[str, NestedKey | None] = {
    "mean": ("gaussians", "mean"),
    "cov": ("gaussians", "cov"),
    "sem": ("gaussians", "sem"),
    "valid": ("gaussians", "valid"),
    "opacity": ("gaussians", "opacity"),
    "hits": None,  # optional: ("gaussians", "hits") with min_hits > 1
}

MARGIN_KEY: NestedKey = ("shield", "margin")
OVERRIDDEN_KEY: NestedKey = ("shield", "overridden")
ALL_MASKED_KEY: NestedKey = ("shield", "all_masked")
INDEX_KEY: NestedKey = ("shield", "action_index")


def _quat_angle(q1: torch.Tensor, q2: torch.Tensor) -> torch.Tensor:
    """Rotation angle (rad) between unit quaternions (any component order, sign-invariant)."""
    dot = (q1 * q2).sum(-1).abs() / (q1.norm(dim=-1) * q2.norm(dim=-1)).clamp_min(1e-12)
    return 2.0 * torch.acos(dot.clamp(max=1.0))


def _set_unshared(td: TensorDictBase, key: NestedKey, value: torch.Tensor) -> None:
    """``td.set(key, value)`` without writing into a sub-tensordict that ``td`` shares with its caller.

    An inverse transform gets a shallow clone of the caller's tensordict (``Transform.inv``), whose nested
    tensordicts are still the caller's; writing ``("shield", "overridden")`` there would change the caller's
    current observation. The parents on the path are shallow-cloned first, so only this step's input sees it.
    """
    if isinstance(key, tuple) and len(key) > 1:
        sub = td.get(key[0], None)
        if isinstance(sub, TensorDictBase):
            sub = sub.clone(False)
            td.set(key[0], sub)
            _set_unshared(sub, key[1:], value)
            return
    td.set(key, value)


def _flag_spec(batch_shape: torch.Size, device) -> Binary:
    return Binary(1, shape=(*batch_shape, 1), dtype=torch.bool, device=device)


class ShieldMask(Transform):
    """Mask the primitives whose look-ahead hits a rigid Gaussian (``action_mask``, ``shield/margin``), with a cache.

    Args:
        predictor: ``td -> (..., A, H, dof)`` predicted configurations of every primitive over the horizon.
        capsule_model: ``configs -> (a, b, radius)``, endpoints ``(..., C, 3)`` and radii ``(C,)``.
        num_actions: ``A`` (8 in the paper: +x, -x, +y, -y, +z, -z, open, close).
        mask_key: where the mask is written.
        action_key: the env's (inner) index action; read on every step for ``cache_break_actions`` only.
        ee_pos_key, ee_quat_key, phase_key: inputs of the cache criteria; ``ee_pos_key`` is also the centre
            of the local-Gaussian selection. ``ee_quat_key``/``phase_key`` may be ``None`` (criterion skipped).
        map_keys: the Gaussian map entries (``mean``, ``cov``, ``sem``, ``valid``, optional ``opacity``, ``hits``).
        k_sigma: the envelope's sigma multiple (paper and issue: 2).
        rigid_threshold, rigid_class: a Gaussian is an obstacle when ``sem[rigid_class] > rigid_threshold``.
        selection: how the fixed-size set of ``max_obstacles`` rigid Gaussians is chosen (constant cost;
            ``shield/n_local`` reports how many qualified before truncation). ``"ee"``: the nearest within
            ``local_radius`` of the end-effector (``local_radius`` must cover the look-ahead reach of every
            capsule). ``"swept"``: the lossless prefilter of ``select_near_capsules`` around the predicted
            capsules themselves (no radius to tune; right for long links such as a forearm).
        adaptive_slots: gather only the next power of two (>= 8, <= ``max_obstacles``) above the largest
            qualifying count instead of always ``max_obstacles``: same result, cost follows the neighbourhood.
        min_opacity: Gaussians below it are ignored (needs ``map_keys["opacity"]``).
        min_hits: Gaussians observed fewer times are ignored (needs ``map_keys["hits"]``). With a noisy
            detector a single mislabelled pixel makes a one-hit "rigid" Gaussian on a flexible branch; the next
            view fuses it back below the threshold. Requiring 2 hits keeps such flickers from masking the
            pushes the method exists for, at the price of a one-step delay for a newly seen rigid surface.
        inflation: ``"additive"`` (Sigma + r^2 I, the issue's) or ``"outer"`` (always conservative), see
            ``pushavoid_trl.gaussians.collision``.
        sweep: also test the segments joining each capsule endpoint between consecutive look-ahead steps, so the
            path between steps is covered (exactly, for a translating point robot).
        cache: reuse the last mask while the paper's criteria hold: ``|dx_ee| <= cache_max_dx`` (m),
            orientation change ``<= cache_max_dtheta_deg``, steps since compute ``<= cache_max_steps`` and
            phase unchanged.
        cache_margin: capsule radius inflation (m) while the cache is on. ``0.0`` (default) is the paper's literal
            behaviour: a reused mask was computed up to ``cache_max_dx`` away, so it is not a guarantee.
            ``cache_margin=cache_max_dx`` makes it one (for translations, whenever the inflation contains the
            true envelope, see the collision module) at the price of a more conservative mask: in the dense
            benchmark map it boxed the robot in with ``inflation="additive"``.
        cache_break_actions: primitive indices after which the cache is never served (the orchard's gripper
            primitives 6, 7: they move the finger capsules, which the pose criteria do not see).
        enabled: ``False``: all-True mask, ``+inf`` margin, nothing computed (unshielded baselines).
        mask_fn: optional ``td -> (mask (..., A) bool, margin (..., A), n (..., 1))`` that replaces the Gaussian
            test (e.g. a physics ground truth); the cache works unchanged. ``n`` is written to ``shield/n_local``.
    """

    def __init__(
        self,
        predictor: Predictor,
        capsule_model: CapsuleModel,
        *,
        num_actions: int = 8,
        mask_key: NestedKey = "action_mask",
        action_key: NestedKey = "action",
        ee_pos_key: NestedKey = ("arm", "ee_pos"),
        ee_quat_key: NestedKey | None = ("arm", "ee_quat"),
        phase_key: NestedKey | None = ("task", "phase"),
        map_keys: dict[str, NestedKey | None] | None = None,
        k_sigma: float = 2.0,
        rigid_threshold: float = 0.5,
        rigid_class: int = 3,
        selection: Literal["ee", "swept"] = "ee",
        local_radius: float = 0.5,
        max_obstacles: int = 256,
        min_opacity: float = 0.0,
        min_hits: int = 1,
        adaptive_slots: bool = True,
        inflation: Inflation = "additive",
        sweep: bool = True,
        cache: bool = True,
        cache_max_dx: float = 0.02,
        cache_max_dtheta_deg: float = 5.0,
        cache_max_steps: int = 10,
        cache_margin: float = 0.0,
        cache_break_actions: tuple[int, ...] = (),
        enabled: bool = True,
        mask_fn: MaskFn | None = None,
    ) -> None:
        keys = dict(DEFAULT_MAP_KEYS)
        if map_keys is not None:
            unknown = set(map_keys) - set(keys)
            if unknown:
                raise ValueError(f"unknown map_keys {sorted(unknown)}; expected a subset of {sorted(keys)}")
            keys.update(map_keys)
        for name in ("mean", "cov", "sem", "valid"):
            if keys[name] is None:
                raise ValueError(f"map_keys[{name!r}] is required")
        if selection not in ("ee", "swept"):
            raise ValueError(f"selection must be 'ee' or 'swept', got {selection!r}")
        if inflation not in ("additive", "outer"):
            raise ValueError(f"inflation must be 'additive' or 'outer', got {inflation!r}")
        if k_sigma <= 0 or num_actions < 1 or max_obstacles < 0 or cache_max_steps < 0:
            raise ValueError(
                f"bad shield parameter: k_sigma={k_sigma}, num_actions={num_actions}, "
                f"max_obstacles={max_obstacles}, cache_max_steps={cache_max_steps}"
            )
        self.predictor, self.capsule_model = predictor, capsule_model
        self.num_actions = int(num_actions)
        self.mask_key, self.action_key = mask_key, action_key
        self.ee_pos_key, self.ee_quat_key, self.phase_key = ee_pos_key, ee_quat_key, phase_key
        self.map_keys = keys
        self.k_sigma, self.rigid_threshold, self.rigid_class = float(k_sigma), float(rigid_threshold), int(rigid_class)
        self.local_radius, self.max_obstacles, self.min_opacity = float(local_radius), int(max_obstacles), min_opacity
        self.min_hits = int(min_hits)
        self.inflation, self.sweep = inflation, bool(sweep)
        self.selection, self.adaptive_slots = selection, bool(adaptive_slots)
        self.cache = bool(cache)
        self.cache_max_dx, self.cache_max_steps = float(cache_max_dx), int(cache_max_steps)
        self.cache_max_dtheta = math.radians(cache_max_dtheta_deg)
        if cache_margin < 0:
            raise ValueError(f"cache_margin must be >= 0, got {cache_margin}")
        self.cache_margin = float(cache_margin) if cache else 0.0
        self.cache_break_actions = tuple(int(i) for i in cache_break_actions)
        if any(not 0 <= i < num_actions for i in self.cache_break_actions):
            raise ValueError(f"cache_break_actions must be primitive indices in [0, {num_actions}), "
                             f"got {cache_break_actions}")
        self.enabled = bool(enabled)
        self.mask_fn = mask_fn
        self.margin_key = MARGIN_KEY
        self.recomputed_key = ("shield", "recomputed")
        self.count_key = ("shield", "recompute_count")
        self.n_local_key = ("shield", "n_local")
        self.cache_keys = {
            "pos": ("shield", "cache", "ee_pos"),
            "quat": ("shield", "cache", "ee_quat"),
            "phase": ("shield", "cache", "phase"),
            "age": ("shield", "cache", "age"),
        }
        out_keys = [mask_key, self.margin_key, self.recomputed_key, self.count_key, self.n_local_key,
                    self.cache_keys["pos"], self.cache_keys["age"]]
        if ee_quat_key is not None:
            out_keys.append(self.cache_keys["quat"])
        if phase_key is not None:
            out_keys.append(self.cache_keys["phase"])
        in_keys = [ee_pos_key] + [k for k in (ee_quat_key, phase_key) if k is not None]
        in_keys += [v for v in keys.values() if v is not None]
        super().__init__(in_keys=in_keys, out_keys=out_keys)
        #: total masks computed by this instance (all envs of the batch), for benchmarks
        self.total_recomputes = 0

    # ------------------------------------------------------------------------------------------------ geometry
    @torch.no_grad()
    def compute_mask(self, td: TensorDictBase) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
        """Look-ahead of every primitive against the local rigid Gaussians, ignoring the cache.

        Returns ``(mask (..., A) bool, margin (..., A) float, n_local (..., 1) int64)``.
        """
        A, k = self.num_actions, self.k_sigma
        configs = self.predictor(td)
        if configs.ndim < 3 or configs.shape[-3] != A:
            raise ValueError(f"predictor must return (..., {A}, H, dof) configurations, got {tuple(configs.shape)}")
        a, b, radius = self.capsule_model(configs)
        if a.shape != b.shape or a.shape[:-2] != configs.shape[:-1] or a.shape[-1] != 3:
            raise ValueError(
                f"capsule_model must return a, b of shape {(*configs.shape[:-1], 'C', 3)}; got a {tuple(a.shape)}, "
                f"b {tuple(b.shape)}"
            )
        C = a.shape[-2]
        radius = torch.as_tensor(radius, dtype=a.dtype, device=a.device).reshape(-1)
        if radius.numel() != C:
            raise ValueError(f"capsule_model returned {radius.numel()} radii for {C} capsules")
        H = a.shape[-3]
        cap = torch.arange(C, device=a.device)
        seg_a, seg_b, seg_c = [a.flatten(-3, -2)], [b.flatten(-3, -2)], [cap.repeat(H)]
        if self.sweep and H > 1:
            point_like = bool(torch.equal(a, b))
            ends = [a] if point_like else [a, b]
            for e in ends:  # each endpoint's path from step h to h + 1
                seg_a.append(e[..., :-1, :, :].flatten(-3, -2))
                seg_b.append(e[..., 1:, :, :].flatten(-3, -2))
                seg_c.append(cap.repeat(H - 1))
        seg_a, seg_b, seg_c = torch.cat(seg_a, -2), torch.cat(seg_b, -2), torch.cat(seg_c)  # (..., A, S, 3), (S,)

        mk = self.map_keys
        mean, cov, sem, valid = (td.get(mk[n]) for n in ("mean", "cov", "sem", "valid"))
        if self.min_hits > 1 and mk.get("hits") is not None:
            valid = valid & (td.get(mk["hits"]) >= self.min_hits)
        opacity = td.get(mk["opacity"]) if mk["opacity"] is not None and self.min_opacity > 0 else None
        r_eff = radius + self.cache_margin
        common = dict(max_count=self.max_obstacles, class_index=self.rigid_class, threshold=self.rigid_threshold,
                      opacity=opacity, min_opacity=self.min_opacity, adaptive=self.adaptive_slots)
        if self.selection == "ee":
            mean_k, cov_k, ok_k, n_found = select_local_gaussians(
                mean, cov, sem, valid, td.get(self.ee_pos_key), radius=self.local_radius, **common
            )
        else:  # bounding segment of every capsule over candidates x steps, and the largest deviation from it
            a_bar, b_bar = a.mean(dim=(-4, -3)), b.mean(dim=(-4, -3))  # (..., C, 3)
            dev = torch.maximum((a - a_bar[..., None, None, :, :]).norm(dim=-1),
                                (b - b_bar[..., None, None, :, :]).norm(dim=-1))
            spread = dev.amax(dim=(-3, -2))  # (..., C)
            mean_k, cov_k, ok_k, n_found = select_near_capsules(
                mean, cov, sem, valid, a_bar, b_bar, r_eff, spread, k=k, inflation=self.inflation, **common
            )
        batch = configs.shape[:-3]
        if mean_k.shape[-2] == 0:
            margin = torch.full((*batch, A), float("inf"), dtype=a.dtype, device=a.device)
        else:
            prec = inflated_precision(cov_k.to(a.dtype), r_eff, k=k, inflation=self.inflation)
            prec = prec.index_select(-4, seg_c).unsqueeze(-5)  # (..., 1, S, K, 3, 3)
            q, _ = segment_min_quadratic(seg_a, seg_b, mean_k.to(a.dtype).unsqueeze(-3), prec)  # (..., A, S, K)
            m = (q.sqrt() - k).masked_fill(~ok_k[..., None, None, :], float("inf"))
            margin = m.flatten(-2).amin(-1)
        return margin >= 0, margin, n_found.unsqueeze(-1)

    # ------------------------------------------------------------------------------------------------ forward
    def _fresh(self, td: TensorDictBase) -> dict[NestedKey, torch.Tensor]:
        batch = td.batch_size
        if self.enabled:
            mask, margin, n_local = (self.mask_fn or self.compute_mask)(td)
        else:
            dev = td.get(self.ee_pos_key).device
            mask = torch.ones(*batch, self.num_actions, dtype=torch.bool, device=dev)
            margin = torch.full((*batch, self.num_actions), float("inf"), device=dev)
            n_local = torch.zeros(*batch, 1, dtype=torch.int64, device=dev)
        out = {self.mask_key: mask, self.margin_key: margin.float(), self.n_local_key: n_local}
        out[self.cache_keys["pos"]] = td.get(self.ee_pos_key).clone()
        if self.ee_quat_key is not None:
            out[self.cache_keys["quat"]] = td.get(self.ee_quat_key).clone()
        if self.phase_key is not None:
            out[self.cache_keys["phase"]] = td.get(self.phase_key).clone()
        out[self.cache_keys["age"]] = torch.zeros(*batch, 1, dtype=torch.int64, device=mask.device)
        return out

    @staticmethod
    def _write(td: TensorDictBase, values: dict[NestedKey, torch.Tensor]) -> TensorDictBase:
        for key, val in values.items():
            td.set(key, val)
        return td

    def _call(self, next_tensordict: TensorDictBase) -> TensorDictBase:
        """Stateless forward (e.g. on stored data): always recomputes the mask."""
        values = self._fresh(next_tensordict)
        batch, dev = next_tensordict.batch_size, values[self.mask_key].device
        false = torch.zeros(*batch, 1, dtype=torch.bool, device=dev)
        values.update({
            self.recomputed_key: false | self.enabled,
            self.count_key: torch.full((*batch, 1), int(self.enabled), dtype=torch.int64, device=dev),
        })
        self.total_recomputes += int(next_tensordict.batch_size.numel()) if self.enabled else 0
        return self._write(next_tensordict, values)

    def forward(self, tensordict: TensorDictBase) -> TensorDictBase:
        """Outside an env (stored data, a replay buffer): the mask of every state, computed afresh."""
        return self._call(tensordict)

    def _reset(self, tensordict: TensorDictBase, tensordict_reset: TensorDictBase) -> TensorDictBase:
        return self._call(tensordict_reset)

    def cache_valid(self, prev: TensorDictBase, nxt: TensorDictBase) -> torch.Tensor | None:
        """``(..., 1)`` bool: may the mask computed at ``prev``'s cache point be served at ``nxt``? ``None`` if the
        cache state is missing (then everything is recomputed). ``prev`` is the step's input: its
        ``action_key`` holds the primitive the env executed (after every inverse transform)."""
        ck = self.cache_keys
        needed = [self.mask_key, self.margin_key, self.n_local_key, self.count_key, ck["pos"], ck["age"]]
        if self.ee_quat_key is not None:
            needed.append(ck["quat"])
        if self.phase_key is not None:
            needed.append(ck["phase"])
        if any(prev.get(key, None) is None for key in needed):
            return None
        ok = (nxt.get(self.ee_pos_key) - prev.get(ck["pos"])).norm(dim=-1, keepdim=True) <= self.cache_max_dx
        ok = ok & (prev.get(ck["age"]) + 1 <= self.cache_max_steps)
        ran = prev.get(self.action_key, None) if self.cache_break_actions else None
        if ran is not None:
            # e.g. the gripper primitives: they move the fingers, which the pose criteria do not see
            brk = torch.zeros_like(ok)
            for i in self.cache_break_actions:
                brk = brk | (ran == i).reshape(ok.shape)
            ok = ok & ~brk
        if self.ee_quat_key is not None:
            ang = _quat_angle(nxt.get(self.ee_quat_key), prev.get(ck["quat"])).unsqueeze(-1)
            ok = ok & (ang <= self.cache_max_dtheta + 1e-6)
        if self.phase_key is not None:
            same = nxt.get(self.phase_key) == prev.get(ck["phase"])
            ok = ok & same.reshape(*same.shape[: nxt.batch_dims], -1).all(-1, keepdim=True)
        return ok

    def _step(self, tensordict: TensorDictBase, next_tensordict: TensorDictBase) -> TensorDictBase:
        batch = next_tensordict.batch_size
        valid = self.cache_valid(tensordict, next_tensordict) if (self.cache and self.enabled) else None
        if valid is None or not bool(valid.any()):
            values = self._fresh(next_tensordict)
            need = torch.ones(*batch, 1, dtype=torch.bool, device=values[self.mask_key].device)
        else:
            need = ~valid
            ck = self.cache_keys
            served_keys = [self.mask_key, self.margin_key, self.n_local_key, *[ck[n] for n in ck]]
            values = {key: tensordict.get(key).clone() for key in served_keys if tensordict.get(key, None) is not None}
            values[ck["age"]] = values[ck["age"]] + 1
            if bool(need.any()):  # recompute only the envs whose cache expired
                idx = need.reshape(batch)
                fresh = self._fresh(next_tensordict[idx]) if len(batch) else self._fresh(next_tensordict)
                for key, val in fresh.items():
                    if len(batch):
                        values[key][idx] = val
                    else:
                        values[key] = val
        prev_count = tensordict.get(self.count_key, None)
        prev_count = torch.zeros_like(need, dtype=torch.int64) if prev_count is None else prev_count
        need = need & self.enabled  # a disabled shield computes nothing
        self.total_recomputes += int(need.sum())
        values[self.recomputed_key] = need
        values[self.count_key] = prev_count + need.long()
        return self._write(next_tensordict, values)

    # ------------------------------------------------------------------------------------------------ specs
    def transform_observation_spec(self, observation_spec: Composite) -> Composite:
        bs, A = observation_spec.shape, self.num_actions
        for key in [self.ee_pos_key, *[v for v in self.map_keys.values() if v is not None]]:
            if key not in observation_spec.keys(True):
                raise KeyError(f"ShieldMask: {key!r} is not in the env's observation spec")
        dev = observation_spec[self.ee_pos_key].device
        observation_spec[self.mask_key] = Binary(A, shape=(*bs, A), dtype=torch.bool, device=dev)
        observation_spec[self.margin_key] = Unbounded((*bs, A), dtype=torch.float32, device=dev)
        observation_spec[self.recomputed_key] = _flag_spec(bs, dev)
        observation_spec[self.count_key] = Unbounded((*bs, 1), dtype=torch.int64, device=dev)
        observation_spec[self.n_local_key] = Unbounded((*bs, 1), dtype=torch.int64, device=dev)
        observation_spec[self.cache_keys["pos"]] = observation_spec[self.ee_pos_key].clone()
        observation_spec[self.cache_keys["age"]] = Unbounded((*bs, 1), dtype=torch.int64, device=dev)
        for name, key in (("quat", self.ee_quat_key), ("phase", self.phase_key)):
            if key is not None:
                if key not in observation_spec.keys(True):
                    raise KeyError(f"ShieldMask: {key!r} is not in the env's observation spec")
                observation_spec[self.cache_keys[name]] = observation_spec[key].clone()
        return observation_spec

    def __repr__(self) -> str:
        return (f"{type(self).__name__}(enabled={self.enabled}, k_sigma={self.k_sigma}, selection={self.selection}, "
                f"cache={self.cache}, cache_margin={self.cache_margin})")

class MaskedArgmax(Transform):
    """Inverse: the policy's preference vector (outer ``Bounded(-1, 1, (A,))``) -> the env's primitive index
    (inner ``Categorical(A)``), the argmax over the feasible primitives of ``action_mask``.

    A tie among the feasible maxima (e.g. a +1/-1 vector whose +1 was masked) goes to the tied primitive with
    the largest ``shield/margin``, not to the lowest index; when every primitive is masked the one of largest
    margin (least risk) runs. ``action_mode="index"`` (DQN) keeps the env's ``Categorical(A)`` action (feed
    ``action_mask`` to torchrl's ``ActionMask``) and replaces a masked index by the feasible primitive of largest
    margin, so the hard constraint holds. ``enabled=False`` ignores the mask: a plain argmax.

    The step's decision is written to declared keys, ``shield/overridden`` (the raw argmax, or the raw index, was
    masked), ``shield/all_masked`` and ``shield/action_index`` (the primitive executed); reset and the stateless
    forward write ``False``, ``False``, ``-1``. The inverse sets them on the step's input (parents shallow-cloned,
    so the caller's observation is untouched) and ``_step`` publishes them in ``next``.
    """

    def __init__(
        self,
        num_actions: int = 8,
        *,
        action_key: NestedKey = "action",
        mask_key: NestedKey = "action_mask",
        margin_key: NestedKey = MARGIN_KEY,
        overridden_key: NestedKey = OVERRIDDEN_KEY,
        all_masked_key: NestedKey = ALL_MASKED_KEY,
        index_key: NestedKey = INDEX_KEY,
        action_mode: Literal["preference", "index"] = "preference",
        enabled: bool = True,
    ) -> None:
        if action_mode not in ("preference", "index"):
            raise ValueError(f"action_mode must be 'preference' or 'index', got {action_mode!r}")
        if num_actions < 1:
            raise ValueError(f"num_actions must be >= 1, got {num_actions}")
        self.num_actions, self.action_mode, self.enabled = int(num_actions), action_mode, bool(enabled)
        self.action_key, self.mask_key, self.margin_key = action_key, mask_key, margin_key
        self.overridden_key, self.all_masked_key, self.index_key = overridden_key, all_masked_key, index_key
        self._decision_keys = (overridden_key, all_masked_key, index_key)
        super().__init__(in_keys=[mask_key, margin_key], out_keys=list(self._decision_keys),
                         in_keys_inv=[action_key], out_keys_inv=[action_key])
        self._inner_action_spec = None

    # ------------------------------------------------------------------------------------------------ inverse
    def _inner_spec(self) -> tuple[torch.dtype, torch.Size]:
        """dtype and per-env shape of the env's own (inner) index action."""
        if self._inner_action_spec is None:
            if self.parent is None:
                raise RuntimeError("MaskedArgmax's inverse needs a parent env (use it inside a TransformedEnv)")
            # ``parent`` is the env *below* this transform: its action spec is the inner one
            full = self.parent.full_action_spec
            self._set_inner(full[self.action_key], full.shape)
        return self._inner_action_spec

    def _set_inner(self, inner, batch_shape: torch.Size) -> None:
        if not isinstance(inner, Categorical) or inner.space.n != self.num_actions:
            raise TypeError(
                f"MaskedArgmax needs the env's {self.action_key!r} spec to be Categorical({self.num_actions}), "
                f"got {inner}"
            )
        self._inner_action_spec = (inner.dtype, inner.shape[len(batch_shape):])

    def _inv_call(self, tensordict: TensorDictBase) -> TensorDictBase:
        action = tensordict.get(self.action_key, None)
        if action is None:
            if self.missing_tolerance:
                return tensordict
            raise KeyError(f"MaskedArgmax: action key {self.action_key!r} not found in the input tensordict")
        batch, A = tensordict.batch_size, self.num_actions
        inner_dtype, inner_shape = self._inner_spec()
        mask = tensordict.get(self.mask_key, None) if self.enabled else None
        if mask is None:
            if self.enabled:
                raise KeyError(
                    f"MaskedArgmax: {self.mask_key!r} missing from the input tensordict; reset the env first"
                )
            mask = torch.ones(*batch, A, dtype=torch.bool, device=action.device)
        if mask.shape[-1] != A:
            raise ValueError(f"MaskedArgmax: {self.mask_key!r} must have last dim {A}, got {tuple(mask.shape)}")
        margin = tensordict.get(self.margin_key, None)
        if margin is None:
            margin = torch.zeros(*batch, A, device=action.device)
        all_masked = ~mask.any(-1)
        least_risk = margin.argmax(-1)
        if self.action_mode == "preference":
            if action.shape[-1] != A:
                raise ValueError(f"MaskedArgmax: preference {self.action_key!r} must have last dim {A}, "
                                 f"got {tuple(action.shape)}")
            low = torch.finfo(torch.float32).min
            pref = torch.nan_to_num(action.float(), nan=low, posinf=torch.finfo(torch.float32).max, neginf=low)
            raw = pref.argmax(-1)
            # masked argmax; a tie among the feasible maxima (e.g. a +1/-1 vector whose +1 was masked) goes to
            # the tied primitive with the largest margin, not to the lowest index
            feasible_pref = pref.masked_fill(~mask, float("-inf"))
            tied = mask & (feasible_pref == feasible_pref.amax(-1, keepdim=True))
            chosen = margin.float().masked_fill(~tied, float("-inf")).argmax(-1)
        else:
            raw = action.reshape(batch).long().clamp(0, A - 1)
            safest_feasible = margin.masked_fill(~mask, float("-inf")).argmax(-1)
            raw_ok = mask.gather(-1, raw.unsqueeze(-1)).squeeze(-1)
            chosen = torch.where(raw_ok, raw, safest_feasible)
        chosen = torch.where(all_masked, least_risk, chosen)
        overridden = ~mask.gather(-1, raw.unsqueeze(-1))
        tensordict.set(self.action_key, chosen.to(inner_dtype).reshape(torch.Size(batch) + torch.Size(inner_shape)))
        for key, val in zip(self._decision_keys, (overridden, all_masked.unsqueeze(-1), chosen.unsqueeze(-1))):
            _set_unshared(tensordict, key, val)
        return tensordict

    # ------------------------------------------------------------------------------------------------ forward
    def _defaults(self, td: TensorDictBase) -> TensorDictBase:
        batch = td.batch_size
        ref = td.get(self.mask_key, None)
        dev = ref.device if ref is not None else td.device
        false = torch.zeros(*batch, 1, dtype=torch.bool, device=dev)
        td.set(self.overridden_key, false)
        td.set(self.all_masked_key, false.clone())
        td.set(self.index_key, torch.full((*batch, 1), -1, dtype=torch.int64, device=dev))
        return td

    def _call(self, next_tensordict: TensorDictBase) -> TensorDictBase:
        """Stateless forward (e.g. on stored data): no decision was taken, ``False, False, -1``."""
        return self._defaults(next_tensordict)

    def forward(self, tensordict: TensorDictBase) -> TensorDictBase:
        return self._call(tensordict)

    def _reset(self, tensordict: TensorDictBase, tensordict_reset: TensorDictBase) -> TensorDictBase:
        return self._defaults(tensordict_reset)

    def _step(self, tensordict: TensorDictBase, next_tensordict: TensorDictBase) -> TensorDictBase:
        """Publish the decision the inverse wrote on the step's input."""
        batch = next_tensordict.batch_size
        if any(tensordict.get(key, None) is None for key in self._decision_keys):
            return self._defaults(next_tensordict)
        for key in self._decision_keys:
            next_tensordict.set(key, tensordict.get(key).reshape(*batch, 1))
        return next_tensordict

    # ------------------------------------------------------------------------------------------------ specs
    def transform_action_spec(self, action_spec: Composite) -> Composite:
        """Outer ``Bounded(-1, 1, (A,))`` preference vector over the inner ``Categorical(A)`` index."""
        inner = action_spec[self.action_key]
        self._set_inner(inner, action_spec.shape)
        if self.action_mode == "index":
            return action_spec
        action_spec = action_spec.clone()
        action_spec[self.action_key] = Bounded(
            -1.0, 1.0, (*action_spec.shape, self.num_actions), dtype=torch.float32, device=inner.device
        )
        return action_spec

    def transform_observation_spec(self, observation_spec: Composite) -> Composite:
        bs, A = observation_spec.shape, self.num_actions
        if self.enabled and self.mask_key not in observation_spec.keys(True):
            raise KeyError(f"MaskedArgmax: {self.mask_key!r} is not in the env's observation spec "
                           f"(put a ShieldMask before it)")
        dev = observation_spec[self.mask_key].device if self.mask_key in observation_spec.keys(True) \
            else observation_spec.device
        observation_spec[self.overridden_key] = _flag_spec(bs, dev)
        observation_spec[self.all_masked_key] = _flag_spec(bs, dev)
        observation_spec[self.index_key] = Bounded(-1, A - 1, (*bs, 1), dtype=torch.int64, device=dev)
        return observation_spec

    def __repr__(self) -> str:
        return f"{type(self).__name__}(num_actions={self.num_actions}, mode={self.action_mode}, enabled={self.enabled})"


class OverridePenalty(Transform):
    """Adds ``penalty`` (paper: a mild negative reward) to the step's reward where ``shield/overridden`` is True.

    ``shield/overridden`` must be declared in the observation spec (a :class:`MaskedArgmax` before it does that).
    Reset and the stateless forward leave the data alone.
    """

    def __init__(self, penalty: float = -0.1, *, reward_key: NestedKey = "reward",
                 overridden_key: NestedKey = OVERRIDDEN_KEY) -> None:
        if not math.isfinite(penalty):
            raise ValueError(f"penalty must be a finite number, got {penalty}")
        self.penalty, self.reward_key, self.overridden_key = float(penalty), reward_key, overridden_key
        super().__init__(in_keys=[overridden_key], out_keys=[reward_key])

    def forward(self, tensordict: TensorDictBase) -> TensorDictBase:
        return tensordict

    def _reset(self, tensordict: TensorDictBase, tensordict_reset: TensorDictBase) -> TensorDictBase:
        return tensordict_reset

    def _step(self, tensordict: TensorDictBase, next_tensordict: TensorDictBase) -> TensorDictBase:
        if self.penalty == 0.0:
            return next_tensordict
        batch = next_tensordict.batch_size
        reward = next_tensordict.get(self.reward_key, None)
        if reward is None:
            raise KeyError(f"OverridePenalty: reward key {self.reward_key!r} missing from the step output")
        overridden = next_tensordict.get(self.overridden_key, None)
        if overridden is None:
            raise KeyError(f"OverridePenalty: {self.overridden_key!r} missing from the step output "
                           f"(put a MaskedArgmax before it)")
        pen = overridden.reshape(*batch, *([1] * (reward.ndim - len(batch)))).to(reward.dtype) * self.penalty
        next_tensordict.set(self.reward_key, reward + pen)
        return next_tensordict

    def transform_observation_spec(self, observation_spec: Composite) -> Composite:
        if self.overridden_key not in observation_spec.keys(True):
            raise KeyError(f"OverridePenalty: {self.overridden_key!r} is not in the env's observation spec "
                           f"(put a MaskedArgmax before it)")
        return observation_spec

    def __repr__(self) -> str:
        return f"{type(self).__name__}(penalty={self.penalty})"


class ActionShield(Compose):
    """The composed default shield, ``Compose(ShieldMask, MaskedArgmax, OverridePenalty)``, built from one set of
    keyword arguments (the generic API of docs/shield.md; :func:`make_shield` is the same).

    Args:
        predictor, capsule_model: see :class:`ShieldMask`.
        num_actions, action_key, mask_key: shared by the mask and the argmax.
        reward_key, penalty: see :class:`OverridePenalty`.
        action_mode: see :class:`MaskedArgmax`.
        enabled: ``False`` turns the shield off (unshielded baselines): all-True mask, plain argmax, no
            overrides. Settable after construction (``shield.enabled = False`` switches the mask and the argmax).
        **mask_kwargs: every other :class:`ShieldMask` option (keys, geometry, cache, ``mask_fn``).

    The parts are ``shield[0]``, ``shield[1]``, ``shield[2]`` (also ``shield.mask``, ``.argmax``, ``.penalty_t``);
    ``compute_mask``, ``cache_valid`` and ``total_recomputes`` are the mask's, and any other attribute is read
    from the first part that has it (``shield.k_sigma``, ``shield.penalty``, ``shield.action_mode``).
    """

    def __init__(
        self,
        predictor: Predictor,
        capsule_model: CapsuleModel,
        *,
        num_actions: int = 8,
        action_key: NestedKey = "action",
        reward_key: NestedKey = "reward",
        mask_key: NestedKey = "action_mask",
        penalty: float = -0.1,
        enabled: bool = True,
        action_mode: Literal["preference", "index"] = "preference",
        **mask_kwargs,
    ) -> None:
        mask = ShieldMask(predictor, capsule_model, num_actions=num_actions, mask_key=mask_key,
                          action_key=action_key, enabled=enabled, **mask_kwargs)
        argmax = MaskedArgmax(num_actions, action_key=action_key, mask_key=mask_key, action_mode=action_mode,
                              enabled=enabled)
        super().__init__(mask, argmax, OverridePenalty(penalty, reward_key=reward_key))

    @property
    def mask(self) -> ShieldMask:
        return self.transforms[0]

    @property
    def argmax(self) -> MaskedArgmax:
        return self.transforms[1]

    @property
    def penalty_t(self) -> OverridePenalty:
        return self.transforms[2]

    @property
    def enabled(self) -> bool:
        return self.mask.enabled

    @enabled.setter
    def enabled(self, value: bool) -> None:
        self.mask.enabled = self.argmax.enabled = bool(value)

    @property
    def total_recomputes(self) -> int:
        return self.mask.total_recomputes

    @total_recomputes.setter
    def total_recomputes(self, value: int) -> None:
        self.mask.total_recomputes = int(value)

    def compute_mask(self, td: TensorDictBase) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
        """The mask's look-ahead, ignoring the cache (see :meth:`ShieldMask.compute_mask`)."""
        return self.mask.compute_mask(td)

    def cache_valid(self, prev: TensorDictBase, nxt: TensorDictBase) -> torch.Tensor | None:
        return self.mask.cache_valid(prev, nxt)

    def clone(self) -> ActionShield:
        """A clone of the parts that stays an ``ActionShield`` (``Compose.clone`` returns a plain ``Compose``)."""
        out = super().clone()
        out.__class__ = type(self)
        for k, v in vars(self).items():  # plain attributes of a subclass (e.g. a benchmark's timers)
            if not k.startswith("_") and k not in vars(out) and k != "training":
                out.__dict__[k] = v
        return out

    def __getattr__(self, name: str):
        try:
            return super().__getattr__(name)
        except AttributeError:
            if name.startswith("_") or name == "transforms":
                raise
            for t in self.transforms:
                if hasattr(t, name):
                    return getattr(t, name)
            raise

    def __repr__(self) -> str:
        return f"{type(self).__name__}({self.mask}, {self.argmax}, {self.penalty_t})"


def make_shield(predictor: Predictor, capsule_model: CapsuleModel, **kwargs) -> ActionShield:
    """The composed default shield: ``Compose(ShieldMask, MaskedArgmax, OverridePenalty)`` (see :class:`ActionShield`
    for the keyword arguments)."""
    return ActionShield(predictor, capsule_model, **kwargs)
