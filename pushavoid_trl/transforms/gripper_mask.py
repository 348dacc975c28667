"""Mask the gripper command that cannot change anything: 'open' when the gripper is open, 'close' when closed.

A deterministic policy over discrete primitives that picks a no-op stays in the same state and so picks it
again: a fixed point it never leaves. Measured on session 3's BC actor (``assets/checkpoints/bc.pt`` at git
7aeaf16, held-out ``random`` seeds 1000005 and 1000006): after the sweep it chose 'open' for the last 530-535 of its 600 steps,
the fingers at rest at closure 0.084 and 0.231 (held by branches), where 'open' moves nothing; with that
masked, seed 1000006 then closed on a branch for 412 steps. The expert never commands these: over the 600
demos (163,201 steps) 'open' only at closure > 0.1, 'close' only below 0.85, and a command whose fingers do not
move at most 11 times in a row (its grip-stall and re-grasp rules), so with ``patience=12`` masking removes
nothing it does. A held 'open' gets less: since session 13 the expert waits one step on fingers a branch holds
(replayed over its 320 lookahead lab demos, this mask's own count for 'open' reaches 2 at most in 311 of the 312
episodes, 3 in one, where a move came between held 'open's; ``benchmarks/gripper_noop_mask.py --demos``),
while the committed BC actor repeated it 14-20 times with a branch in the opening cage, a branch in the cage for
1 s (severe) in 10 of its 21 harmful validation harvests. ``open_patience=2`` masks it after the expert's two:
16 of 76 harvests harmful instead of 21 of 75 (docs/shield.md). This is invalid-action masking (Huang & Ontanon
2022), beside the shield's safety mask: one more transform that ANDs into ``action_mask`` and leaves the rest of
the shield alone. It never masks the last feasible primitive: with
everything else masked, the no-op (which is at least harmless) stays.
"""
from __future__ import annotations

import torch
from tensordict import TensorDictBase
from tensordict.utils import NestedKey
from torchrl.data import Composite, Unbounded
from torchrl.envs.transforms import Transform

from pushavoid_trl.conventions.gripper import OPEN_CLOSURE
from pushavoid_trl.kinematics import CLOSE, OPEN

__all__ = ["GripperNoOpMask"]


class GripperNoOpMask(Transform):
    """Mask gripper commands that cannot change anything, in ``action_mask``.

    * 'open' at closure <= ``open_below`` and 'close' at closure >= ``closed_above``: already there.
    * a command executed ``patience`` times with the closure still within ``stall_tol`` of where it stood when
      the run began (fingers held by a branch, or closed on one): masked until the closure moves. The count and
      that reference closure live in the tensordict (``stall_key``, under ``shield/``, which replay buffers
      never store), so the transform itself holds no state and partial resets clear only their own envs.

    It never masks the last feasible primitive. Put it after the transform that writes ``action_mask`` (the
    shield's ``ShieldMask``) and before what reads it at the next step (``MaskedArgmax``, torchrl's
    ``ActionMask``): both read the mask the env returned.

    Args:
        open_below: defaults to the expert's own 'open', ``conventions.gripper.OPEN_CLOSURE`` (0.1).
        closed_above: defaults to 0.95 (closed on nothing).
        patience: stalled executions of one command before it is masked. Defaults to 12.
        stall_tol: closure change that counts as moving. Defaults to 0.01.
        open_patience: the same count for 'open' alone (None: ``patience``). Defaults to 2, the count a held 'open'
            reaches in all but one of the expert's demos (see the module docstring).
        gripper_key: the closure ``(..., 1)``; mask_key: ``(..., 8)`` bool; index_key: the primitive executed
            this step (``MaskedArgmax``'s); stall_key: ``(..., 3)`` float, [open count, close count, reference].
    """

    def __init__(
        self,
        open_below: float = OPEN_CLOSURE,
        closed_above: float = 0.95,
        patience: int = 12,
        stall_tol: float = 0.01,
        open_patience: int | None = 2,
        *,
        gripper_key: NestedKey = ("gripper", "state"),
        mask_key: NestedKey = "action_mask",
        index_key: NestedKey = ("shield", "action_index"),
        stall_key: NestedKey = ("shield", "gripper_stall"),
    ) -> None:
        if not 0.0 <= open_below < closed_above <= 1.0:
            raise ValueError(f"GripperNoOpMask: need 0 <= open_below < closed_above <= 1, got open_below="
                             f"{open_below}, closed_above={closed_above}")
        if isinstance(patience, bool) or not isinstance(patience, int) or patience < 1:
            raise ValueError(f"GripperNoOpMask: patience must be a positive int, got {patience!r}")
        if open_patience is not None and (isinstance(open_patience, bool) or not isinstance(open_patience, int)
                                          or open_patience < 1):
            raise ValueError(f"GripperNoOpMask: open_patience must be a positive int or None, got {open_patience!r}")
        if not stall_tol >= 0.0:
            raise ValueError(f"GripperNoOpMask: stall_tol must be >= 0, got {stall_tol}")
        super().__init__(in_keys=[gripper_key, mask_key, index_key], out_keys=[mask_key, stall_key])
        self.open_below, self.closed_above = float(open_below), float(closed_above)
        self.patience, self.stall_tol = patience, float(stall_tol)
        self.open_patience = patience if open_patience is None else open_patience
        self.gripper_key, self.mask_key, self.index_key, self.stall_key = gripper_key, mask_key, index_key, stall_key

    def _closure(self, td: TensorDictBase, mask: torch.Tensor) -> torch.Tensor:
        closure = td.get(self.gripper_key, None)
        if closure is None:
            raise KeyError(f"GripperNoOpMask: {self.gripper_key!r} missing")
        if closure.shape[:-1] != mask.shape[:-1] or closure.shape[-1] != 1:
            raise ValueError(f"GripperNoOpMask: {self.gripper_key!r} has shape {tuple(closure.shape)}, expected "
                             f"{(*mask.shape[:-1], 1)} beside {self.mask_key!r} {tuple(mask.shape)}")
        if not torch.isfinite(closure).all():
            raise ValueError(f"GripperNoOpMask: non-finite {self.gripper_key!r} (a diverged physics step?)")
        return closure.float()

    @staticmethod
    def _fresh(closure: torch.Tensor) -> torch.Tensor:
        """Nothing stalled yet; the closure is measured from here."""
        return torch.cat([torch.zeros_like(closure), torch.zeros_like(closure), closure], -1)

    def _write_mask(self, td: TensorDictBase, stall: torch.Tensor | None, executed: torch.Tensor | None):
        mask = td.get(self.mask_key, None)
        if mask is None:
            raise KeyError(f"GripperNoOpMask: {self.mask_key!r} missing (put it after the shield's ShieldMask)")
        closure = self._closure(td, mask)
        if stall is None:  # a fresh episode (or stored data)
            stall = self._fresh(closure)
        else:
            counts, ref = stall[..., :2], stall[..., 2:]
            moved = (closure - ref).abs() >= self.stall_tol
            if executed is not None:
                cmd = torch.stack([executed == OPEN, executed == CLOSE], -1).reshape(counts.shape).to(counts.dtype)
                counts = counts + cmd
            counts = torch.where(moved, torch.zeros_like(counts), counts)
            stall = torch.cat([counts, torch.where(moved, closure, ref)], -1)
        noop = torch.zeros_like(mask)
        noop[..., OPEN] = (closure[..., 0] <= self.open_below) | (stall[..., 0] >= self.open_patience)
        noop[..., CLOSE] = (closure[..., 0] >= self.closed_above) | (stall[..., 1] >= self.patience)
        reduced = mask & ~noop
        keep = reduced.any(-1, keepdim=True)  # never leave nothing feasible: the fallback stays the shield's
        td.set(self.mask_key, torch.where(keep, reduced, mask))
        td.set(self.stall_key, stall)
        return td

    def _call(self, next_tensordict: TensorDictBase) -> TensorDictBase:
        """Stateless forward (stored data): no stall known, the closure thresholds only."""
        return self._write_mask(next_tensordict, None, None)

    def _step(self, tensordict: TensorDictBase, next_tensordict: TensorDictBase) -> TensorDictBase:
        stall = tensordict.get(self.stall_key, None)
        executed = next_tensordict.get(self.index_key, None)
        return self._write_mask(next_tensordict, stall, executed)

    def _reset(self, tensordict: TensorDictBase, tensordict_reset: TensorDictBase) -> TensorDictBase:
        done = None if tensordict is None else tensordict.get("_reset", None)
        prev = None if tensordict is None else tensordict.get(self.stall_key, None)
        closure = tensordict_reset.get(self.gripper_key, None)
        if done is None or prev is None or closure is None:  # (a missing key: _write_mask names it)
            return self._write_mask(tensordict_reset, None, None)
        # a partial reset: the reset envs start afresh, the envs that go on keep their counts
        fresh = self._fresh(closure.float())
        keep = ~done.reshape(*tensordict_reset.batch_size, -1).any(-1, keepdim=True)
        return self._write_mask(tensordict_reset, torch.where(keep, prev.reshape(fresh.shape), fresh), None)

    def transform_observation_spec(self, observation_spec: Composite) -> Composite:
        for key in (self.mask_key, self.gripper_key):
            if key not in observation_spec.keys(True):
                raise KeyError(f"GripperNoOpMask: {key!r} is not in the env's observation spec")
        observation_spec[self.stall_key] = Unbounded(shape=(*observation_spec.shape, 3), dtype=torch.float32,
                                                     device=observation_spec.device)
        return observation_spec

    def __repr__(self) -> str:
        return (f"{type(self).__name__}(open_below={self.open_below}, closed_above={self.closed_above}, "
                f"patience={self.patience}, open_patience={self.open_patience}, stall_tol={self.stall_tol})")
