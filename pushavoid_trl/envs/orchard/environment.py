"""A composer ``Environment`` whose control step runs its physics substeps without per-substep Python plumbing.

Why not composer's own ``step``: at 25 substeps per control step, composer spends about as long in Python per
substep as MuJoCo spends stepping (the substep hook dispatch, ``Physics.check_invalid_state`` around every
``mj_step``, and an observation-updater pass over every observable at every substep, although with
``buffer_size=1`` nothing is observed before the last substep). Here each substep is MuJoCo's own
``mj_step2`` + ``mj_step1`` (exactly what dm_control's legacy ``Physics.step`` calls) and the task's
``after_substep`` contact scan; the observation is read once, after ``after_step``. The trajectory is
bit-identical to composer's (``tests/test_fast_substep.py``).

Where every enabled observable is plain (one-entry buffer, no delay, no aggregator, updated every substep, the
singleton buffer dimension stripped), that read calls the observables directly (``_read_plain_observation``):
composer's updater would keep exactly the last substep's value, ``np.array(value)``, and its schedule, deque and
buffer bookkeeping cost about 4% of a base env step (~0.1 ms; ``benchmarks/observation_read.py``, 2-core AMD EPYC).

The shortcut holds only when nothing else needs the substeps: no ``before_substep`` hook anywhere, no entity or
extra ``after_substep`` hook, a non-RK4 integrator, and no observable scheduled before the control step's last
substep. Where any of these fails, the control step is composer's own. Physics errors are the task's to
handle: ``HarvestTask`` suppresses them for the step and restores its last good state on divergence, so
composer's ``PhysicsError`` branch never fires on this task.
"""
from __future__ import annotations

import dm_env
import mujoco
import numpy as np
from absl import logging
from dm_control import composer
from dm_control.rl import control
from dm_control.composer.environment import _callable_is_trivial
from dm_control.composer.observation import updater as composer_updater


class FastSubstepEnvironment(composer.Environment):
    """``composer.Environment`` with a control step whose substeps call MuJoCo directly (see module docstring)."""

    _plain_substeps: bool | None = None  # _substeps_are_plain(), kept from one reset (or added hook) to the next

    def reset(self) -> dm_env.TimeStep:
        # composer rebuilds its entity hooks at reset: check the shortcut's conditions then, not every step (~10 us)
        self._plain_substeps = None
        return super().reset()

    def add_extra_hook(self, hook_name, hook_callable) -> None:
        self._plain_substeps = None
        super().add_extra_hook(hook_name, hook_callable)

    def _substeps_are_plain(self) -> bool:
        hooks = self._hooks
        task = self._task
        no_entity_hooks = not (hooks._before_substep.entity_hooks or hooks._before_substep.extra_hooks
                               or hooks._after_substep.entity_hooks or hooks._after_substep.extra_hooks)
        return (no_entity_hooks and _callable_is_trivial(task.before_substep)
                and self._physics.legacy_step
                and self._physics.model.opt.integrator != mujoco.mjtIntegrator.mjINT_RK4)

    def _observed_only_at_the_end(self) -> bool:
        """Every scheduled observation of this control step falls on its last substep."""
        last = self._observation_updater._step_counter + self._n_sub_steps
        return all(entry[0] >= last for enabled in self._observation_updater._enabled_list
                   for entry in enabled.update_schedule)

    def _observables_are_plain(self) -> bool:
        """Every enabled observable keeps only its latest value, undelayed and unaggregated, read every substep:
        then the control step's observation is the observables' values after ``after_step``."""
        updater = self._observation_updater
        structure = updater._enabled_structure
        if self._plain_observables_of is not structure:  # the enabled set is rebuilt at each reset
            self._plain_observables_of = structure
            self._plain_observables = (
                isinstance(structure, dict) and updater._strip_singleton_buffer_dim
                and all(e.buffer_size == 1 and e.delay == composer_updater.DEFAULT_DELAY
                        and e.update_interval == composer_updater.DEFAULT_UPDATE_INTERVAL
                        and e.observable.aggregator is None for e in structure.values()))
        return self._plain_observables

    _plain_observables_of = None
    _plain_observables = False

    def step(self, action) -> dm_env.TimeStep:
        if self._reset_next_step:
            return super().step(action)
        if self._plain_substeps is None:
            self._plain_substeps = self._substeps_are_plain()
        if not self._plain_substeps:
            return super().step(action)
        self._hooks.before_step(self._physics_proxy, action, self._random_state)
        updater = self._observation_updater
        plain = self._observables_are_plain()
        if not plain:
            updater.prepare_for_next_control_step()
            if not self._observed_only_at_the_end():
                return self._composer_substeps(action)
        model, data = self._physics.model.ptr, self._physics.data.ptr
        after_substep, proxy, rs = self._task.after_substep, self._physics_proxy, self._random_state
        for _ in range(self._n_sub_steps):
            mujoco.mj_step2(model, data)
            mujoco.mj_step1(model, data)
            after_substep(proxy, rs)
        if plain:
            return self._finish_step(direct_read=True)
        # the substeps composer's loop would have counted (each of its updater passes adds one)
        updater._step_counter += self._n_sub_steps - 1
        return self._finish_step()

    def _read_plain_observation(self) -> dict:
        """What composer's updater returns for plain observables (``_observables_are_plain``): each one's value
        now, copied as its one-entry buffer copies it. The updater's buffers are left as the reset filled them;
        only a reset reads them again."""
        structure = self._observation_updater._enabled_structure
        return type(structure)((name, np.array(e.observation_callable())) for name, e in structure.items())

    def _composer_substeps(self, action) -> dm_env.TimeStep:
        """The rest of composer's own control step (before_step already ran), for a mid-step observation."""
        try:
            for i in range(self._n_sub_steps):
                self._substep(action)
                if i < self._n_sub_steps - 1:
                    self._observation_updater.update()
        except control.PhysicsError as e:
            if self._raise_exception_on_physics_error:
                raise
            logging.warning(e)
            return self._finish_step(divergent=True)
        return self._finish_step()

    def _finish_step(self, divergent: bool = False, direct_read: bool = False) -> dm_env.TimeStep:
        """Composer's end of a control step: after_step, the observation, reward, discount and termination.
        ``direct_read``: the observation from ``_read_plain_observation`` instead of composer's updater."""
        self._hooks.after_step(self._physics_proxy, self._random_state)
        if direct_read:
            obs = self._read_plain_observation()  # where composer's updater pass takes it: before the reward
        else:
            self._observation_updater.update()
        if divergent:
            reward, discount, terminating = 0.0, 0.0, True
        else:
            reward = self._task.get_reward(self._physics_proxy)
            discount = self._task.get_discount(self._physics_proxy)
            terminating = (self._task.should_terminate_episode(self._physics_proxy)
                           or self._physics.time() >= self._time_limit)
        if not direct_read:
            obs = self._observation_updater.get_observation()
        if not terminating:
            return dm_env.TimeStep(dm_env.StepType.MID, reward, discount, obs)
        self._reset_next_step = True
        return dm_env.TimeStep(dm_env.StepType.LAST, reward, discount, obs)
