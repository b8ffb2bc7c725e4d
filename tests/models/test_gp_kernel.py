"""The hand-differentiated ARD squared-exponential kernel against gpytorch's own forward, and
the blocked symmetric product used in the bound's backward."""

from __future__ import annotations

import pytest
import torch

from bucketfill.models.likelihood import ard_se_kernel, dense_kernel, symmetric_sandwich


def _kernel(d: int, seed: int):
    gen = torch.Generator().manual_seed(seed)
    kernel = ard_se_kernel(d)
    with torch.no_grad():
        kernel.base_kernel.lengthscale = 0.3 + torch.rand(1, d, generator=gen,
                                                          dtype=torch.float64)
        kernel.outputscale = torch.tensor(1.7, dtype=torch.float64)
    return kernel, gen


def test_dense_kernel_equals_gpytorch_forward() -> None:
    kernel, gen = _kernel(3, 0)
    x1 = 3.0 + torch.randn(40, 3, generator=gen, dtype=torch.float64)
    x2 = torch.randn(25, 3, generator=gen, dtype=torch.float64)
    with torch.no_grad():
        ours = dense_kernel(kernel, x1, x2)
        ref = kernel.forward(x1, x2)
    torch.testing.assert_close(ours, ref, rtol=1e-12, atol=1e-14)


def test_dense_kernel_of_one_set_has_exact_diagonal() -> None:
    kernel, gen = _kernel(2, 1)
    x = 50.0 * torch.randn(30, 2, generator=gen, dtype=torch.float64)
    with torch.no_grad():
        k = dense_kernel(kernel, x, x)
    # far-apart points: the distance expansion cancels badly, the diagonal must still be σ0²
    assert torch.equal(torch.diagonal(k), kernel.outputscale.detach().expand(30))
    torch.testing.assert_close(k, k.T, rtol=0, atol=1e-15)


@pytest.mark.parametrize("same", [False, True])
def test_dense_kernel_gradients_match_gpytorch_autograd(same: bool) -> None:
    kernel, gen = _kernel(3, 2)
    x1 = torch.randn(12, 3, generator=gen, dtype=torch.float64).requires_grad_(True)
    x2 = x1 if same else torch.randn(9, 3, generator=gen, dtype=torch.float64
                                     ).requires_grad_(True)
    weights = torch.randn(12, x2.shape[0], generator=gen, dtype=torch.float64)
    params = [kernel.raw_outputscale, kernel.base_kernel.raw_lengthscale]
    inputs = [x1] if same else [x1, x2]
    ours = torch.autograd.grad((dense_kernel(kernel, x1, x2) * weights).sum(), params + inputs)
    ref = torch.autograd.grad((kernel.forward(x1, x2) * weights).sum(), params + inputs)
    for got, want in zip(ours, ref, strict=True):
        torch.testing.assert_close(got, want, rtol=1e-9, atol=1e-12)


@pytest.mark.parametrize("n", [37, 611])
def test_symmetric_sandwich_equals_dense_product(n: int) -> None:
    gen = torch.Generator().manual_seed(n)
    a = torch.randn(n, n, generator=gen, dtype=torch.float64)
    p = a @ a.T / n + torch.eye(n, dtype=torch.float64)
    d = torch.randn(n, generator=gen, dtype=torch.float64)
    out = symmetric_sandwich(p, d)
    torch.testing.assert_close(out, p @ torch.diag(d) @ p, rtol=1e-12, atol=1e-12)
