"""The input-check helpers, and trusted(): value checks off inside it, on again after it (also on error)."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from deepim_warp.checks import (
    BoolTypeError,
    IntTypeError,
    ShapeError,
    check_bool,
    check_finite,
    check_has_data,
    check_int,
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


def test_check_int_accepts_python_and_numpy_ints_and_returns_an_int():
    for v in (3, np.int64(3), np.int32(3), np.uint8(3)):
        out = check_int(v, "n", 1)
        assert out == 3 and type(out) is int
    assert check_int(0, "seed") == 0  # lower defaults to 0
    assert check_int(95, "quality", 1, 95) == 95 and check_int(1, "quality", 1, 95) == 1


@pytest.mark.parametrize("bad", [True, False, np.bool_(True), 3.0, np.float64(3.0), "3", None, torch.tensor(3)])
def test_check_int_rejects_non_ints_as_type_and_value_error(bad):
    with pytest.raises(IntTypeError, match=r"^n_points: expected an int >= 1, got ") as info:
        check_int(bad, "n_points", 1)
    # both, so that callers (and tests) expecting either keep working
    assert isinstance(info.value, TypeError) and isinstance(info.value, ValueError)


def test_check_int_range_errors_name_the_argument_and_the_range():
    with pytest.raises(ValueError, match=r"^n_points: expected an int >= 1, got 0$") as info:
        check_int(0, "n_points", 1)
    assert not isinstance(info.value, TypeError)
    with pytest.raises(ValueError, match=r"^seed: expected an int >= 0, got -1$"):
        check_int(-1, "seed")
    with pytest.raises(ValueError, match=r"^seed: expected an int >= 0, got -1$"):
        check_int(np.int64(-1), "seed")  # the value, not np.int64(-1)
    with pytest.raises(ValueError, match=r"^jpeg_quality: expected an int in \[1, 95\], got 96$"):
        check_int(96, "jpeg_quality", 1, 95)
    with pytest.raises(ValueError, match=r"^jpeg_quality: expected an int in \[1, 95\], got 0$"):
        check_int(0, "jpeg_quality", 1, 95)


def test_check_bool_accepts_bools_and_returns_a_bool():
    for v, want in ((True, True), (False, False), (np.bool_(True), True), (np.bool_(False), False)):
        out = check_bool(v, "amp")
        assert out is want  # a Python bool, not numpy's


@pytest.mark.parametrize("bad", [0, 1, np.int64(1), 1.0, "no", "yes", "", None, torch.tensor(True), [True]])
def test_check_bool_rejects_non_bools_as_type_and_value_error(bad):
    with pytest.raises(BoolTypeError, match=r"^amp: expected a bool, got ") as info:
        check_bool(bad, "amp")
    assert isinstance(info.value, TypeError) and isinstance(info.value, ValueError)
    assert repr(bad) in str(info.value)


def test_check_has_data_refuses_meta_tensors_only():
    for ok in (torch.zeros(2), None, "x", np.zeros(2)):
        check_has_data(ok, "T_co")
    with pytest.raises(ValueError, match=r"^T_co: expected a tensor on the CPU or a CUDA device, got one on the meta "
                                         r"device \(shape \(1, 4, 4\), no data\)$"):
        check_has_data(torch.zeros(1, 4, 4, device="meta"), "T_co")


class _OnMps(torch.Tensor):
    """A CPU tensor that says it is on ``mps`` (no tensor can be made there on this machine)."""

    @property
    def device(self):
        return torch.device("mps")


def test_check_has_data_refuses_tensors_warp_cannot_render_from():
    # an input on mps or xpu reached warp's "Unsupported Torch device type mps"
    fake = torch.zeros(1, 4, 4).as_subclass(_OnMps)
    assert fake.device.type == "mps"
    with pytest.raises(ValueError, match=r"^T_co: expected a tensor on the CPU or a CUDA device, got one on mps$"):
        check_has_data(fake, "T_co")


def test_check_device():
    from deepim_warp.checks import check_device

    assert check_device("cpu") == torch.device("cpu")
    assert check_device("cpu:0") == torch.device("cpu")  # where torch puts CPU tensors (refine compared them)
    assert check_device(torch.device("cuda", 1)) == torch.device("cuda", 1)  # presence is not checked here
    for bad in ("mps", torch.device("mps"), "xpu", "meta"):
        with pytest.raises(ValueError, match=rf"^device: expected the CPU or a CUDA device, got {torch.device(bad)}$"):
            check_device(bad)
    for bad in ("tpu", 3.5, None):
        with pytest.raises(ValueError, match=r"^where: expected a torch device such as 'cpu' or 'cuda', got "):
            check_device(bad, "where")


@pytest.mark.parametrize("dtype", [torch.float16, torch.bfloat16, torch.float32, torch.float64])
def test_finite_is_isfinite(dtype):
    from deepim_warp.checks import finite

    info = torch.finfo(dtype)
    x = torch.tensor([0.0, -0.0, 1.0, -2.5, info.max, -info.max, info.tiny, info.tiny / 4, float("nan"),
                      float("inf"), float("-inf")], dtype=dtype)
    x = torch.cat([x, torch.randn(1000, generator=torch.Generator().manual_seed(0)).to(dtype) * 1e3])
    assert torch.equal(finite(x), torch.isfinite(x))


def test_check_int_pair_takes_two_ints_as_a_tuple():
    import numpy as np

    from deepim_warp.checks import IntTypeError, check_int_pair

    assert check_int_pair([480, np.int64(640)], "size", 1) == (480, 640)
    assert type(check_int_pair((2, 3), "n", 1)[1]) is int
    for bad in (480, (480,), (1, 2, 3), "ab"):
        with pytest.raises(ValueError, match=r"^size: expected \(H, W\), two ints >= 1, got "):
            check_int_pair(bad, "size", 1)
    with pytest.raises(ValueError, match=r"^num: expected \(low, high\), two ints >= 1, got \[1, 2\]"):
        check_int_pair([1, 2], "num", 1, "(low, high)", types=tuple)
    with pytest.raises(ValueError, match=r"^size: expected an int >= 16, got 8"):
        check_int_pair((8, 64), "size", 16)
    with pytest.raises(IntTypeError, match="^size:"):
        check_int_pair((True, 64), "size", 1)


def test_check_image_size_caps_sides_and_pixels():
    from deepim_warp.checks import MAX_IMAGE_PIXELS, MAX_IMAGE_SIDE, check_image_size

    assert check_image_size((480, 640), "size") == (480, 640)
    assert check_image_size([1, MAX_IMAGE_SIDE], "size") == (1, MAX_IMAGE_SIDE)
    assert check_image_size((8192, MAX_IMAGE_PIXELS // 8192), "size") == (8192, 16384)
    for bad in [(100000, 100000), (1, MAX_IMAGE_SIDE + 1), (16384, 16384)]:
        with pytest.raises(ValueError, match=r"^size: expected \(H, W\) with each side at most 65536 and at most "):
            check_image_size(bad, "size")
    with pytest.raises(ValueError, match=r"^size: expected an int >= 1, got 0"):
        check_image_size((0, 5), "size")
