"""Map queries behind ProprioState: class argmax, nearest-class distance, fruit-centre fit."""
import math

import torch

from pushavoid_trl.gaussians.geometry import argmax_class, estimate_fruit_center, min_distance_to_classes
from pushavoid_trl.perception.classes import FLEXIBLE, FRUIT, RIGID


def test_argmax_class_equals_torch_argmax_including_ties():
    g = torch.Generator().manual_seed(0)
    sem = torch.randint(0, 3, (500, 4), generator=g).float()  # many ties
    assert torch.equal(argmax_class(sem), sem.argmax(-1))


def test_fruit_centre_is_the_sphere_fit_not_the_biased_surface_mean():
    # the visible cap of a 4 cm sphere seen from -x: the surface mean lies ~2r/3 in front of it
    c = torch.tensor([0.8, 0.1, 1.2])
    th = torch.linspace(0, math.radians(70), 12)
    ph = torch.linspace(0, 2 * math.pi, 24)
    T, P = torch.meshgrid(th, ph, indexing="ij")
    pts = c + 0.04 * torch.stack([-torch.cos(T), torch.sin(T) * torch.cos(P), torch.sin(T) * torch.sin(P)], -1).reshape(-1, 3)
    n = pts.shape[0]
    sem = torch.zeros(n, 4)
    sem[:, FRUIT] = 1
    est, seen = estimate_fruit_center(pts, sem, torch.ones(n), torch.ones(n, dtype=torch.bool))
    assert bool(seen) and float((est - c).norm()) < 1e-3
    assert float((pts.mean(0) - c).norm()) > 0.02
    # too few fruit Gaussians: the documented rule returns the weighted mean
    few = torch.zeros(n, dtype=torch.bool)
    few[:3] = True
    est, seen = estimate_fruit_center(pts, sem, torch.ones(n), few)
    assert torch.allclose(est, pts[:3].mean(0), atol=1e-6)


def test_min_distance_per_class_is_clipped_and_ignores_invalid():
    mean = torch.tensor([[0.1, 0, 0], [0.5, 0, 0], [0.2, 0, 0], [3.0, 0, 0]])
    sem = torch.zeros(4, 4)
    sem[0, RIGID] = sem[1, RIGID] = sem[2, FLEXIBLE] = sem[3, FLEXIBLE] = 1
    valid = torch.tensor([False, True, True, True])
    d = min_distance_to_classes(torch.zeros(3), mean, sem, torch.ones(4), valid, (RIGID, FLEXIBLE, FRUIT), 1.0)
    assert torch.allclose(d, torch.tensor([0.5, 0.2, 1.0]))
