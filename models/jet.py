"""Closed-form derivatives of a GP's latent moments in some of its inputs (a "jet").

The scoop optimiser needs, for many states at once, the gradient and Hessian of the scoop cost
in the three action coordinates. Autograd with a forward-difference Hessian costs p + 1 forward
and backward passes through the predictive equations per Newton iteration; for the
squared-exponential ARD kernels of :mod:`bucketfill.models.gp` the same derivatives have a closed
form that costs one product with a cached n × n matrix per input coordinate and no backward
pass. This module holds that closed form, in normalised units; the models convert to raw units.

For a kernel row ``k_i(x) = σ² exp(-½ Σ_d (x_d − X_id)² / ℓ_d²)`` and ``D_id = (x_d − X_id)/ℓ_d²``
(d over the differentiated coordinates only):

- ``∂k_i/∂x_d = −k_i D_id``, ``∂²k_i/∂x_d∂x_e = k_i (D_id D_ie − δ_de / ℓ_d²)``;
- a weighted sum ``m(x) = Σ_i w_i k_i`` (the predictive mean of f, or of g) differentiates term
  by term;
- a quadratic form ``v(x) = σ² − kᵀ A k`` (a predictive variance, with A the cached inverse) has
  ``∇v = −2 Jᵀ A k`` and ``∇²v = −2 (Jᵀ A J + Σ_i (A k)_i ∇²k_i)`` with ``J = ∂k/∂x``.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from typing import NamedTuple

import numpy as np
import torch

__all__ = ["BoundFusedJet", "BoundSEJets", "FusedJetPlan", "JetArrays", "JetKernel", "LatentJet",
           "SEJet", "se_jet"]


class SEJet(NamedTuple):
    """A weighted sum and a quadratic form of one SE kernel's row, with their derivatives.

    ``mean`` (r,), ``mean_grad`` (r, p), ``mean_hess`` (r, p, p); the same for ``var``
    (``None`` when no quadratic form was asked for). Normalised units.
    """

    mean: torch.Tensor
    mean_grad: torch.Tensor
    mean_hess: torch.Tensor
    var: torch.Tensor | None
    var_grad: torch.Tensor | None
    var_hess: torch.Tensor | None
    """The variance's Hessian; without its ``−2 Jᵀ A J`` term when ``var_curv`` is None."""
    var_curv: torch.Tensor | None = None
    """The ``−2 Jᵀ A J`` term of ``var_hess`` (r, p, p) alone (the one that costs a product
    with A per coordinate), when it was computed; it is included in ``var_hess`` then."""


class LatentJet(NamedTuple):
    """Latent moments (a, c2, mu, s2) with their gradients and Hessians in p input coordinates.

    Raw units, like :class:`bucketfill.models.gp.LatentMoments`: each ``value`` field (r,),
    each ``grad`` field (r, p), each ``hess`` field (r, p, p); derivatives with respect to the
    raw input coordinates asked for.
    """

    a: torch.Tensor
    c2: torch.Tensor
    mu: torch.Tensor
    s2: torch.Tensor
    da: torch.Tensor
    dc2: torch.Tensor
    dmu: torch.Tensor
    ds2: torch.Tensor
    ha: torch.Tensor
    hc2: torch.Tensor
    hmu: torch.Tensor
    hs2: torch.Tensor
    qc2: torch.Tensor | None = None
    """The ``−2 Jᵀ A J`` (curvature) terms of ``hc2`` and ``hs2`` alone, (r, p, p), when they
    were computed (``curvature=True``: ``hc2``/``hs2`` include them); None otherwise, and then
    ``hc2``/``hs2`` lack them (the caller adds a curvature it keeps, e.g. from a nearby point)."""
    qs2: torch.Tensor | None = None


def se_jet(
    k: torch.Tensor,
    x: torch.Tensor,
    X: torch.Tensor,
    lengthscale: torch.Tensor,
    weights: torch.Tensor,
    outputscale: torch.Tensor | None = None,
    A: torch.Tensor | None = None,
    curvature: bool = True,
) -> SEJet:
    """The jet of ``Σ_i w_i k_i(x)`` and of ``σ² − k(x)ᵀ A k(x)`` in the coordinates of ``x``.

    ``k`` (r, n): the kernel rows k(x, X) over all input coordinates (already computed);
    ``x`` (r, p), ``X`` (n, p), ``lengthscale`` (p,): the differentiated coordinates of the test
    and training inputs and their lengthscales; ``weights`` (n,); ``outputscale`` σ² and ``A``
    (n, n, symmetric) for the quadratic form (both or neither). A variance that comes out
    negative (round-off) is clamped to 0 with zero derivatives, as the predictive equations
    clamp it. ``curvature=False`` leaves the ``−2 Jᵀ A J`` term out of the variance's Hessian
    (p products with A per row saved); the rest costs one product with A per row.
    """
    inv_l2 = lengthscale.reshape(-1).pow(-2)  # (p,)
    D = (x[:, None, :] - X[None, :, :]) * inv_l2  # (r, n, p)
    eye = torch.diag(inv_l2)

    def weighted(c: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
        """Σ_i c_i, −Σ_i c_i D_i and Σ_i c_i (D_i D_iᵀ − diag(1/ℓ²)) for row weights c (r, n)."""
        total = c.sum(dim=1)
        grad = -torch.bmm(c[:, None, :], D)[:, 0]
        hess = torch.bmm(D.transpose(1, 2), c[:, :, None] * D) - total[:, None, None] * eye
        return total, grad, hess

    mean, mean_grad, mean_hess = weighted(k * weights)
    if A is None or outputscale is None:
        return SEJet(mean, mean_grad, mean_hess, None, None, None)

    q = k @ A  # (r, n): A k (A symmetric)
    quad, quad_grad, quad_hess = weighted(q * k)  # kᵀAk, ½∇, the Σ (Ak)_i ∇²k_i part
    var = outputscale - quad
    var_grad = -2.0 * quad_grad
    var_hess = -2.0 * quad_hess
    curv = None
    if curvature:
        r, n, p = D.shape
        J = k[:, :, None] * D  # −∂k/∂x (the sign cancels in Jᵀ A J)
        AJ = (J.transpose(1, 2).reshape(r * p, n) @ A).reshape(r, p, n)
        curv = -2.0 * torch.bmm(AJ, J)
        var_hess = var_hess + curv
    neg = var <= 0
    if bool(neg.any()):
        var = var.clamp_min(0.0)
        var_grad = torch.where(neg[:, None], torch.zeros_like(var_grad), var_grad)
        var_hess = torch.where(neg[:, None, None], torch.zeros_like(var_hess), var_hess)
        if curv is not None:
            curv = torch.where(neg[:, None, None], torch.zeros_like(curv), curv)
    return SEJet(mean, mean_grad, mean_hess, var, var_grad, var_hess, curv)


class JetKernel(NamedTuple):
    """One SE-ARD kernel term of a fitted GP, normalised units: its training inputs (n, d),
    lengthscales (d,), outputscale σ², the weights of its mean (n,) and the cached inverse A
    (n, n) of its variance's quadratic form (None: no variance)."""

    X: torch.Tensor
    lengthscale: torch.Tensor
    outputscale: torch.Tensor
    weights: torch.Tensor
    A: torch.Tensor | None


class BoundSEJets:
    """Jets of a GP's kernel terms at many inputs that differ only in the columns ``cols``.

    An SE kernel factorises over input coordinates: ``k_i(x) = σ² c_i e_i(x_cols)`` with
    ``c_i = exp(-½ Σ_{d ∉ cols} (x_d − X_id)² / ℓ_d²)``. The factors ``c`` of the fixed columns
    are computed once, at binding (``xn`` (b, d), normalised; the values in ``cols`` are not
    used); :meth:`jets` then evaluates rows of the batch at new values of ``cols`` only (an
    optimiser moving the action of ``b`` fixed states).
    """

    def __init__(self, kernels: Sequence[JetKernel], xn: torch.Tensor,
                 cols: torch.Tensor) -> None:
        d = xn.shape[1]
        mask = torch.ones(d, dtype=torch.bool)
        mask[cols] = False
        fixed = torch.arange(d)[mask]
        self.kernels = list(kernels)
        self.cols = cols
        self._c: list[torch.Tensor] = []
        self._Xc: list[torch.Tensor] = []
        self._lc: list[torch.Tensor] = []
        for kern in self.kernels:
            ls = kern.lengthscale.reshape(-1)
            z = (xn[:, None, fixed] - kern.X[None, :, fixed]) / ls[fixed]
            self._c.append(kern.outputscale * torch.exp(-0.5 * z.pow(2).sum(-1)))  # (b, n)
            self._Xc.append(kern.X[:, cols])
            self._lc.append(ls[cols])

    def jets(self, rows: torch.Tensor | None, xc: torch.Tensor,
             curvature: bool = True) -> list[SEJet]:
        """The jets (one per kernel) of the batch rows ``rows`` (None: all) at the normalised
        values ``xc`` (r, p) of the columns."""
        out = []
        for kern, c, Xc, lc in zip(self.kernels, self._c, self._Xc, self._lc, strict=True):
            z = (xc[:, None, :] - Xc[None, :, :]) / lc
            k = (c if rows is None else c[rows]) * torch.exp(-0.5 * z.pow(2).sum(-1))
            out.append(se_jet(k, xc, Xc, lc, kern.weights, kern.outputscale, kern.A, curvature))
        return out


# ---------------------------------------------------------------------------------------------
# the fused evaluation: every kernel term's value, gradient and Hessian from one exponential,
# one product with A and one moment product per row (numpy for the small operations, torch for
# the products)


class JetArrays(NamedTuple):
    """:class:`LatentJet` as numpy arrays (raw units, the same fields and shapes)."""

    a: np.ndarray
    c2: np.ndarray
    mu: np.ndarray
    s2: np.ndarray
    da: np.ndarray
    dc2: np.ndarray
    dmu: np.ndarray
    ds2: np.ndarray
    ha: np.ndarray
    hc2: np.ndarray
    hmu: np.ndarray
    hs2: np.ndarray
    qc2: np.ndarray | None = None
    qs2: np.ndarray | None = None


def _mm(a: np.ndarray, b: torch.Tensor) -> np.ndarray:
    """``a @ b`` on torch's BLAS (its thread setting; numpy's BLAS may spread over every core)."""
    return torch.from_numpy(np.ascontiguousarray(a)).mm(b).numpy()


class _FusedTerm:
    """One kernel term of a fused plan: numpy and torch copies of what every evaluation reads.

    ``scale`` multiplies the term's mean weights, ``var_scale`` its outputscale and A (the
    model's output normalisation folded in once)."""

    def __init__(self, kern: JetKernel, cols: Sequence[int], x_std: np.ndarray, scale: float,
                 var_scale: float) -> None:
        X = kern.X.detach().to(torch.float64).numpy()
        ls = kern.lengthscale.detach().reshape(-1).to(torch.float64).numpy()
        self.X = X
        self.ls = ls
        self.log_os = math.log(float(kern.outputscale))
        c = list(cols)
        self.fixed = np.array([d for d in range(X.shape[1]) if d not in c], dtype=np.int64)
        V = X[:, c]  # (n, p): the differentiated columns of the training inputs
        inv_l2 = ls[c] ** -2.0
        self.inv_l2 = inv_l2
        # [V/L² ; 1] (p + 1, n): [y, −½|y/L|²] times it is the row's part of the exponent
        self.VT1 = torch.from_numpy(np.ascontiguousarray(
            np.vstack([(V * inv_l2).T, np.ones((1, V.shape[0]))])))
        self.V = V
        self.VT = np.ascontiguousarray(V.T)  # (p, n)
        self.half_v2 = 0.5 * (V**2 * inv_l2).sum(1)  # ½ |V_i / L|² (n,)
        Xf = X[:, self.fixed] / ls[self.fixed]
        self.XfT = torch.from_numpy(np.ascontiguousarray(Xf.T))  # (d − p, n): X_i / ℓ, fixed
        # ½ |X_i/ℓ|² over the fixed columns plus ½ |V_i / L|² (n,)
        self.half_xf2_v2 = 0.5 * (Xf * Xf).sum(1) + self.half_v2
        n = V.shape[0]
        # the moment basis [1, V, V Vᵀ] (n, 1 + p + p²): a row weighting ω gives Σω, ΣωV, ΣωVVᵀ
        phi = np.concatenate([np.ones((n, 1)), V, (V[:, :, None] * V[:, None, :]).reshape(n, -1)],
                             axis=1)
        self.phi = torch.from_numpy(np.ascontiguousarray(phi))
        w = kern.weights.detach().to(torch.float64).numpy() * scale
        if kern.A is None:
            raise ValueError("a fused jet's kernel terms need their variance")
        self.A = kern.A.detach().to(torch.float64) * var_scale
        # one product per row gives A k and the moments of the mean's weighting w ∘ k:
        # k [A | w ∘ Φ] (n, n + 1 + p + p²)
        self.A_wphi = torch.cat([self.A, torch.from_numpy(w[:, None] * phi)], dim=1).contiguous()
        self.prior = float(kern.outputscale) * var_scale
        # derivative factors with respect to the raw columns: ∂/∂x_d = (1/sd_d) ∂/∂y_d
        sd = x_std[c]
        self.g1 = inv_l2 / sd  # (p,)
        self.g2 = self.g1[:, None] * self.g1[None, :]
        self.diag_d2 = np.diag(inv_l2 / sd**2)  # the diagonal term of ∇²k_i (p, p)


class FusedJetPlan:
    """The closed-form jet of a fitted GP's latent moments in the columns ``cols``, arranged so
    that one evaluation of r rows costs, per kernel term: one exponential of an (r, n) array,
    one product with the cached n × n inverse (the variance's quadratic form, whose gradient and
    the non-curvature Hessian terms then come from the moments), one product with the moment
    basis, and with ``curvature`` the ``−2 Jᵀ A J`` terms (p more rows per row in the product
    with A). Numerically the same jet as :class:`BoundSEJets` (to round-off): the squared
    distances in ``cols`` are expanded as ``|y/L|² − 2 y·V/L² + |V/L|²`` and the Hessians as
    ``Σ ω (y − V)(y − V)ᵀ = y yᵀ Σω − y (ΣωV)ᵀ − (ΣωV) yᵀ + Σ ωVVᵀ``, so no (r, n, p) arrays
    are formed.

    ``kernels``: f's term then g's (absent for a homoscedastic model, whose ``mu`` is the
    constant ``mu0``), as :meth:`~bucketfill.models.gp._GPModel._jet_kernels` gives them
    (normalised units); ``x_mean``/``x_std``: the input normalisation; ``y_mean``/``y_std``:
    the output's. Built once per fitted model and set of columns (the model caches it).
    """

    def __init__(self, kernels: Sequence[JetKernel], mu0: float, cols: Sequence[int],
                 x_mean: np.ndarray, x_std: np.ndarray, y_mean: float, y_std: float) -> None:
        if not 1 <= len(kernels) <= 2 or kernels[0].A is None:
            raise ValueError("a fused jet needs f's kernel term with its variance, and at most "
                             "g's besides")
        self.cols = np.asarray(list(cols), dtype=np.int64)
        self.x_mean = np.asarray(x_mean, dtype=np.float64)
        self.x_std = np.asarray(x_std, dtype=np.float64)
        self.terms = [_FusedTerm(kernels[0], cols, self.x_std, y_std, y_std**2)]
        if len(kernels) == 2:
            self.terms.append(_FusedTerm(kernels[1], cols, self.x_std, 1.0, 1.0))
        self.y_mean = float(y_mean)
        self.mu_const = float(mu0) + 2.0 * math.log(y_std)
        self.p = self.cols.size
        # per channel (each term's mean, then its variance): the derivative factors
        self.g1 = np.stack([t.g1 for t in self.terms for _ in range(2)])  # (2 n_t, p)
        self.g2 = np.stack([t.g2 for t in self.terms for _ in range(2)])
        self.diag_d2 = np.stack([t.diag_d2 for t in self.terms for _ in range(2)])
        self.prior = np.array([t.prior for t in self.terms])

    def bind(self, X: np.ndarray) -> BoundFusedJet:
        """Bind raw inputs X (b, d) whose columns outside ``cols`` stay fixed."""
        return BoundFusedJet(self, np.asarray(X, dtype=np.float64))


class BoundFusedJet:
    """A :class:`FusedJetPlan` bound to b inputs: per kernel term, the log of each row's factor
    over the fixed columns (with ``log σ² − ½|V/L|²`` folded in), computed once.

    :meth:`at` gives the whole jet; an optimiser that needs the variances' ``−2 Jᵀ A J``
    Hessian terms only at some of its points, and only in some of the columns, calls
    :meth:`evaluate` (the jet without them, and a state array per row) and later
    :meth:`curvature` on the states it kept, which reuses their kernel rows."""

    def __init__(self, plan: FusedJetPlan, X: np.ndarray) -> None:
        self.plan = plan
        xn = (X - plan.x_mean) / plan.x_std
        self._log_c = []
        for t in plan.terms:
            # −½ Σ_fixed (x − X_i)²/ℓ² = −½|x/ℓ|² + (x/ℓ)·(X_i/ℓ) − ½|X_i/ℓ|², by one product
            xf = xn[:, t.fixed] / t.ls[t.fixed]
            log_c = _mm(xf, t.XfT)
            log_c += (t.log_os - 0.5 * (xf * xf).sum(1))[:, None]
            log_c -= t.half_xf2_v2[None, :]
            self._log_c.append(log_c)
        self.b = X.shape[0]
        p, n_t = plan.p, len(plan.terms)
        # a state row: y (p), each term's kernel row k (n), then per term Σ(q∘k) and Σ(q∘k)V
        self._widths = [t.X.shape[0] for t in plan.terms]
        self._s0q = p + sum(self._widths)
        self._s1q = self._s0q + n_t
        self.state_width = self._s1q + n_t * p

    def at(self, rows: np.ndarray | None, values: np.ndarray, curvature: bool = True
           ) -> JetArrays:
        """The jet of the bound rows ``rows`` (int (r,); None: all) at raw ``values`` (r, p)
        of the columns; ``curvature=False`` leaves the ``−2 Jᵀ A J`` terms out (``qc2``/``qs2``
        None), as :meth:`BoundSEJets.jets` does."""
        jet, state = self.evaluate(rows, values)
        if not curvature:
            return jet
        qc2, qs2 = self.curvature(state)
        return jet._replace(hc2=jet.hc2 + qc2, hs2=jet.hs2 + qs2, qc2=qc2, qs2=qs2)

    def evaluate(self, rows: np.ndarray | None, values: np.ndarray
                 ) -> tuple[JetArrays, np.ndarray]:
        """The jet without the curvature terms (``qc2``/``qs2`` None) and each row's state
        (r, ``state_width``) for :meth:`curvature`."""
        plan = self.plan
        y = (values - plan.x_mean[plan.cols]) / plan.x_std[plan.cols]  # (r, p) normalised
        r, p = y.shape
        n_t = len(plan.terms)
        state = np.empty((r, self.state_width))
        state[:, :p] = y
        off = p
        moms = []
        for t, log_c in zip(plan.terms, self._log_c, strict=True):
            n = t.X.shape[0]
            lc = torch.from_numpy(log_c if rows is None else log_c[rows])
            y1 = np.concatenate([y, -0.5 * ((y * y) @ t.inv_l2)[:, None]], axis=1)
            kn = state[:, off:off + n]
            off += n
            # k = exp(log c + y·V/L² − ½|y/L|²) (r, n): one product and one exponential,
            # written into the state
            k = torch.addmm(lc, torch.from_numpy(y1), t.VT1, out=torch.from_numpy(kn)).exp_()
            qm = k.mm(t.A_wphi).numpy()  # A k (A symmetric) and the mean's moments
            moms += [qm[:, n:], _mm(qm[:, :n] * kn, t.phi)]
        # every term's two weightings (w ∘ k: the mean; (A k) ∘ k: the variance) as channels
        mom = np.stack(moms, axis=1)  # (r, 2 n_t, 1 + p + p²)
        s0, s1 = mom[..., 0], mom[..., 1:1 + p]
        state[:, self._s0q:self._s1q] = s0[:, 1::2]
        state[:, self._s1q:] = s1[:, 1::2].reshape(r, -1)
        S2 = mom[..., 1 + p:].reshape(r, 2 * n_t, p, p)
        ys1 = y[:, None, :, None] * s1[:, :, None, :]
        yy = y[:, :, None] * y[:, None, :]
        T = yy[:, None] * s0[..., None, None] - ys1 - ys1.swapaxes(-1, -2) + S2
        grad = -(y[:, None, :] * s0[..., None] - s1) * plan.g1  # Σ ω ∂k (raw columns)
        hess = T * plan.g2 - s0[..., None, None] * plan.diag_d2  # Σ ω ∇²k
        var = plan.prior - s0[:, 1::2]  # (r, n_t)
        var_grad = -2.0 * grad[:, 1::2]
        var_hess = -2.0 * hess[:, 1::2]
        neg = var <= 0
        if neg.any():
            var = np.maximum(var, 0.0)
            var_grad = np.where(neg[..., None], 0.0, var_grad)
            var_hess = np.where(neg[..., None, None], 0.0, var_hess)
        if n_t == 2:
            mu, dmu, hmu = s0[:, 2] + plan.mu_const, grad[:, 2], hess[:, 2]
            s2, ds2, hs2 = var[:, 1], var_grad[:, 1], var_hess[:, 1]
        else:
            mu = np.full(r, plan.mu_const)
            s2 = np.zeros(r)
            dmu = ds2 = np.zeros((r, p))
            hmu = hs2 = np.zeros((r, p, p))
        jet = JetArrays(a=s0[:, 0] + plan.y_mean, c2=var[:, 0], mu=mu, s2=s2, da=grad[:, 0],
                        dc2=var_grad[:, 0], dmu=dmu, ds2=ds2, ha=hess[:, 0], hc2=var_hess[:, 0],
                        hmu=hmu, hs2=hs2)
        return jet, state

    def curvature(self, state: np.ndarray, free: np.ndarray | None = None,
                  terms: tuple[bool, bool] = (True, True)) -> tuple[np.ndarray, np.ndarray]:
        """The ``−2 Jᵀ A J`` terms ``(qc2, qs2)`` (r, p, p) of the rows whose states
        (:meth:`evaluate`) are given; ``free`` (r, p) bool: only the block of the columns it
        marks (the rest zero; one product with A per row, marked column and kernel term);
        ``terms``: which of the two to compute (the other comes back zero)."""
        plan = self.plan
        r, p = state.shape[0], plan.p
        y = state[:, :p]
        off = p
        sel, unsel = None, None
        if free is not None and not free.all():
            flat_free = free.reshape(-1)
            sel, unsel = np.nonzero(flat_free)[0], np.nonzero(~flat_free)[0]
        out = []
        for i, (t, wanted) in enumerate(zip(plan.terms, terms, strict=False)):
            n = t.X.shape[0]
            kn = state[:, off:off + n]
            off += n
            if not wanted or r == 0:
                out.append(np.zeros((r, p, p)))
                continue
            s0q = state[:, self._s0q + i]
            s1q = state[:, self._s1q + i * p:self._s1q + (i + 1) * p]
            kv = torch.from_numpy(kn[:, None, :] * t.VT[None, :, :])  # (r, p, n): k ∘ V_d
            if sel is None or unsel is None:
                akv = kv.reshape(r * p, n).mm(t.A).reshape(r, p, n)
            else:
                flat = kv.reshape(r * p, n)
                chosen = torch.from_numpy(sel)
                flat[torch.from_numpy(unsel)] = 0.0
                akv_flat = torch.zeros_like(flat)
                akv_flat[chosen] = flat[chosen].mm(t.A)
                akv = akv_flat.reshape(r, p, n)
            G = torch.bmm(kv, akv.transpose(1, 2)).numpy()
            ys1 = y[:, :, None] * s1q[:, None, :]
            curv = (y[:, :, None] * y[:, None, :]) * s0q[:, None, None] - ys1 - ys1.swapaxes(1, 2)
            curv = -2.0 * (curv + G) * t.g2
            if free is not None:
                curv = curv * (free[:, :, None] & free[:, None, :])
            neg = t.prior - s0q <= 0
            if neg.any():
                curv = np.where(neg[:, None, None], 0.0, curv)
            out.append(curv)
        if len(out) == 1:
            out.append(np.zeros((r, p, p)))
        return out[0], out[1]
