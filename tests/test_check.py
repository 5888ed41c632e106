"""Unit tests of the validation helpers in limbtorch._check."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from limbtorch._check import as_index, check_floating, check_same_device, check_shape, check_tensor


def test_check_shape_accepts_and_binds_letters() -> None:
    dims = check_shape(torch.zeros(2, 4, 3), "B V 3", "x")
    assert dims == {"B": 2, "V": 4}
    assert check_shape(torch.zeros(2, 4, 5, 6), "B V H W", "y", dims) is dims  # updated in place and returned
    assert dims == {"B": 2, "V": 4, "H": 5, "W": 6}


def test_check_shape_letters_bind_across_calls() -> None:
    dims: dict[str, int] = {}
    check_shape(torch.zeros(2, 4, 5), "B V N", "images", dims)
    with pytest.raises(ValueError, match=r"masks: expected shape \(B=2, V=4, N=5\), got \(2, 3, 5\)"):
        check_shape(torch.zeros(2, 3, 5), "B V N", "masks", dims)
    assert dims == {"B": 2, "V": 4, "N": 5}  # a failing call binds nothing


def test_check_shape_failed_call_does_not_bind() -> None:
    dims: dict[str, int] = {}
    with pytest.raises(ValueError, match="a"):
        check_shape(torch.zeros(2, 4), "N 3", "a", dims)
    assert dims == {}


def test_check_shape_repeated_letter_in_one_spec() -> None:
    check_shape(torch.zeros(3, 3), "N N", "square")
    with pytest.raises(ValueError, match="square"):
        check_shape(torch.zeros(3, 4), "N N", "square")


def test_check_shape_fixed_sizes() -> None:
    check_shape(torch.zeros(5, 3), "N 3", "points")
    with pytest.raises(ValueError, match=r"points: expected shape \(N, 3\), got \(5, 2\)"):
        check_shape(torch.zeros(5, 2), "N 3", "points")


def test_check_shape_wrong_rank() -> None:
    with pytest.raises(ValueError, match=r"expected shape \(N, 3\), got \(3,\)"):
        check_shape(torch.zeros(3), "N 3", "points")
    with pytest.raises(ValueError, match="points"):
        check_shape(torch.zeros(1, 5, 3), "N 3", "points")


def test_check_shape_leading_star() -> None:
    for shape in [(5, 3), (2, 5, 3), (4, 2, 5, 3)]:
        assert check_shape(torch.zeros(shape), "* N 3", "points") == {"N": 5}
    with pytest.raises(ValueError, match=r"points: expected shape \(\*, N, 3\), got \(3,\)"):
        check_shape(torch.zeros(3), "* N 3", "points")
    check_shape(torch.zeros(()), "*", "anything")  # only the star: any shape, scalars included


def test_check_shape_underscore_matches_any_single_size() -> None:
    assert check_shape(torch.zeros(4, 7), "V _", "dist") == {"V": 4}
    with pytest.raises(ValueError, match="dist"):
        check_shape(torch.zeros(4), "V _", "dist")


def test_check_shape_empty_dims() -> None:
    assert check_shape(torch.zeros(0, 3), "N 3", "points") == {"N": 0}


def test_check_shape_rejects_non_tensors() -> None:
    with pytest.raises(TypeError, match="points: expected a torch.Tensor, got list"):
        check_shape([[0.0, 0.0, 0.0]], "N 3", "points")


def test_check_tensor() -> None:
    x = torch.zeros(2)
    assert check_tensor(x, "x") is x
    with pytest.raises(TypeError, match="x: expected a torch.Tensor, got ndarray"):
        check_tensor(np.zeros(2), "x")


def test_check_floating() -> None:
    check_floating(torch.zeros(2, dtype=torch.float16), "x")
    check_floating(torch.zeros(2, dtype=torch.float64), "x")
    with pytest.raises(TypeError, match="x: expected a floating-point tensor, got dtype torch.int64"):
        check_floating(torch.zeros(2, dtype=torch.int64), "x")
    with pytest.raises(TypeError, match="x"):
        check_floating(torch.zeros(2, dtype=torch.bool), "x")


def test_check_same_device() -> None:
    check_same_device(torch.zeros(1), torch.zeros(1), "x", "y")
    # the meta device stands in for a second device on CPU-only machines
    with pytest.raises(ValueError, match=r"x: expected device cpu \(that of y\), got meta"):
        check_same_device(torch.zeros(1, device="meta"), torch.zeros(1), "x", "y")


@pytest.mark.parametrize("dtype", [torch.int64, torch.int32, torch.int16, torch.uint8])
def test_as_index_accepts_integers_and_returns_int64(dtype: torch.dtype) -> None:
    out = as_index(torch.tensor([0, 2, 1], dtype=dtype), "view")
    assert out.dtype == torch.int64 and out.tolist() == [0, 2, 1]


@pytest.mark.parametrize("dtype", [torch.float32, torch.float64, torch.bool, torch.complex64])
def test_as_index_rejects_non_integers(dtype: torch.dtype) -> None:
    with pytest.raises(TypeError, match="view: expected an integer tensor"):
        as_index(torch.zeros(3, dtype=dtype), "view")
