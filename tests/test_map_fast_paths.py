"""The map update's hand-written fast paths give exactly what the library calls they replace give."""
from __future__ import annotations

import pytest
import torch

from pushavoid_trl.gaussians.geometry import vecmat3
from pushavoid_trl.gaussians.map import _sorted_position

ZS = 12.0  # the key stride of update_map: cell * ZS + depth, 0 <= depth < ZS


def _keys(cells_per_key: torch.Tensor, g: torch.Generator) -> tuple[torch.Tensor, torch.Tensor]:
    z = torch.rand(cells_per_key.numel(), generator=g, dtype=torch.float64) * (ZS - 1)
    key = cells_per_key.to(torch.float64) * ZS + z
    skey, order = torch.sort(key)
    return skey, cells_per_key[order]


@pytest.mark.parametrize("most", [3, 40])  # a handful per cell (the gathers), and many (the binary-search fallback)
def test_sorted_position_equals_searchsorted(most):
    g = torch.Generator().manual_seed(most)
    n_cells = 500
    per_cell = torch.randint(0, most + 1, (n_cells,), generator=g)
    per_cell[0] = most
    s_cell_unsorted = torch.repeat_interleave(torch.arange(n_cells), per_cell)
    skey, s_cell = _keys(s_cell_unsorted, g)
    count = torch.bincount(s_cell, minlength=n_cells)
    q_cell = torch.randint(0, n_cells, (4000,), generator=g)
    q = q_cell.to(torch.float64) * ZS + torch.rand(4000, generator=g, dtype=torch.float64) * (ZS - 1)
    q[:50] = skey[torch.randint(0, skey.numel(), (50,), generator=g)]  # ties with existing keys
    q_cell[:50] = torch.div(q[:50], ZS, rounding_mode="floor").long()
    assert torch.equal(_sorted_position(skey, count, q, q_cell), torch.searchsorted(skey, q))


@pytest.mark.parametrize("dtype", [torch.float32, torch.float64])  # the render runs float32, the map float64
def test_vecmat3_has_the_bits_of_the_strided_sum(dtype):
    g = torch.Generator().manual_seed(0)
    M = torch.randn(5000, 3, 3, generator=g, dtype=dtype)
    x = torch.randn(5000, 3, generator=g, dtype=dtype) * 3
    assert torch.equal(vecmat3(x, M), (x[:, :, None] * M).sum(1))
