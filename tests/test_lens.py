"""Tests for limbtorch.lens: the two forms of the distortion agree, the Jacobian is the derivative, Newton inverts
the model, the fold radius is where the radial map turns back. (Against OpenCV: tests/test_cameras.py.)"""

from __future__ import annotations

import math

import pytest
import torch

from limbtorch.lens import distort_points, distort_terms, fold_radius, newton_undistort


def _coefficients(p: int, g: torch.Generator) -> torch.Tensor:
    """(P,) a mild random lens: small radial, tangential, rational and thin-prism terms."""
    scale = torch.tensor([0.2, 0.05, 0.01, 0.01, 0.01, 0.05, 0.01, 0.005, 0.005, 0.001, 0.005, 0.001])[:p]
    return (torch.rand(p, generator=g, dtype=torch.float64) * 2 - 1) * scale.double()


@pytest.mark.parametrize("p", [5, 8, 12])
def test_in_place_form_equals_the_reference_form(p: int) -> None:
    g = torch.Generator().manual_seed(p)
    dist = _coefficients(p, g)
    x, y = (torch.rand(2, 500, generator=g, dtype=torch.float64) - 0.5).unbind()
    want = distort_points(x, y, tuple(dist.unbind()))
    coeffs = tuple(dist.unbind())
    got = distort_terms(x.clone(), y.clone(), x * x + y * y, present=(1.0,) * p, coeffs=coeffs,
                        two_p1=2 * coeffs[2], two_p2=2 * coeffs[3], one=1.0)  # every term
    torch.testing.assert_close(got, want, rtol=1e-14, atol=1e-15)
    present = tuple(float(c != 0) for c in dist.tolist())
    skipped = distort_terms(x.clone(), y.clone(), x * x + y * y, present=present, coeffs=coeffs,
                            two_p1=2 * coeffs[2], two_p2=2 * coeffs[3], one=1.0)
    torch.testing.assert_close(skipped, want, rtol=1e-14, atol=1e-15)


@pytest.mark.parametrize("p", [5, 8, 12])
def test_jacobian_is_the_derivative(p: int) -> None:
    g = torch.Generator().manual_seed(10 + p)
    coeffs = tuple(_coefficients(p, g).unbind())
    xy = (torch.rand(40, 2, generator=g, dtype=torch.float64) - 0.5).requires_grad_()
    xd, yd, j00, j01, j10, j11 = distort_points(xy[:, 0], xy[:, 1], coeffs, jacobian=True)
    gx = torch.autograd.grad(xd.sum(), xy, retain_graph=True)[0]  # points are independent: rows are gradients
    gy = torch.autograd.grad(yd.sum(), xy)[0]
    torch.testing.assert_close(torch.stack([j00, j01], -1), gx, rtol=1e-12, atol=1e-12)
    torch.testing.assert_close(torch.stack([j10, j11], -1), gy, rtol=1e-12, atol=1e-12)


def test_newton_inverts_the_model_inside_the_fold() -> None:
    g = torch.Generator().manual_seed(3)
    coeffs = tuple(_coefficients(8, g).unbind())
    x, y = (torch.rand(2, 300, generator=g, dtype=torch.float64) - 0.5).unbind()
    tx, ty = distort_points(x, y, coeffs)
    ux, uy = newton_undistort(tx, ty, tx, ty, coeffs, torch.full_like(tx, math.inf), 12)
    torch.testing.assert_close(torch.stack([ux, uy]), torch.stack([x, y]), rtol=0, atol=1e-12)


def test_fold_radius_of_a_cubic_lens() -> None:
    # r_d = r (1 + k1 r^2) turns back where 1 + 3 k1 r^2 = 0; a lens with k1 >= 0 never folds.
    dist = torch.tensor([[-0.3, 0.0, 0.0, 0.0, 0.0], [0.1, 0.0, 0.0, 0.0, 0.0]], dtype=torch.float64)
    radius = fold_radius(dist)
    assert abs(float(radius[0]) - math.sqrt(1 / 0.9)) < 1e-3 and radius[1] == math.inf
