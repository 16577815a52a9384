"""The input-check helpers, and trusted(): value checks off inside it, on again after it (also on error)."""

from __future__ import annotations

import pytest
import torch

from deepim_warp.checks import (
    ShapeError,
    check_finite,
    check_intrinsics,
    check_number,
    check_rotation,
    checking_values,
    trusted,
)
from deepim_warp.geometry import delta_to_pose


def test_value_checks_raise_outside_trusted():
    assert checking_values()
    with pytest.raises(ValueError, match="x: expected finite values, got 1 non-finite"):
        check_finite(torch.tensor([0.0, float("nan")]), "x")
    with pytest.raises(ValueError, match="K: expected positive focal lengths"):
        check_intrinsics(torch.tensor([[-1.0, 0, 0], [0, 1, 0], [0, 0, 1]]), "K")
    with pytest.raises(ValueError, match="R: expected rotation matrices"):
        check_rotation(2 * torch.eye(3), "R")


def test_trusted_skips_value_checks_but_not_shapes_and_restores():
    nan = torch.tensor([0.0, float("nan")])
    with trusted():
        assert not checking_values()
        check_finite(nan, "x")
        check_rotation(2 * torch.eye(3), "R")
        check_intrinsics(torch.tensor([[-1.0, 0, 0], [0, 1, 0], [0, 0, 1]]), "K")
        with pytest.raises(ShapeError, match="K"):
            check_intrinsics(torch.eye(4), "K")  # shapes are still checked
        # delta_to_pose on a pose with t_z < 0 is not rejected inside trusted() ...
        T = torch.eye(4)
        T[2, 3] = -1.0
        delta_to_pose(T, torch.tensor([1.0, 0, 0, 0]), torch.zeros(3))
    # ... and is again outside it.
    with pytest.raises(ValueError, match="T_src"):
        delta_to_pose(T, torch.tensor([1.0, 0, 0, 0]), torch.zeros(3))
    with pytest.raises(RuntimeError), trusted():
        raise RuntimeError("boom")
    assert checking_values()
    with pytest.raises(ValueError, match="x"):
        check_finite(nan, "x")


def test_check_number():
    check_number(0.5, "lr")
    check_number(0, "beta", strict=False)
    for bad in (0, -1.0, float("nan"), float("inf"), True, "1", None):
        with pytest.raises(ValueError, match=r"lr: expected a finite number > 0, got"):
            check_number(bad, "lr")
    with pytest.raises(ValueError, match=r"beta: expected a finite number >= 0, got -0.1"):
        check_number(-0.1, "beta", strict=False)


@pytest.mark.parametrize("dtype", [torch.float16, torch.bfloat16, torch.float32, torch.float64])
def test_finite_is_isfinite(dtype):
    from deepim_warp.checks import finite

    info = torch.finfo(dtype)
    x = torch.tensor([0.0, -0.0, 1.0, -2.5, info.max, -info.max, info.tiny, info.tiny / 4, float("nan"),
                      float("inf"), float("-inf")], dtype=dtype)
    x = torch.cat([x, torch.randn(1000, generator=torch.Generator().manual_seed(0)).to(dtype) * 1e3])
    assert torch.equal(finite(x), torch.isfinite(x))
