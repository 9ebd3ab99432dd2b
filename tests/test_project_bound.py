"""scripts/project_bound.py: the least-squares projection onto the paper's 1/8-grid fields."""

from __future__ import annotations

import pytest
import torch

from tests._scripts import load_script

pb = load_script("project_bound")


def test_a_field_of_the_grid_projects_to_itself() -> None:
    z = torch.randn(1, 1, 8, 8, generator=torch.Generator().manual_seed(0))
    field = pb.upsample_grid(z, (64, 64))
    torch.testing.assert_close(pb.project_to_grid(field), field, rtol=0, atol=1e-4)


def test_the_residual_is_orthogonal_to_every_grid_field() -> None:
    # the normal equations of least squares, checked against fields the solver never saw
    gen = torch.Generator().manual_seed(1)
    d = torch.randn(1, 1, 64, 64, generator=gen)
    residual = d - pb.project_to_grid(d, iterations=200)
    scale = float(d.pow(2).sum())
    for _ in range(5):
        other = pb.upsample_grid(torch.randn(1, 1, 8, 8, generator=gen), (64, 64))
        assert abs(float((residual * other).sum())) < 1e-4 * scale
    assert float(residual.pow(2).sum()) > 0.1 * scale  # white noise is far from the grid


def test_frame_sides_must_be_multiples_of_8() -> None:
    with pytest.raises(ValueError, match="multiples of 8"):
        pb.project_to_grid(torch.zeros(1, 1, 60, 64))
