"""The baseline heuristic of Singh & Simmons (1992) with its smooth (torch) sweep.

The heuristic itself (soil weights, hard occupancy, candidate grid, swept-volume prediction, the
soil model of a drag and the scoop-or-drag decision) is numpy code in
:mod:`bucketfill.core.heuristic`, so that the edge client runs it without torch. This module adds
what needs torch: a smooth occupancy (the signed distance to the union of the posed convex
interiors through a sigmoid of width ``tau``) so that autograd gradients exist, and the
refinement of the best candidate scoop by the GP controllers' projected-Newton optimiser
(``HeuristicSettings.refine``). It re-exports the core names.

Units: metres, radians; fill factor as a fraction.
"""

from __future__ import annotations

from dataclasses import dataclass, replace
from typing import Any

import numpy as np
import torch

from bucketfill.core.decision import ScoopResult
from bucketfill.core.geometry import BucketGeometry, DepthMapSpec
from bucketfill.core.heuristic import (
    DECISION_RULES,
    HeuristicDecision,
    HeuristicDragOption,
    HeuristicSettings,
)
from bucketfill.core.heuristic import SweptVolumeHeuristic as _NumpyHeuristic
from bucketfill.models.control import ControlSettings, optimise_scoop


class SweptVolumeHeuristic(_NumpyHeuristic):
    """:class:`bucketfill.core.heuristic.SweptVolumeHeuristic` with the smooth sweep
    (:meth:`soft_fill`) and the refinement of the best candidate (``settings.refine``);
    ``control`` sets the refining optimiser (its ``max_iter`` is ``settings.refine_iter``)."""

    supports_refine = True

    def __init__(
        self,
        bucket: BucketGeometry,
        spec: DepthMapSpec,
        theta_end: float,
        theta_start: float = 0.0,
        z_range: tuple[float, float] | None = None,
        settings: HeuristicSettings | None = None,
        control: ControlSettings | None = None,
    ) -> None:
        super().__init__(bucket, spec, theta_end, theta_start=theta_start, z_range=z_range,
                         settings=settings)
        normals, offsets = self._half_planes
        self._normals = torch.as_tensor(normals)
        self._offsets = torch.as_tensor(offsets)
        self._points_t = torch.as_tensor(self._points)
        self.control = control or ControlSettings()

    # -- smooth sweep, batched, in torch ----------------------------------------------------------

    def soft_fill(self, W: torch.Tensor, U: torch.Tensor) -> torch.Tensor:
        """Smooth swept fill fraction (b,) for soil weights W (b, rows*levels), actions U (b, 3)."""
        st = self.settings
        t = torch.linspace(0.0, 1.0, st.n_poses, dtype=U.dtype)
        u1 = U[:, 0].clamp_min(0.0)
        u3 = torch.maximum(U[:, 2], -u1)
        A = (torch.sqrt(u1 + 1e-12) + torch.sqrt(u1 + u3 + 1e-12)) ** 2
        B = -2.0 * torch.sqrt(A * u1 + 1e-12)
        cx = U[:, 1:2] * t[None, :]  # (b, T)
        cz = A[:, None] * t[None, :] ** 2 + B[:, None] * t[None, :]
        th = self.theta_start + (self.theta_end - self.theta_start) * t  # (T,)
        c, s = torch.cos(th), torch.sin(th)
        keep = (W > 0).any(dim=0)  # cells holding soil in some map of the batch
        W = W[:, keep]
        px = self._points_t[keep, 0]
        pz = self._points_t[keep, 1]
        dx = px[None, None, :] - cx[:, :, None]  # (b, T, P)
        dz = pz[None, None, :] - cz[:, :, None]
        xb = c[None, :, None] * dx + s[None, :, None] * dz
        zb = -s[None, :, None] * dx + c[None, :, None] * dz
        n = self._normals
        sd_edges = xb[..., None] * n[:, 0] + zb[..., None] * n[:, 1] - self._offsets  # (b,T,P,E)
        sd = sd_edges.amax(dim=-1)  # signed distance to the convex interior (b, T, P)
        sd_union = sd.amin(dim=1)  # to the union of the poses (b, P)
        occ = torch.sigmoid(-sd_union / st.tau)
        vol = (W * occ).sum(dim=1) * self.spec.cell_x
        return vol / self.bucket.struck_capacity

    def _refine(self, W: np.ndarray, y_d: float, bounds: np.ndarray,
                starts: np.ndarray) -> list[ScoopResult]:
        cs = replace(self.control, max_iter=self.settings.refine_iter)
        return optimise_scoop(_HeuristicModel(self), W, y_d, bounds, settings=cs, starts=starts)


class _HeuristicModel:
    """Adapter giving the heuristic the model interface of :func:`optimise_scoop`.

    Its "soil state" is the soil-weight vector of :meth:`SweptVolumeHeuristic.soil_weights`; its
    prediction is deterministic (zero variance).
    """

    def __init__(self, heuristic: SweptVolumeHeuristic) -> None:
        self.h = heuristic
        self.n_soil = heuristic.n_weights

    def latent(self, X: torch.Tensor) -> Any:
        W, U = X[:, : self.n_soil], X[:, self.n_soil :]
        a = self.h.soft_fill(W, U)
        zero = torch.zeros_like(a)
        return _Moments(a=a, c2=zero, mu=zero - 80.0, s2=zero)


@dataclass(frozen=True)
class _Moments:
    a: torch.Tensor
    c2: torch.Tensor
    mu: torch.Tensor
    s2: torch.Tensor

    @property
    def variance(self) -> torch.Tensor:
        """The predictive variance c2 + exp(mu + s2/2) (nil: the heuristic is deterministic)."""
        return self.c2 + torch.exp(self.mu + 0.5 * self.s2)


__all__ = [
    "DECISION_RULES",
    "HeuristicDecision",
    "HeuristicDragOption",
    "HeuristicSettings",
    "SweptVolumeHeuristic",
]
