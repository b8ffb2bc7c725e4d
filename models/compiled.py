"""The scoop optimiser's batched Newton loop on the fused jet, compiled (numba).

:func:`bucketfill.models.control._minimise_dense_np` on a
:class:`~bucketfill.models.jet.BoundFusedJet` spends most of a small batch's time in the fixed
cost of a few hundred numpy operations per iteration (~1.2 ms an iteration whatever the rows),
not in its products with the n × n inverses. This module runs the same iteration, step for
step, as compiled code: the same fused evaluation (one exponential of the kernel rows, one
product with ``[A | w∘Φ]`` and one with the moment basis per term), the same curvature terms
where a step is due and only in the free block, the same reuse of the noise variance's
curvature term, saddle-free Newton steps (a 3 × 3 Jacobi eigendecomposition), the same line
search and stopping tests. Its optima and costs equal the numpy loop's to round-off (tests
compare them); the products run on the BLAS numba links (SciPy's OpenBLAS, held to one thread:
the batches are small, and concurrent requests use the other cores). The compiled functions
release the interpreter lock, so decisions on several threads of one worker run in parallel.

numba compiles the functions on first use (a few seconds) and caches them on disk
(``NUMBA_CACHE_DIR``, else next to this file); :func:`warm` compiles them ahead of serving.
Where numba cannot be imported, :data:`AVAILABLE` is False and the controller keeps the numpy
loop.
"""

from __future__ import annotations

import math
import threading
from typing import TYPE_CHECKING, Any

import numpy as np

numba: Any
try:  # pragma: no cover - exercised by whichever environment runs
    import numba
    AVAILABLE = True
except ImportError:  # pragma: no cover
    numba = None
    AVAILABLE = False

if TYPE_CHECKING:  # pragma: no cover
    from bucketfill.models.jet import BoundFusedJet

__all__ = ["AVAILABLE", "PackedPlan", "minimise", "warm"]


def _njit(fn: Any) -> Any:
    if numba is None:  # pragma: no cover
        return fn
    return numba.njit(cache=True, nogil=True)(fn)


# ---------------------------------------------------------------------------------------------
# row copies (explicit loops: numba's array-slice assignment compiles slowly)


@_njit
def _row(dst, i, src, j):  # pragma: no cover - compiled
    for c in range(src.shape[1]):
        dst[i, c] = src[j, c]


@_njit
def _row_b(dst, i, src, j):  # pragma: no cover - compiled
    for c in range(src.shape[1]):
        dst[i, c] = src[j, c]


@_njit
def _accept(k, c, z, g, H, aux, state, cand, gc, Hc, ac, sc):  # pragma: no cover - compiled
    """Problem k moves to candidate c: its point, gradient, Hessian, aux and state."""
    _row(z, k, cand, c)
    _row(g, k, gc, c)
    _row(aux, k, ac, c)
    _row(state, k, sc, c)
    for d in range(H.shape[1]):
        for e in range(H.shape[2]):
            H[k, d, e] = Hc[c, d, e]


# ---------------------------------------------------------------------------------------------
# the fused evaluation and the curvature terms


@_njit
def _evaluate(rows, z, lo, width, xm, xs, log_c, inv_l2, VT1, A_wphi, phi, g1, g2, diag_d2,
              prior, y_mean, mu_const, y_d, f, g, H, aux, state):  # pragma: no cover - compiled
    """The cost, its gradient and Hessian (normalised box coordinates, without the variances'
    curvature terms), ``aux`` (a, c² + e, e) and the state of rows ``rows`` at ``z`` (r, p);
    written into the outputs (r, ...)."""
    r, p = z.shape
    n_t = VT1.shape[0]
    n = VT1.shape[2]
    y = np.empty((r, p))
    for i in range(r):
        for d in range(p):
            y[i, d] = (lo[d] + z[i, d] * width[d] - xm[d]) / xs[d]
            state[i, d] = y[i, d]
    s0 = np.empty((r, 2 * n_t))
    s1 = np.empty((r, 2 * n_t, p))
    S2 = np.empty((r, 2 * n_t, p, p))
    K = np.empty((r, n))
    for t in range(n_t):
        for i in range(r):
            half = 0.0
            for d in range(p):
                half += y[i, d] * y[i, d] * inv_l2[t, d]
            half *= 0.5
            row = rows[i]
            for j in range(n):
                ex = log_c[t, row, j] - half
                for d in range(p):
                    ex += y[i, d] * VT1[t, d, j]
                K[i, j] = math.exp(ex)
        qm = np.dot(K, A_wphi[t])  # (r, n + m): A k and the mean's moments
        W = qm[:, :n] * K
        vm = np.dot(W, phi[t])  # the variance's moments
        off = p + t * n
        for i in range(r):
            for j in range(n):
                state[i, off + j] = K[i, j]
        for c in range(2):
            src = qm[:, n:] if c == 0 else vm
            ch = 2 * t + c
            for i in range(r):
                s0[i, ch] = src[i, 0]
                for d in range(p):
                    s1[i, ch, d] = src[i, 1 + d]
                    for e in range(p):
                        S2[i, ch, d, e] = src[i, 1 + p + d * p + e]
    base_q = p + n_t * n
    for i in range(r):
        for t in range(n_t):
            state[i, base_q + t] = s0[i, 2 * t + 1]
            for d in range(p):
                state[i, base_q + n_t + t * p + d] = s1[i, 2 * t + 1, d]
    # per channel: the value, Σ ω ∂k and Σ ω ∇²k (raw columns); variances from the quadratic
    # forms, clamped at 0 with zero derivatives
    val = np.empty(2 * n_t)
    grd = np.empty((2 * n_t, p))
    hes = np.empty((2 * n_t, p, p))
    wz = width
    for i in range(r):
        for ch in range(2 * n_t):
            t = ch // 2
            a0 = s0[i, ch]
            for d in range(p):
                grd[ch, d] = -(y[i, d] * a0 - s1[i, ch, d]) * g1[t, d]
                for e in range(p):
                    T = (y[i, d] * y[i, e] * a0 - y[i, d] * s1[i, ch, e]
                         - s1[i, ch, d] * y[i, e] + S2[i, ch, d, e])
                    hes[ch, d, e] = T * g2[t, d, e] - a0 * diag_d2[t, d, e]
            if ch % 2 == 0:
                val[ch] = a0
            else:
                v = prior[t] - a0
                if v <= 0.0:
                    val[ch] = 0.0
                    for d in range(p):
                        grd[ch, d] = 0.0
                        for e in range(p):
                            hes[ch, d, e] = 0.0
                else:
                    val[ch] = v
                    for d in range(p):
                        grd[ch, d] = -2.0 * grd[ch, d]
                        for e in range(p):
                            hes[ch, d, e] = -2.0 * hes[ch, d, e]
        a = val[0] + y_mean
        c2 = val[1]
        if n_t == 2:
            mu = val[2] + mu_const
            s2 = val[3]
        else:
            mu = mu_const
            s2 = 0.0
        ee = math.exp(mu + 0.5 * s2)
        res = a - y_d
        f[i] = c2 + ee + res * res
        aux[i, 0] = a
        aux[i, 1] = c2 + ee
        aux[i, 2] = ee
        for d in range(p):
            td = (grd[2, d] + 0.5 * grd[3, d]) if n_t == 2 else 0.0
            g[i, d] = (grd[1, d] + ee * td + 2.0 * res * grd[0, d]) * wz[d]
        for d in range(p):
            td = (grd[2, d] + 0.5 * grd[3, d]) if n_t == 2 else 0.0
            for e in range(p):
                te = (grd[2, e] + 0.5 * grd[3, e]) if n_t == 2 else 0.0
                hm = (hes[2, d, e] + 0.5 * hes[3, d, e]) if n_t == 2 else 0.0
                H[i, d, e] = (hes[1, d, e] + ee * (td * te + hm)
                              + 2.0 * grd[0, d] * grd[0, e] + 2.0 * res * hes[0, d, e]
                              ) * wz[d] * wz[e]


@_njit
def _curvature(t, state, free, VT, A, g2, prior, n_t, n, out):  # pragma: no cover - compiled
    """Term ``t``'s ``−2 Jᵀ A J`` Hessian terms (raw columns) of the rows whose states are
    given, in the block ``free`` (r, p) marks (the rest zero); written into ``out`` (r, p, p)."""
    r, p = free.shape
    n_sel = 0
    for i in range(r):
        for d in range(p):
            if free[i, d]:
                n_sel += 1
    out[:] = 0.0
    if n_sel == 0:
        return
    off = p + t * n
    KV = np.empty((n_sel, n))
    which = np.zeros((r, p), dtype=np.int64)
    s = 0
    for i in range(r):
        for d in range(p):
            if free[i, d]:
                which[i, d] = s
                for j in range(n):
                    KV[s, j] = state[i, off + j] * VT[t, d, j]
                s += 1
    AKV = np.dot(KV, A[t])
    base_q = p + n_t * n
    for i in range(r):
        s0q = state[i, base_q + t]
        if prior[t] - s0q <= 0.0:
            continue
        for d in range(p):
            if not free[i, d]:
                continue
            yd = state[i, d]
            s1d = state[i, base_q + n_t + t * p + d]
            for e in range(p):
                if not free[i, e]:
                    continue
                ye = state[i, e]
                s1e = state[i, base_q + n_t + t * p + e]
                G = 0.0
                a, b = which[i, d], which[i, e]
                for j in range(n):
                    G += KV[a, j] * AKV[b, j]
                out[i, d, e] = -2.0 * (yd * ye * s0q - yd * s1e - s1d * ye + G) * g2[t, d, e]


@_njit
def _frob(M):  # pragma: no cover - compiled
    s = 0.0
    for d in range(M.shape[0]):
        for e in range(M.shape[1]):
            s += M[d, e] * M[d, e]
    return math.sqrt(s)


@_njit
def _add_curvature(idx, free, H, state, aux, kept, reuse, width, rtol, VT, A, g2, prior,
                   n_t, n):  # pragma: no cover - compiled
    """``H[idx] += (qc2 + ½ e qs2) w²``: f's term computed, g's reused while it stays below
    ``rtol`` of the Hessian's norm (else computed and kept), as the numpy loop does."""
    r = idx.size
    p = free.shape[1]
    st = np.empty((r, state.shape[1]))
    for i in range(r):
        _row(st, i, state, idx[i])
    qc2 = np.empty((r, p, p))
    _curvature(0, st, free, VT, A, g2, prior, n_t, n, qc2)
    if n_t == 1:
        for i in range(r):
            for d in range(p):
                for e in range(p):
                    H[idx[i], d, e] += qc2[i, d, e] * width[d] * width[e]
        return
    base = np.empty(r)
    M = np.empty((p, p))
    ru = np.zeros(r, dtype=np.bool_)
    for i in range(r):
        k = idx[i]
        for d in range(p):
            for e in range(p):
                M[d, e] = H[k, d, e] + qc2[i, d, e] * width[d] * width[e]
        base[i] = _frob(M)
        if reuse[k]:
            ee = aux[k, 2]
            for d in range(p):
                for e in range(p):
                    M[d, e] = 0.5 * ee * kept[k, d, e] * width[d] * width[e]
            ru[i] = _frob(M) <= rtol * base[i]
    n_fresh = 0
    for i in range(r):
        if not ru[i]:
            n_fresh += 1
    fresh = np.zeros((n_fresh, p, p))
    if n_fresh:
        pick = np.empty(n_fresh, dtype=np.int64)
        st_f = np.empty((n_fresh, state.shape[1]))
        free_f = np.empty((n_fresh, p), dtype=np.bool_)
        s = 0
        for i in range(r):
            if not ru[i]:
                pick[s] = i
                _row(st_f, s, st, i)
                _row_b(free_f, s, free, i)
                s += 1
        _curvature(1, st_f, free_f, VT, A, g2, prior, n_t, n, fresh)
        for s in range(n_fresh):
            i = pick[s]
            k = idx[i]
            ee = aux[k, 2]
            for d in range(p):
                for e in range(p):
                    kept[k, d, e] = fresh[s, d, e]
                    M[d, e] = 0.5 * ee * fresh[s, d, e] * width[d] * width[e]
            reuse[k] = _frob(M) <= rtol * base[i]
    s = 0
    for i in range(r):
        k = idx[i]
        ee = aux[k, 2]
        for d in range(p):
            for e in range(p):
                if ru[i]:
                    q = kept[k, d, e] if (free[i, d] and free[i, e]) else 0.0
                else:
                    q = fresh[s, d, e]
                H[k, d, e] += (qc2[i, d, e] + 0.5 * ee * q) * width[d] * width[e]
        if not ru[i]:
            s += 1


# ---------------------------------------------------------------------------------------------
# the saddle-free Newton step


@_njit
def _jacobi(M, evals, evecs):  # pragma: no cover - compiled
    """Eigenvalues and eigenvectors (columns) of the symmetric M (p, p), cyclic Jacobi."""
    p = M.shape[0]
    a = M.copy()
    for d in range(p):
        for e in range(p):
            evecs[d, e] = 1.0 if d == e else 0.0
    for _sweep in range(60):
        off = 0.0
        scale = 0.0
        for d in range(p):
            scale += a[d, d] * a[d, d]
            for e in range(d + 1, p):
                off += a[d, e] * a[d, e]
        if off <= 1e-36 * scale or off == 0.0:
            break
        for q in range(p):
            for s in range(q + 1, p):
                if a[q, s] == 0.0:
                    continue
                theta = (a[s, s] - a[q, q]) / (2.0 * a[q, s])
                tt = (1.0 if theta >= 0 else -1.0) / (abs(theta) + math.sqrt(theta * theta + 1.0))
                c = 1.0 / math.sqrt(tt * tt + 1.0)
                sn = tt * c
                for k in range(p):
                    akq, aks = a[k, q], a[k, s]
                    a[k, q] = c * akq - sn * aks
                    a[k, s] = sn * akq + c * aks
                for k in range(p):
                    aqk, ask = a[q, k], a[s, k]
                    a[q, k] = c * aqk - sn * ask
                    a[s, k] = sn * aqk + c * ask
                for k in range(p):
                    vkq, vks = evecs[k, q], evecs[k, s]
                    evecs[k, q] = c * vkq - sn * vks
                    evecs[k, s] = sn * vkq + c * vks
    for d in range(p):
        evals[d] = a[d, d]


# ---------------------------------------------------------------------------------------------
# one iteration of the loop


@_njit
def _where(mask):  # pragma: no cover - compiled
    """The indices of the True entries of a 1-d bool array (np.nonzero's first array)."""
    m = 0
    for i in range(mask.size):
        if mask[i]:
            m += 1
    out = np.empty(m, dtype=np.int64)
    s = 0
    for i in range(mask.size):
        if mask[i]:
            out[s] = i
            s += 1
    return out


@_njit
def _iteration(z, f, g, H, aux, state, exact, iters, done, failed, kept, reuse, lo, width,
               xm, xs, log_c, inv_l2, VT1, A_wphi, phi, g1, g2, diag_d2, prior, y_mean,
               mu_const, y_d, VT, A, gtol, ftol, gain_ftol, max_step, alphas, all_steps_rows,
               rtol):  # pragma: no cover - compiled
    """One iteration of :func:`~bucketfill.models.control._minimise_dense_np` on every problem
    not yet done; returns how many were active (0: the loop has ended)."""
    p = z.shape[1]
    n_t = VT1.shape[0]
    n = VT1.shape[2]
    n_a = alphas.size
    r = 0
    for k in range(done.size):
        if not done[k]:
            r += 1
    if r == 0:
        return 0
    idx = np.empty(r, dtype=np.int64)
    s = 0
    for k in range(done.size):
        if not done[k]:
            idx[s] = k
            s += 1
    free = np.empty((r, p), dtype=np.bool_)
    gf = np.empty((r, p))
    conv = np.empty(r, dtype=np.bool_)
    for i in range(r):
        k = idx[i]
        iters[k] += 1
        big = 0.0
        for d in range(p):
            held = ((z[k, d] <= 1e-12) and (g[k, d] > 0)) or \
                ((z[k, d] >= 1.0 - 1e-12) and (g[k, d] < 0))
            free[i, d] = not held
            gf[i, d] = g[k, d] * (0.0 if held else 1.0)  # inf · 0 = nan, as numpy has it
            v = abs(gf[i, d])
            big = v if (v > big or v != v) else big  # a nan stays (no convergence)
        conv[i] = big < gtol
    n_due = 0
    for i in range(r):
        if not conv[i] and not exact[idx[i]]:
            n_due += 1
    if n_due:
        redo = np.empty(n_due, dtype=np.int64)
        fr = np.empty((n_due, p), dtype=np.bool_)
        s = 0
        for i in range(r):
            if not conv[i] and not exact[idx[i]]:
                redo[s] = idx[i]
                _row_b(fr, s, free, i)
                s += 1
        _add_curvature(redo, fr, H, state, aux, kept, reuse, width, rtol, VT, A, g2, prior,
                       n_t, n)
        for s in range(n_due):
            exact[redo[s]] = True
    step = np.zeros((r, p))
    go = np.zeros(r, dtype=np.bool_)
    pending = np.zeros(r, dtype=np.bool_)
    flat = np.zeros(r, dtype=np.bool_)
    stop = np.zeros(r, dtype=np.bool_)
    Hs = np.empty((p, p))
    evals = np.empty(p)
    evecs = np.empty((p, p))
    for i in range(r):
        k = idx[i]
        sane = True
        for d in range(p):
            if not np.isfinite(gf[i, d]):
                sane = False
            for e in range(p):
                Hs[d, e] = 0.5 * (H[k, d, e] + H[k, e, d])
                if not np.isfinite(Hs[d, e]):
                    sane = False
        stop[i] = conv[i] or not sane
        failed[k] = (not conv[i]) and (not sane)
        if stop[i]:
            continue
        go[i] = True
        for d in range(p):
            for e in range(p):
                if free[i, d] and free[i, e]:
                    pass
                elif d == e:
                    Hs[d, e] = 1.0
                else:
                    Hs[d, e] = 0.0
        _jacobi(Hs, evals, evecs)
        top = 0.0
        low = evals[0]
        for d in range(p):
            top = max(top, abs(evals[d]))
            low = min(low, evals[d])
        scale = max(top, 1e-12)
        pd = low > 0
        norm2 = 0.0
        for d in range(p):
            sd = 0.0
            for j in range(p):
                coef = 0.0
                for e in range(p):
                    coef += evecs[e, j] * gf[i, e]
                coef /= max(abs(evals[j]), 1e-6 * scale)
                sd -= evecs[d, j] * coef
            step[i, d] = sd if free[i, d] else 0.0
            norm2 += step[i, d] * step[i, d]
        cap = min(max_step / max(math.sqrt(norm2), 1e-300), 1.0)
        lin = 0.0
        quad = 0.0
        for d in range(p):
            step[i, d] *= cap
        for d in range(p):
            lin += gf[i, d] * step[i, d]
            for e in range(p):
                quad += step[i, d] * Hs[d, e] * step[i, e]
        gain = -(lin + 0.5 * quad)
        flat[i] = pd and gain < gain_ftol * ftol
        pending[i] = not flat[i]
    n_go = 0
    for i in range(r):
        if go[i]:
            n_go += 1
    if n_go == 0:
        for i in range(r):
            done[idx[i]] = True
        return r
    sub = _where(pending)
    W = state.shape[1]
    if sub.size and sub.size * n_a <= all_steps_rows:
        m = sub.size * n_a
        cand = np.empty((m, p))
        crow = np.empty(m, dtype=np.int64)
        for s in range(sub.size):
            i = sub[s]
            k = idx[i]
            for a in range(n_a):
                for d in range(p):
                    cand[s * n_a + a, d] = min(max(z[k, d] + alphas[a] * step[i, d], 0.0), 1.0)
                crow[s * n_a + a] = k
        fc = np.empty(m)
        gc = np.empty((m, p))
        Hc = np.empty((m, p, p))
        ac = np.empty((m, 3))
        sc = np.empty((m, W))
        _evaluate(crow, cand, lo, width, xm, xs, log_c, inv_l2, VT1, A_wphi, phi, g1, g2,
                  diag_d2, prior, y_mean, mu_const, y_d, fc, gc, Hc, ac, sc)
        for s in range(sub.size):
            i = sub[s]
            k = idx[i]
            for a in range(n_a):
                c = s * n_a + a
                fv = fc[c] if np.isfinite(fc[c]) else np.inf
                if fv < f[k] - ftol:
                    f[k] = fv
                    _accept(k, c, z, g, H, aux, state, cand, gc, Hc, ac, sc)
                    exact[k] = False
                    pending[i] = False
                    break
    elif sub.size:
        for a in range(n_a):
            sub = _where(pending)
            m = sub.size
            if m == 0:
                break
            cand = np.empty((m, p))
            crow = np.empty(m, dtype=np.int64)
            for s in range(m):
                i = sub[s]
                k = idx[i]
                for d in range(p):
                    cand[s, d] = min(max(z[k, d] + alphas[a] * step[i, d], 0.0), 1.0)
                crow[s] = k
            fc = np.empty(m)
            gc = np.empty((m, p))
            Hc = np.empty((m, p, p))
            ac = np.empty((m, 3))
            sc = np.empty((m, W))
            _evaluate(crow, cand, lo, width, xm, xs, log_c, inv_l2, VT1, A_wphi, phi, g1, g2,
                      diag_d2, prior, y_mean, mu_const, y_d, fc, gc, Hc, ac, sc)
            for s in range(m):
                i = sub[s]
                k = idx[i]
                fv = fc[s] if np.isfinite(fc[s]) else np.inf
                if fv < f[k] - ftol:
                    f[k] = fv
                    _accept(k, s, z, g, H, aux, state, cand, gc, Hc, ac, sc)
                    exact[k] = False
                    pending[i] = False
    for i in range(r):
        if stop[i] or pending[i] or flat[i]:
            done[idx[i]] = True
    return r


# ---------------------------------------------------------------------------------------------
# the Python side


class PackedPlan:
    """A :class:`~bucketfill.models.jet.FusedJetPlan`'s arrays stacked per kernel term, as the
    compiled functions read them (built once per plan)."""

    def __init__(self, plan: Any) -> None:
        terms = plan.terms
        c = np.asarray(plan.cols)

        def stack(get: Any) -> np.ndarray:
            return np.ascontiguousarray(np.stack([np.asarray(get(t), dtype=np.float64)
                                                  for t in terms]))

        self.n_t = len(terms)
        self.n = terms[0].X.shape[0]
        self.xm = np.ascontiguousarray(plan.x_mean[c])
        self.xs = np.ascontiguousarray(plan.x_std[c])
        self.inv_l2 = stack(lambda t: t.inv_l2)
        self.VT1 = stack(lambda t: t.VT1.numpy())
        self.A_wphi = stack(lambda t: t.A_wphi.numpy())
        self.phi = stack(lambda t: t.phi.numpy())
        self.A = stack(lambda t: t.A.numpy())
        self.VT = stack(lambda t: t.VT)
        self.g1 = stack(lambda t: t.g1)
        self.g2 = stack(lambda t: t.g2)
        self.diag_d2 = stack(lambda t: t.diag_d2)
        self.prior = np.ascontiguousarray(plan.prior, dtype=np.float64)
        self.y_mean = float(plan.y_mean)
        self.mu_const = float(plan.mu_const)


_packed_lock = threading.Lock()


def packed(plan: Any) -> PackedPlan:
    """The plan's :class:`PackedPlan`, built on first use and kept with the plan."""
    held = getattr(plan, "_packed", None)
    if held is None:
        with _packed_lock:
            held = getattr(plan, "_packed", None)
            if held is None:
                held = PackedPlan(plan)
                plan._packed = held
    return held


_blas_once = threading.Lock()
_blas_done = False


def _single_thread_blas() -> None:
    """Hold the BLAS the compiled products run on (SciPy's OpenBLAS) to one thread, once."""
    global _blas_done
    if _blas_done:
        return
    with _blas_once:
        if _blas_done:
            return
        import scipy.linalg.cython_blas  # noqa: F401  (the library numba's np.dot calls)
        from threadpoolctl import ThreadpoolController

        ctl = ThreadpoolController()
        # SciPy's OpenBLAS (libscipy_openblas-*.so; numpy's is libscipy_openblas64_-*.so,
        # torch's its own): numba's np.dot calls it through scipy.linalg.cython_blas
        for lib in ctl.lib_controllers:
            path = str(getattr(lib, "filepath", "") or "")
            name = path.rsplit("/", 1)[-1]
            if lib.internal_api == "openblas" and "scipy" in path and "openblas64_" not in name:
                lib.set_num_threads(1)
        _blas_done = True


def minimise(bound: BoundFusedJet, lo: np.ndarray, width: np.ndarray, y_d: float,
             z0: np.ndarray, settings: Any, gain_ftol: float, all_steps_rows: int,
             kept: np.ndarray, reuse: np.ndarray, check_stop: Any
             ) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """The loop of :func:`~bucketfill.models.control._fused_scoop` on ``bound`` from the
    starts ``z0`` (b, 3) in normalised box coordinates; ``kept``/``reuse`` (b, 3, 3)/(b,): the
    noise variance's curvature terms carried in (updated in place). ``check_stop()`` runs
    before each iteration (it raises to cancel). Returns (z, f, aux, iterations, converged,
    failed)."""
    _single_thread_blas()
    pk = packed(bound.plan)
    log_c = np.ascontiguousarray(np.stack(bound._log_c))
    # a C-ordered copy whatever z0's layout: numba compiles one specialisation per layout, and
    # a new one at run time (seconds, holding the interpreter lock) would stall the service
    z = np.clip(np.array(z0, dtype=np.float64, order="C"), 0.0, 1.0)
    b, p = z.shape
    f = np.empty(b)
    g = np.empty((b, p))
    H = np.empty((b, p, p))
    aux = np.empty((b, 3))
    state = np.empty((b, bound.state_width))
    lo = np.ascontiguousarray(lo, dtype=np.float64)
    width = np.ascontiguousarray(width, dtype=np.float64)
    y_d = float(y_d)
    args = (lo, width, pk.xm, pk.xs, log_c, pk.inv_l2, pk.VT1, pk.A_wphi, pk.phi, pk.g1, pk.g2,
            pk.diag_d2, pk.prior, pk.y_mean, pk.mu_const, y_d)
    _evaluate(np.arange(b), z, *args, f, g, H, aux, state)
    f[~np.isfinite(f)] = math.inf
    exact = np.zeros(b, dtype=bool)
    iters = np.zeros(b, dtype=np.int64)
    done = np.zeros(b, dtype=bool)
    failed = np.zeros(b, dtype=bool)
    alphas = np.asarray(settings.line_search, dtype=np.float64)
    if not (kept.flags.c_contiguous and kept.dtype == np.float64 and reuse.dtype == np.bool_
            and reuse.flags.c_contiguous):
        raise TypeError("kept must be C-contiguous float64 and reuse C-contiguous bool: the "
                        "loop updates them in place")
    for _ in range(settings.max_iter):
        if done.all():
            break
        check_stop()
        _iteration(z, f, g, H, aux, state, exact, iters, done, failed, kept, reuse, *args,
                   pk.VT, pk.A, float(settings.gtol), float(settings.ftol), float(gain_ftol),
                   float(settings.max_step), alphas, int(all_steps_rows),
                   float(settings.curvature_reuse_rtol))
    return z, f, aux, iters, done & ~failed, failed


def warm() -> bool:
    """Compile (or load from the cache) the functions on a tiny problem; False without numba."""
    if not AVAILABLE:
        return False
    import torch

    from bucketfill.models.jet import FusedJetPlan, JetKernel

    rng = np.random.default_rng(0)
    X = torch.from_numpy(rng.normal(size=(6, 5)))
    ls = torch.ones(5, dtype=torch.float64)
    A = torch.eye(6, dtype=torch.float64) * 0.1
    w = torch.from_numpy(rng.normal(size=6))
    kern = JetKernel(X, ls, torch.tensor(1.0, dtype=torch.float64), w, A)
    plan = FusedJetPlan([kern, kern], -2.0, [2, 3, 4], np.zeros(5), np.ones(5), 0.0, 1.0)
    bound = plan.bind(rng.normal(size=(4, 5)))

    class _S:
        line_search = (1.0, 0.35, 0.1)
        max_iter = 3
        gtol = 1e-7
        ftol = 1e-10
        max_step = 0.5
        curvature_reuse_rtol = 1e-4

    # the joint line search, then the sequential one (all_steps_rows 0)
    minimise(bound, np.zeros(3), np.ones(3), 0.5, rng.uniform(size=(4, 3)), _S(), 1.0, 36,
             np.zeros((4, 3, 3)), np.zeros(4, dtype=bool), lambda: None)
    minimise(bound, np.zeros(3), np.ones(3), 0.5, rng.uniform(size=(4, 3)), _S(), 1.0, 0,
             np.zeros((4, 3, 3)), np.zeros(4, dtype=bool), lambda: None)
    return True
