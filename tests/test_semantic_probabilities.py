"""SimSegmenter and the SemanticProbabilities transform: exact one-hot without noise, seeded noise."""
import pytest
import torch
from tensordict import TensorDict

from pushavoid_trl.perception.camera import BETA, ETA
from pushavoid_trl.perception.classes import FLEXIBLE, FRUIT, RIGID
from pushavoid_trl.perception.segmenter import SegmenterNoise, SimSegmenter
from pushavoid_trl.transforms import SemanticProbabilities

CLASSES = torch.tensor([0, FRUIT, FLEXIBLE, RIGID])  # geom 0 wall, 1 fruit, 2 flex, 3 rigid


def ids_image():
    ids = torch.full((12, 16), -1, dtype=torch.int32)
    ids[:, :4] = 0
    ids[2:6, 5:9] = 1
    ids[:, 10:12] = 2
    ids[:, 13:] = 3
    return ids


def test_noise_off_gives_exact_one_hot_of_the_geom_class():
    seg = SimSegmenter(CLASSES, SegmenterNoise.off())
    ids = ids_image()
    p = seg(torch.ones(12, 16), None, ids)
    expect = torch.nn.functional.one_hot(seg.classes(ids), 4).float()
    assert torch.equal(p, expect)
    assert torch.equal(seg.classes(torch.tensor([-1, 0, 1, 2, 3, 99])), torch.tensor([0, 0, FRUIT, FLEXIBLE, RIGID, 0]))


def test_noisy_probabilities_are_distributions_and_reproducible_per_seed():
    noise = SegmenterNoise(confusion=0.3, flip_prob=0.1, boundary_blur=1.0, fruit_drop_prob=0.0)
    ids = ids_image()
    a = SimSegmenter(CLASSES, noise, seed=3)(torch.ones(12, 16), None, ids)
    b = SimSegmenter(CLASSES, noise, seed=3)(torch.ones(12, 16), None, ids)
    c = SimSegmenter(CLASSES, noise, seed=4)(torch.ones(12, 16), None, ids)
    assert torch.equal(a, b) and not torch.equal(a, c)
    assert (a >= 0).all() and (a <= 1).all() and torch.allclose(a.sum(-1), torch.ones(12, 16))
    # confusion really moves flexible mass to rigid (and blur softens boundaries)
    flex = ids == 2
    assert (a[flex][:, RIGID] > 0).any() and (a[flex].argmax(-1) == FLEXIBLE).float().mean() > 0.7


def test_dropped_fruit_detection_reports_background():
    seg = SimSegmenter(CLASSES, SegmenterNoise(fruit_drop_prob=1.0, confusion=0, flip_prob=0, boundary_blur=0))
    p = seg(torch.ones(12, 16), None, ids_image())
    assert p[..., FRUIT].max() == 0


def test_depth_noise_follows_eq1_scaled():
    seg = SimSegmenter(CLASSES, SegmenterNoise(depth_noise_scale=0.5), seed=1)
    d = torch.full((200, 200), 1.5)
    d[0, 0] = 0.0  # no return stays no return
    noisy = seg.corrupt_depth(d)
    assert noisy[0, 0] == 0
    std = float((noisy - d)[1:].std())
    assert abs(std - 0.5 * (ETA * 1.5**2 + BETA)) / (0.5 * (ETA * 1.5**2 + BETA)) < 0.05


def test_transform_accepts_mujoco_objid_objtype_images_and_writes_sem_probs():
    t = SemanticProbabilities(SimSegmenter(CLASSES, SegmenterNoise.off()))
    ids = ids_image()
    seg2 = torch.stack([ids, torch.where(ids >= 0, 5, -1)], dim=-1)  # [objid, objtype=geom]
    td = TensorDict({"camera": {"depth": torch.ones(12, 16), "segmentation": seg2}}, batch_size=[])
    t(td)
    assert td["camera", "sem_probs"].shape == (12, 16, 4)
    with pytest.raises(ValueError, match="camera/segmentation"):
        t(TensorDict({"camera": {"depth": torch.ones(12, 16), "segmentation": ids[:5]}}, batch_size=[]))
