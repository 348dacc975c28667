"""DDPGfD-style batches: a kept share of demo transitions in every online batch."""
from __future__ import annotations

import pytest
import torch
from tensordict import TensorDict
from torchrl.data import LazyTensorStorage, TensorDictReplayBuffer

from pushavoid_trl.algorithms import ConfigError
from pushavoid_trl.algorithms.ae_td3 import mixed_batch


def _buffer(n: int, tag: float, extra: str) -> TensorDictReplayBuffer:
    td = TensorDict({
        "observation": torch.full((n, 4), tag), "action": torch.zeros(n, 8), extra: torch.zeros(n),
        "next": {"observation": torch.full((n, 4), tag), "reward": torch.zeros(n, 1),
                 "done": torch.zeros(n, 1, dtype=torch.bool), "terminated": torch.zeros(n, 1, dtype=torch.bool)},
    }, [n])
    rb = TensorDictReplayBuffer(storage=LazyTensorStorage(n), generator=torch.Generator().manual_seed(0))
    rb.extend(td)
    return rb


@pytest.mark.parametrize("share,expected", [(0.25, 16), (0.5, 32), (0.0, 0)])
def test_every_batch_keeps_the_configured_demo_share(share: float, expected: int):
    online, demos = _buffer(100, 0.0, "step_count"), _buffer(50, 1.0, "episode")
    for _ in range(5):
        batch = mixed_batch(online, demos, 64, share)
        assert batch.shape == (64,)
        assert int((batch["observation"][:, 0] == 1.0).sum()) == expected
        assert "observation" in batch.keys() and ("next", "reward") in batch.keys(True)


def test_no_demo_buffer_samples_the_online_buffer_only():
    batch = mixed_batch(_buffer(100, 0.0, "step_count"), None, 32, 0.25)
    assert batch.shape == (32,) and bool((batch["observation"] == 0).all())


@pytest.mark.parametrize("share", [-0.1, 1.0, 1.5])
def test_a_demo_share_outside_0_1_is_named(share: float):
    with pytest.raises(ConfigError, match="algo.demo_share"):
        mixed_batch(_buffer(10, 0.0, "a"), _buffer(10, 1.0, "b"), 8, share)


def test_a_demo_buffer_without_td_keys_is_named():
    demos = _buffer(10, 1.0, "b")
    bare = TensorDictReplayBuffer(storage=LazyTensorStorage(10))
    bare.extend(demos.sample(10).exclude("next"))
    with pytest.raises(KeyError, match="demo batch lacks"):
        mixed_batch(_buffer(10, 0.0, "a"), bare, 8, 0.5)


FOUR_EPISODES = [(0, 10, 0, 0), (1, 10, 3, 0), (2, 10, 0, 1), (3, 10, 0, 0)]  # (seed, steps, severe, rigid)


def _demo_folder(path, severe_column: bool = True, episodes=FOUR_EPISODES, extra: dict | None = None,
                 dropped: tuple[str, ...] = ()):
    """A collect_expert.py out_dir of 10-transition harvests, one row of ``episodes`` each (by default four: 1 has
    a severe entrapment, 2 a rigid contact); ``extra`` adds stored keys (one row per transition), ``dropped``
    leaves stored keys out."""
    import csv

    from torchrl.data import LazyMemmapStorage

    n = 10 * len(episodes)
    td = TensorDict({"observation": torch.randn(n, 425), "action": torch.rand(n, 8) * 2 - 1,
                     "action_mask": torch.ones(n, 8, dtype=torch.bool), "episode": torch.arange(n) // 10,
                     "seed": torch.tensor([e[0] for e in episodes]).repeat_interleave(10), **(extra or {})}, [n])
    td = td.exclude(*dropped)
    rb = TensorDictReplayBuffer(storage=LazyMemmapStorage(n, scratch_dir=path / "buffer" / "storage"))
    rb.extend(td)
    rb.dumps(path / "buffer")
    fields = ["episode", "seed", "scenario", "harvested", "steps", "entrapment_steps"]
    fields += ["severe_entrapment_steps"] * severe_column + ["rigid_contact_steps"]
    with (path / "episodes.csv").open("w", newline="") as f:
        w = csv.DictWriter(f, fieldnames=fields, extrasaction="ignore")
        w.writeheader()
        for e, (seed, steps, severe, rigid) in enumerate(episodes):
            w.writerow({"episode": e, "seed": seed, "scenario": "single_flexible", "harvested": True,
                        "steps": steps, "entrapment_steps": severe, "severe_entrapment_steps": severe,
                        "rigid_contact_steps": rigid})
        # a rollout that did not harvest is logged but not stored (only_successful): never kept
        w.writerow({"episode": len(episodes), "seed": 0, "scenario": "single_flexible", "harvested": False,
                    "steps": 1, "entrapment_steps": 0, "severe_entrapment_steps": 0, "rigid_contact_steps": 0})
    return path


def test_clean_demos_only_drops_the_episodes_with_a_harmful_collision(tmp_path):
    from pushavoid_trl.algorithms.ae_td3 import load_expert_buffer
    from tests.toy_env import compose, toy_overrides

    demos = _demo_folder(tmp_path / "demos")
    every = load_expert_buffer(compose(toy_overrides("bc", tmp_path / "run", demos)))
    clean = load_expert_buffer(compose(toy_overrides("bc", tmp_path / "run", demos)
                                       + ["algo.bc.clean_demos_only=true"]))
    assert every[: len(every)]["episode"].unique().tolist() == [0, 1, 2, 3]
    assert clean[: len(clean)]["episode"].unique().tolist() == [0, 3] and len(clean) == 20
    old = _demo_folder(tmp_path / "old", severe_column=False)
    with pytest.raises(ConfigError, match="severe_entrapment_steps"):
        load_expert_buffer(compose(toy_overrides("bc", tmp_path / "run", old) + ["algo.bc.clean_demos_only=true"]))
    unindexed = _demo_folder(tmp_path / "unindexed", dropped=("episode",))
    clean = ["algo.bc.clean_demos_only=true"]
    for option in (clean, clean + ["algo.bc.shortest_per_scene=1"]):
        with pytest.raises(ConfigError, match=rf"{option[-1].split('=')[0]}: .*unindexed.* stores no 'episode' index"):
            load_expert_buffer(compose(toy_overrides("bc", tmp_path / "run", unindexed) + option))


def test_clean_dagger_paths_drops_each_rounds_episodes_with_a_harmful_collision(tmp_path):
    from pushavoid_trl.algorithms.ae_td3 import load_bc_buffer, load_expert_buffer
    from tests.toy_env import compose, toy_overrides

    demos, round1 = _demo_folder(tmp_path / "demos"), _demo_folder(tmp_path / "round1")
    over = toy_overrides("bc", tmp_path / "run", demos) + [f"algo.bc.dagger_paths=[{round1}]",
                                                           "algo.previous_primitive=false"]
    for extra, rows in (([], 40 + 40), (["algo.bc.clean_dagger_paths=true"], 40 + 20)):
        cfg = compose(over + extra)
        assert len(load_bc_buffer(cfg, load_expert_buffer(cfg))) == rows  # the round's episodes 1 and 2 are harmful
    old = _demo_folder(tmp_path / "old", severe_column=False)
    cfg = compose(toy_overrides("bc", tmp_path / "run", demos) + [f"algo.bc.dagger_paths=[{old}]",
                  "algo.previous_primitive=false", "algo.bc.clean_dagger_paths=true"])
    with pytest.raises(ConfigError, match=r"algo.bc.clean_dagger_paths \(dagger_paths\[0\]\).*severe_entrapment_steps"):
        load_bc_buffer(cfg, load_expert_buffer(cfg))


def test_shortest_per_scene_keeps_each_scenes_k_quickest_clean_harvests(tmp_path):
    from pushavoid_trl.algorithms.ae_td3 import load_expert_buffer
    from tests.toy_env import compose, toy_overrides

    # scene 7: a harmful 250 beats the clean 300, 280 and 320; scene 8: clean 200 and 260 (tie to the earlier); 9: none
    episodes = [(7, 300, 0, 0), (7, 250, 2, 0), (7, 280, 0, 0), (7, 320, 0, 0), (8, 260, 0, 0), (8, 200, 0, 0),
                (8, 260, 0, 0), (9, 150, 0, 4)]
    demos = _demo_folder(tmp_path / "demos", episodes=episodes)
    clean = ["algo.bc.clean_demos_only=true"]

    def kept(k: int) -> list[int]:
        rb = load_expert_buffer(compose(toy_overrides("bc", tmp_path / "run", demos) + clean
                                        + [f"algo.bc.shortest_per_scene={k}"]))
        return rb[: len(rb)]["episode"].unique().tolist()

    assert kept(0) == [0, 2, 3, 4, 5, 6]
    assert kept(1) == [2, 5]
    assert kept(2) == [0, 2, 4, 5]
    assert kept(5) == kept(0)
    for bad in (["algo.bc.shortest_per_scene=1"], clean + ["algo.bc.shortest_per_scene=-1"]):
        with pytest.raises(ConfigError, match="algo.bc.shortest_per_scene"):
            load_expert_buffer(compose(toy_overrides("bc", tmp_path / "run", demos) + bad))


def test_contested_scenes_only_keeps_the_clean_harvests_of_scenes_where_another_rollout_failed_or_collided(tmp_path):
    from pushavoid_trl.algorithms.ae_td3 import load_expert_buffer
    from tests.toy_env import compose, toy_overrides

    # scene 7: clean, harmful, clean (kept: 0, 2); scene 8: both clean (nothing to learn: dropped); scene 9: only a
    # rigid contact; scene 0: a clean harvest (6) and the folder's logged failure of the same scene (kept)
    episodes = [(7, 300, 0, 0), (7, 250, 2, 0), (7, 280, 0, 0), (8, 260, 0, 0), (8, 200, 0, 0), (9, 150, 0, 4),
                (0, 220, 0, 0)]
    demos = _demo_folder(tmp_path / "demos", episodes=episodes)
    clean = ["algo.bc.clean_demos_only=true"]
    rb = load_expert_buffer(compose(toy_overrides("bc", tmp_path / "run", demos) + clean
                                    + ["algo.bc.contested_scenes_only=true"]))
    assert rb[: len(rb)]["episode"].unique().tolist() == [0, 2, 6] and len(rb) == 30
    for bad in (["algo.bc.contested_scenes_only=true"],
                clean + ["algo.bc.contested_scenes_only=true", "algo.bc.shortest_per_scene=1"]):
        with pytest.raises(ConfigError, match="algo.bc.contested_scenes_only"):
            load_expert_buffer(compose(toy_overrides("bc", tmp_path / "run", demos) + bad))


def test_loop_erasure_keeps_the_step_that_finally_leaves_each_revisited_state():
    from pushavoid_trl.algorithms.ae_td3 import loop_erased_steps

    a, b, c, d, e = [(i,) for i in range(5)]
    assert loop_erased_steps([a, b, a, c, d, c, e]) == [2, 5, 6]  # a..a and c..c are loops: their last exits stay
    assert loop_erased_steps([a, b, c]) == [0, 1, 2]
    assert loop_erased_steps([a, a, a]) == [2]  # a held state (a close while the fingers travel) keeps its last step
    assert loop_erased_steps([]) == []


def _lattice_walks(heights: list[list[int]]) -> torch.Tensor:
    """425-d observations whose proprio tail puts the TCP at z = h primitive steps, open, in the approach phase."""
    from pushavoid_trl.kinematics import STEP
    from pushavoid_trl.transforms.perception import PROPRIO_DIM, PROPRIO_SLOTS

    rows = [h for walk in heights for h in walk]
    obs = torch.zeros(len(rows), 425)
    proprio = obs[:, -PROPRIO_DIM:]
    proprio[:, PROPRIO_SLOTS["ee_pos"].start + 2] = torch.tensor(rows, dtype=torch.float32) * STEP
    proprio[:, PROPRIO_SLOTS["phase"].start + 1] = 1.0  # Approach
    return obs


def test_loop_erase_drops_each_demo_episodes_dithering_steps_and_a_bad_value_is_named(tmp_path):
    from pushavoid_trl.algorithms.ae_td3 import load_expert_buffer
    from tests.toy_env import compose, toy_overrides

    dither = [0, 1, 0, 1, 0, 1, 2, 3, 4, 5]  # a +z/-z two-cycle, then straight up: steps 4.. are the way out
    straight = list(range(10))
    obs = _lattice_walks([dither, straight, straight, straight])
    demos = _demo_folder(tmp_path / "demos", extra={"observation": obs})
    over = toy_overrides("bc", tmp_path / "run", demos)
    every = load_expert_buffer(compose(over))
    erased = load_expert_buffer(compose(over + ["algo.bc.loop_erase=true"]))
    assert len(every) == 40 and len(erased) == 36
    rows = erased[: len(erased)]
    first = rows[rows["episode"] == 0]
    # the kept rows are the stored ones, whole: step 4 (z = 0, last left) onward
    assert torch.equal(first["observation"], obs[4:10])
    assert torch.equal(first["action"], every[:10]["action"][4:10])
    with pytest.raises(ConfigError, match="algo.bc.loop_erase must be true or false"):
        load_expert_buffer(compose(over + ["algo.bc.loop_erase=3"]))
    with pytest.raises(ConfigError, match="algo.bc.loop_erase_gripper_step must be a number >= 0"):
        load_expert_buffer(compose(over + ["algo.bc.loop_erase=true", "algo.bc.loop_erase_gripper_step=-1"]))
    with pytest.raises(ConfigError, match="algo.bc.loop_erase_gripper_step must be a number >= 0, got nan"):
        load_expert_buffer(compose(over + ["algo.bc.loop_erase=true", "algo.bc.loop_erase_gripper_step=nan"]))
    apart = _demo_folder(tmp_path / "apart", extra={"observation": obs,
                                                    "episode": torch.tensor([0, 1] * 5 + [1] * 30)})
    with pytest.raises(ConfigError, match=r"algo.bc.loop_erase: .*apart.* stores an episode's rows apart"):
        load_expert_buffer(compose(toy_overrides("bc", tmp_path / "run", apart) + ["algo.bc.loop_erase=true"]))


def test_loop_erase_with_a_gripper_step_keeps_a_close_held_while_the_fingers_travel(tmp_path):
    from pushavoid_trl.algorithms.ae_td3 import erase_loops
    from pushavoid_trl.transforms.perception import PROPRIO_DIM, PROPRIO_SLOTS

    obs = _lattice_walks([[3, 3, 3, 3, 4]])  # the TCP holds its cell while the fingers close, then lifts
    grip = torch.tensor([0.0, 0.03, 0.06, 0.09, 1.0])  # closure below OPEN_CLOSURE: 'open' to the lattice state
    obs[:, -PROPRIO_DIM + PROPRIO_SLOTS["gripper"].start] = grip
    data = TensorDict({"observation": obs, "episode": torch.zeros(5, dtype=torch.long)}, [5])
    assert torch.equal(erase_loops(data, tmp_path)["observation"], obs[3:])  # the held close collapses to one step
    assert torch.equal(erase_loops(data, tmp_path, gripper_step=0.01)["observation"], obs)  # finger travel: no loop
