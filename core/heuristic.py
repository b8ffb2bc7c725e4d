"""The baseline heuristic of Singh & Simmons (1992) in numpy: fill = soil volume swept.

This module is the whole heuristic controller except the smooth (torch) refinement, which lives in
:mod:`bucketfill.models.heuristic`; it imports only numpy and :mod:`bucketfill.core`, so the edge
client's local fallback runs without torch.

**Fill prediction.** The predicted fill factor of a scoop ``u`` is the volume of soil that the
bucket interior (the region below its struck line) sweeps through along the scoop trajectory,
divided by the struck capacity. The soil is what the depth map shows: each map cell is a column
of soil from below up to the observed surface height (Homma et al.'s grid model of the soil).
The dig plane is discretised into (map row x) × (height level z) cells of ``Δx × Δz``
(``Δz = Δx``). The *soil weight* of a cell is the soil cross-section it holds across the bucket
width, ``W[r, k] = Σ_c φ(h(x_r, y_c), z_k) · Δy · Δz`` over the map columns within the bucket width,
where ``φ`` is the share of the level cell ``[z_k − Δz/2, z_k + Δz/2]`` below the surface
(``HeuristicSettings.partial_levels``; otherwise 1 when ``z_k < h``, else 0); the swept volume is
``Δx Σ W[r, k] · occ(x_r, z_k)`` with ``occ`` whether any pose of the trajectory holds the cell
centre inside the interior (hard containment, exact for the grid).

**The soil model of a drag** (:meth:`SweptVolumeHeuristic.predict_drag`): the depth map after
dragging ``v`` forward at constant depth, in the bucket frame (the map moves backward by ``v``).
Per map column within the bucket width, in sub-steps ``s <= Δx``:

1. *Cut.* The soil above the cutting edge's height ``z_e`` in the strip ``[x_e, x_e + s)`` just
   ahead of the cutting edge ``x_e`` (the first front row, so ``s · max(0, h − z_e)``, m²) is
   swept in; the rows ahead move back by ``s`` (exact cell averages of the piecewise-constant
   surface; the row beyond the map's far end repeats the last row). Columns outside the bucket
   width only move back.
2. *Entry.* The swept soil enters the bucket and settles level from below (water-filling of the
   interior rows, each capped by the interior's upper boundary, the struck line); what finds no
   room (the bucket full to its struck line) piles on the first row ahead of the cutting edge.
3. *Resettling* (after each drag step): Homma et al.'s rule on the map grid: wherever the height
   difference of two 4-neighbouring cells exceeds ``tan(repose) · spacing``, a fixed share
   ``relax_rate`` of the excess moves from the higher to the lower cell, pass after pass, until no
   difference exceeds its threshold by more than ``relax_tol``. The bucket's interior cells are
   walls. Deterministic.

Every rule moves soil between cells, so the soil in the map (above the cutting-edge height) plus
the soil in the bucket changes only by what enters at the far end (``v`` times the last row's
height over ``z_e``) and by hollows below ``z_e`` that pass under the bucket. The heuristic counts
only the part of the interior that the map shows (here from ``x_min``), in prediction and in
entry alike.

**The decision** (:meth:`SweptVolumeHeuristic.decide`, METHOD §3–4): with the same comparison as
the GP controllers, ``C_now = min_u (ŷ(map, u) − y_d)²`` against ``C_v = min_u (ŷ(map_v, u) −
y_d)²`` for every allowed drag length ``v ∈ {d, 2d, …, n d <= L}``, ``map_v`` the soil model's
map after ``v`` (one step ``d`` at a time). Drag one step ``d`` when ``min_v C_v < C_now``, else
scoop with the ``u`` of ``C_now``. The heuristic is deterministic (zero variance). The minimum over
``u`` is taken exactly over a grid of candidate actions (one matrix product with precomputed
occupancies). ``HeuristicSettings.decision = "greedy"`` keeps the earlier rule: scoop once some
scoop is predicted within ``tolerance`` of the target, or when the stroke is spent.

Units: metres, radians; fill factor as a fraction; soil cross-sections in m², volumes in m³.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from typing import Any, Literal

import numpy as np

from bucketfill.core.decision import ScoopResult, decision_log, drag_option
from bucketfill.core.errors import InputError
from bucketfill.core.geometry import BucketGeometry, DepthMapSpec, scoop_trajectory
from bucketfill.core.limits import check_bounds, check_target, drag_options

DecisionRule = Literal["transition", "greedy"]
DECISION_RULES: tuple[str, ...] = ("transition", "greedy")


@dataclass(frozen=True)
class HeuristicSettings:
    """Numerical settings of the heuristic (one place for every count and tolerance)."""

    n_poses: int = 16
    """Poses sampled along the scoop trajectory."""
    tau: float = 0.002
    """Width (m) of the smooth occupancy used for gradients (the torch refinement)."""
    candidate_grid: int = 9
    """Candidate actions per axis of the box (candidate_grid³), scored exactly in one product
    with precomputed occupancies; the best starts the smooth optimiser when ``refine``."""
    refine: bool = False
    """Refine the best candidate with the projected-Newton optimiser on the smooth sweep (needs
    :class:`bucketfill.models.heuristic.SweptVolumeHeuristic` and torch; off by default: the
    smooth sweep costs about a second per call on two cores, and the candidate grid resolves the
    fill to a few per cent)."""
    refine_iter: int = 6
    decision: DecisionRule = "transition"
    """``"transition"``: scoop-or-drag by comparing the cost of scooping now with the cost after
    each drag option (METHOD §3); ``"greedy"``: scoop once some scoop is predicted within
    ``tolerance`` of the target."""
    tolerance: float = 0.03
    """The greedy rule scoops once some scoop is predicted within this (fraction) of the target."""
    partial_levels: bool = True
    """Soil weights count the share of each level cell below the surface (exact column
    integrals); False counts whole level cells whose centre lies below it (coarser, in steps of
    ``Δz``)."""
    repose_deg: float = 33.0
    """Angle of repose of the soil (degrees; a soil property, measured on the rig)."""
    relax_rate: float = 0.25
    """Share of a pair's excess height difference moved per resettling pass (<= 0.25 keeps a
    cell from giving away more than its excess to four neighbours at once)."""
    relax_tol: float = 1e-4
    """Resettling stops once no height difference exceeds its threshold by more (m)."""
    relax_passes: int = 500
    """Resettling passes at most, per drag step."""

    def __post_init__(self) -> None:
        for name in ("n_poses", "candidate_grid", "refine_iter", "relax_passes"):
            v = getattr(self, name)
            if isinstance(v, bool) or not isinstance(v, int) or v < 1:
                raise InputError(f"{name} must be an integer >= 1, got {v!r}", field=name)
        if self.n_poses < 2:
            raise InputError("n_poses must be >= 2", field="n_poses")
        for name in ("tau", "tolerance", "relax_tol"):
            v = getattr(self, name)
            if not _finite(v) or v <= 0:
                raise InputError(f"{name} must be a finite number > 0, got {v!r}", field=name)
        if not _finite(self.repose_deg) or not 0 < self.repose_deg < 90:
            raise InputError(f"repose_deg must be in (0, 90), got {self.repose_deg!r}",
                             field="repose_deg")
        if not _finite(self.relax_rate) or not 0 < self.relax_rate <= 0.5:
            raise InputError(f"relax_rate must be in (0, 0.5], got {self.relax_rate!r}",
                             field="relax_rate")
        if self.decision not in DECISION_RULES:
            raise InputError(f"decision must be one of {DECISION_RULES}, got {self.decision!r}",
                             field="decision")


@dataclass(frozen=True)
class HeuristicDragOption:
    """The cost of dragging ``length`` (m) more and then scooping the best candidate."""

    length: float
    cost: float
    predicted_fill: float
    """The fill factor of that scoop (fraction)."""


@dataclass(frozen=True)
class HeuristicDecision:
    """What :meth:`SweptVolumeHeuristic.decide` decided: ``"scoop"`` with ``scoop.action``, or
    ``"drag"`` one step ``drag_step`` (m); ``scoop`` is the best scoop now and ``scoop_cost`` its
    cost; ``drag_options`` the costs after each drag length (empty under the greedy rule);
    ``rule`` the decision rule."""

    decision: Literal["scoop", "drag"]
    scoop: ScoopResult
    scoop_cost: float
    drag_step: float
    drag_options: list[HeuristicDragOption] = field(default_factory=list)
    rule: str = "transition"

    def to_log(self, controller: str = "heuristic", **extra: Any) -> dict[str, Any]:
        """The decision record of every controller (:func:`bucketfill.core.decision.
        decision_log`; deterministic: no variance), plus ``rule``, ``drag_step``, the predicted
        fill after each drag option (``drag_predicted_fill``) and ``extra``."""
        return decision_log(
            controller=controller, decision=self.decision, action=self.scoop.action,
            predicted_fill=self.scoop.mean, predicted_var=None, scoop_cost=self.scoop_cost,
            status=self.scoop.status, iterations=self.scoop.iterations,
            drag_options=[drag_option(o.length, o.cost) for o in self.drag_options],
            rule=self.rule, drag_step=self.drag_step,
            drag_predicted_fill=[o.predicted_fill for o in self.drag_options], **extra)


def _finite(v: Any) -> bool:
    return (not isinstance(v, bool) and isinstance(v, int | float | np.integer | np.floating)
            and math.isfinite(float(v)))


def _signed_area(poly: np.ndarray) -> float:
    x, z = poly[:, 0], poly[:, 1]
    return 0.5 * float(np.dot(x, np.roll(z, -1)) - np.dot(z, np.roll(x, -1)))


def _is_convex(poly: np.ndarray) -> bool:
    e = np.roll(poly, -1, axis=0) - poly
    cross = e[:, 0] * np.roll(e, -1, axis=0)[:, 1] - e[:, 1] * np.roll(e, -1, axis=0)[:, 0]
    return bool(np.all(cross >= -1e-12))


def _envelopes(poly: np.ndarray, xs: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Lowest and highest z (m,) of the closed polygon ``poly`` (n, 2) at each x of ``xs``
    (m,); NaN where the vertical line misses it."""
    p1, p2 = poly, np.roll(poly, -1, axis=0)
    x1, z1, x2, z2 = p1[:, 0], p1[:, 1], p2[:, 0], p2[:, 1]
    span = np.abs(x2 - x1)
    on = ((xs[:, None] >= np.minimum(x1, x2)) & (xs[:, None] <= np.maximum(x1, x2))
          & (span > 0))
    t = (xs[:, None] - x1) / np.where(span > 0, x2 - x1, 1.0)
    z = z1 + t * (z2 - z1)
    lo = np.where(on, z, np.inf).min(axis=1)
    hi = np.where(on, z, -np.inf).max(axis=1)
    miss = ~on.any(axis=1)
    return np.where(miss, np.nan, lo), np.where(miss, np.nan, hi)


class SweptVolumeHeuristic:
    """Volume-swept fill prediction from a depth map (rows, cols) and a scoop action u (3,),
    the soil model of a drag, and the scoop-or-drag decision (see the module docstring).

    ``bucket`` and ``spec`` are the rig's bucket and depth-map grid; the scoop rotates from
    ``theta_start`` to ``theta_end`` (rad); ``z_range`` (m) the height levels of the dig-plane
    grid (default: the bucket's reach plus 0.1 m either side of its centre).
    """

    supports_refine = False
    """Whether :attr:`HeuristicSettings.refine` is available (the torch subclass)."""

    def __init__(
        self,
        bucket: BucketGeometry,
        spec: DepthMapSpec,
        theta_end: float,
        theta_start: float = 0.0,
        z_range: tuple[float, float] | None = None,
        settings: HeuristicSettings | None = None,
    ) -> None:
        if not isinstance(bucket, BucketGeometry):
            raise InputError("bucket must be a BucketGeometry", field="bucket")
        if not isinstance(spec, DepthMapSpec):
            raise InputError("spec must be a DepthMapSpec", field="spec")
        self.bucket = bucket
        self.spec = spec
        self.theta_start = float(theta_start)
        self.theta_end = float(theta_end)
        self.settings = settings or HeuristicSettings()
        if not isinstance(self.settings, HeuristicSettings):
            raise InputError("settings must be a HeuristicSettings", field="settings")
        if self.settings.refine and not self.supports_refine:
            raise InputError("refine needs the torch heuristic "
                             "(bucketfill.models.heuristic.SweptVolumeHeuristic)", field="refine")
        prof = bucket.profile
        radius = float(np.sqrt((prof**2).sum(axis=1)).max())
        lo, hi = z_range if z_range is not None else (-radius - 0.1, radius + 0.1)
        self.dz = spec.cell_x
        self.z = np.arange(lo + 0.5 * self.dz, hi, self.dz)
        self.x = spec.x_centres()
        y = spec.y_centres()
        self.in_width = np.abs(y) <= 0.5 * bucket.width
        # convex interior as half-planes n·p <= c (counter-clockwise vertices)
        poly = prof if _signed_area(prof) > 0 else prof[::-1]
        if not _is_convex(poly):
            raise InputError("the heuristic needs a convex bucket interior", field="bucket")
        edges = np.roll(poly, -1, axis=0) - poly
        normals = np.stack([edges[:, 1], -edges[:, 0]], axis=1)
        normals /= np.linalg.norm(normals, axis=1, keepdims=True)
        self._half_planes = (normals, (normals * poly).sum(axis=1))
        xx, zz = np.meshgrid(self.x, self.z, indexing="ij")
        self._points = np.stack([xx.ravel(), zz.ravel()], axis=1)  # (R*K, 2)
        self._cache: dict[tuple[float, ...], tuple[np.ndarray, np.ndarray]] = {}
        # the drag's soil model: rows inside the bucket (its contents) and ahead of the edge
        x_e, z_e = (float(v) for v in bucket.cutting_edge)
        low, top = _envelopes(prof, self.x)
        self._edge = (x_e, z_e)
        self._front = self.x >= x_e
        self._interior = (self.x < x_e) & np.isfinite(low)
        self._floor = np.where(self._interior, low, np.nan)
        self._top = np.where(self._interior, np.maximum(top, low), np.nan)
        front_rows = np.nonzero(self._front)[0]
        self._r_e = int(front_rows[0]) if front_rows.size else spec.rows
        walls = np.zeros(spec.shape, dtype=bool)
        walls[np.ix_(self.x < x_e, self.in_width)] = True
        self._walls = walls

    # -- soil -------------------------------------------------------------------------------

    @property
    def n_weights(self) -> int:
        return self.x.size * self.z.size

    def _maps(self, maps: Any) -> np.ndarray:
        m = np.asarray(maps, dtype=np.float64)
        if m.ndim == 2:
            m = m[None]
        if m.ndim != 3 or m.shape[1:] != self.spec.shape:
            raise InputError(
                f"depth maps must have shape (b, {self.spec.rows}, {self.spec.cols}),"
                f" got {m.shape}",
                field="depth_map",
            )
        if not np.all(np.isfinite(m)):
            raise InputError("depth map contains NaN or infinite values", field="depth_map")
        return m

    def soil_weights(self, maps: Any) -> np.ndarray:
        """Soil cross-section per dig-plane cell (b, rows*levels), m², from maps (b, rows, cols)."""
        m = self._maps(maps)
        h = m[:, :, self.in_width]  # (b, R, C')
        if self.settings.partial_levels:
            share = np.clip((h[:, :, None, :] - self.z[None, None, :, None]) / self.dz + 0.5,
                            0.0, 1.0)  # (b, R, K, C')
            W = share.sum(axis=-1) * self.spec.cell_y * self.dz
        else:
            below = self.z[None, None, :, None] < h[:, :, None, :]
            W = below.sum(axis=-1) * self.spec.cell_y * self.dz
        return np.asarray(W.reshape(m.shape[0], -1))

    # -- exact (hard) sweep -----------------------------------------------------------------

    def swept_volume(self, depth_map: Any, u: Any) -> float:
        """Soil volume (m³) swept by the interior along ``u`` (hard containment on the grid)."""
        W = self.soil_weights(depth_map)[0]
        occ = self._occupancy(self._points, np.asarray(u, dtype=float))
        return float((W * occ).sum() * self.spec.cell_x)

    def predict(self, depth_map: Any, u: Any) -> float:
        """Predicted fill factor (fraction) of scoop ``u`` from ``depth_map`` (hard sweep)."""
        return self.swept_volume(depth_map, u) / self.bucket.struck_capacity

    def _occupancy(self, points: np.ndarray, u: np.ndarray) -> np.ndarray:
        """Hard occupancy (P,) of dig-plane ``points`` (P, 2) swept along action ``u``."""
        traj = scoop_trajectory(
            u, (0.0, 0.0), self.theta_start, self.theta_end, n=self.settings.n_poses
        )
        occ = np.zeros(len(points), dtype=bool)
        for xk, zk, tk in zip(traj.x, traj.z, traj.theta, strict=True):
            c, s = math.cos(tk), math.sin(tk)
            dx, dz = points[:, 0] - xk, points[:, 1] - zk
            occ |= self.bucket.contains(c * dx + s * dz, -s * dx + c * dz)
        return occ

    def candidates(self, bounds: Any) -> tuple[np.ndarray, np.ndarray]:
        """Candidate actions (n, 3) on a grid over ``bounds`` and their occupancies (n, P)."""
        key = tuple(np.round(np.asarray(bounds, dtype=float).ravel(), 12))
        if key not in self._cache:
            g = self.settings.candidate_grid
            axes = [np.linspace(lo, hi, g) for lo, hi in np.asarray(bounds, dtype=float)]
            grid = np.stack(np.meshgrid(*axes, indexing="ij"), -1).reshape(-1, 3)
            occ = np.stack([self._occupancy(self._points, u) for u in grid]).astype(np.float64)
            self._cache[key] = (grid, occ)
        return self._cache[key]

    # -- the scoop ---------------------------------------------------------------------------

    def optimise_scoop(self, depth_maps: Any, y_d: float, bounds: Any) -> list[ScoopResult]:
        """The scoop minimising ``(ŷ − y_d)²`` for each map (b, rows, cols) (or one (rows, cols)).

        Every candidate action of a grid over the box is scored exactly (one matrix product
        with the precomputed occupancies); with ``settings.refine`` the best one starts the
        projected-Newton optimiser on the smooth sweep (the torch subclass).
        """
        y_d = check_target(y_d)
        bounds = check_bounds(bounds)
        W = self.soil_weights(depth_maps)
        grid, occ = self.candidates(bounds)
        pred = (W @ occ.T) * self.spec.cell_x / self.bucket.struck_capacity  # (b, n)
        best = np.argmin((pred - y_d) ** 2, axis=1)
        if self.settings.refine:
            return self._refine(W, y_d, bounds, grid[best][:, None, :])
        return [
            ScoopResult(action=grid[k].copy(), mean=float(pred[i, k]), var=0.0,
                           cost=float((pred[i, k] - y_d) ** 2), status="converged",
                           iterations=0)
            for i, k in enumerate(best)
        ]

    def _refine(self, W: np.ndarray, y_d: float, bounds: np.ndarray,
                starts: np.ndarray) -> list[ScoopResult]:
        raise InputError("refine needs the torch heuristic", field="refine")

    # -- the soil model of a drag -------------------------------------------------------------

    def bucket_content(self, depth_map: Any) -> np.ndarray:
        """Soil cross-section (m²) in the bucket per map column within the bucket width (C',):
        ``Σ_r clip(h − floor, 0, top − floor) Δx`` over the interior rows the map shows."""
        m = self._maps(depth_map)[0]
        rows = self._interior
        h = m[np.ix_(rows, self.in_width)]
        fl = self._floor[rows][:, None]
        tp = self._top[rows][:, None]
        return np.asarray(np.clip(h - fl, 0.0, tp - fl).sum(axis=0) * self.spec.cell_x)

    def predict_drag(self, depth_map: Any, length: float, step: float | None = None) -> np.ndarray:
        """The depth map (rows, cols) predicted after dragging ``length`` (m) forward at constant
        depth: cut, entry and overflow in sub-steps of at most one cell, resettling after each
        step of ``step`` (m; default one step of ``length``). See the module docstring."""
        m = self._maps(depth_map)
        if m.shape[0] != 1:
            raise InputError("predict_drag takes one depth map", field="depth_map")
        v = float(length)
        if not math.isfinite(v) or v < 0:
            raise InputError(f"drag length must be finite and >= 0, got {length}", field="length")
        d = v if step is None else float(step)
        if v > 0 and (not math.isfinite(d) or d <= 0):
            raise InputError(f"drag step must be > 0, got {step}", field="step")
        h = m[0].copy()
        done = 0.0
        while v - done > 1e-12:
            s = min(d, v - done)
            self._drag_step(h, s)
            done += s
        return h

    def drag_sequence(self, depth_map: Any, step: float, n: int) -> np.ndarray:
        """The predicted maps (n, rows, cols) after dragging ``step``, ``2 step``, …,
        ``n step`` (m), one step at a time (each resettled)."""
        h = self._maps(depth_map)[0].copy()
        d = float(step)
        if not math.isfinite(d) or d <= 0:
            raise InputError(f"drag step must be > 0, got {step}", field="step")
        out = np.empty((int(n), *self.spec.shape))
        for i in range(int(n)):
            self._drag_step(h, d)
            out[i] = h
        return out

    def _drag_step(self, h: np.ndarray, length: float) -> None:
        """One drag step of ``length`` (m) on the map ``h`` (rows, cols), in place."""
        dx = self.spec.cell_x
        n_sub = max(1, math.ceil(length / dx - 1e-9))
        s = length / n_sub
        for _ in range(n_sub):
            self._sub_step(h, s)
        self._resettle(h)

    def _sub_step(self, h: np.ndarray, s: float) -> None:
        """Cut, move back by ``s`` <= Δx (m), enter the bucket or overflow; ``h`` in place."""
        dx = self.spec.cell_x
        f = s / dx
        w = self.in_width
        r_e = self._r_e
        z_e = self._edge[1]
        if r_e >= self.spec.rows:
            return
        cut = s * np.maximum(h[r_e, w] - z_e, 0.0)  # (C',) m²
        # the map moves back by s: in-width columns ahead of the edge, every row elsewhere
        ahead = h[r_e:, w]
        h[r_e:, w] = (1.0 - f) * ahead + f * np.vstack([ahead[1:], ahead[-1:]])
        out = h[:, ~w]
        h[:, ~w] = (1.0 - f) * out + f * np.vstack([out[1:], out[-1:]])
        rows = self._interior
        if not rows.any():
            h[r_e, w] += cut / dx
            return
        g = h[np.ix_(rows, w)]
        added = _water_fill(g, self._top[rows], cut / dx)  # (R', C') height per row
        h[np.ix_(rows, w)] = g + added
        overflow = cut - added.sum(axis=0) * dx
        h[r_e, w] += np.maximum(overflow, 0.0) / dx

    def _resettle(self, h: np.ndarray) -> int:
        """Homma et al.'s resettling on the map ``h`` (in place); returns the passes run."""
        st = self.settings
        tan = math.tan(math.radians(st.repose_deg))
        tx = tan * self.spec.cell_x
        ty = tan * self.spec.cell_y
        walls = self._walls
        free_x = ~(walls[1:, :] | walls[:-1, :])
        free_y = ~(walls[:, 1:] | walls[:, :-1])
        for k in range(st.relax_passes):
            d = h[1:, :] - h[:-1, :]
            e = np.where(free_x, np.abs(d) - tx, 0.0)
            mx = float(e.max())
            if mx > 0:
                flow = np.copysign(st.relax_rate * np.maximum(e, 0.0), d)
                h[:-1, :] += flow
                h[1:, :] -= flow
            d = h[:, 1:] - h[:, :-1]
            e = np.where(free_y, np.abs(d) - ty, 0.0)
            my = float(e.max())
            if my > 0:
                flow = np.copysign(st.relax_rate * np.maximum(e, 0.0), d)
                h[:, :-1] += flow
                h[:, 1:] -= flow
            if max(mx, my) <= st.relax_tol:
                return k + 1
        return st.relax_passes

    # -- the decision ------------------------------------------------------------------------

    def decide(
        self, depth_map: Any, y_d: float, remaining_stroke: float, drag_step: float, bounds: Any
    ) -> HeuristicDecision:
        """Scoop now or drag one step ``drag_step`` (m), by ``settings.decision`` (see the module
        docstring); ``remaining_stroke`` is L (m), ``bounds`` the scoop box (3, 2) (m)."""
        rule = self.settings.decision
        if rule == "greedy":
            best = self.optimise_scoop(depth_map, y_d, bounds)[0]
            reachable = abs(best.mean - y_d) <= self.settings.tolerance
            spent = remaining_stroke < drag_step
            g: Literal["scoop", "drag"] = "scoop" if reachable or spent else "drag"
            return HeuristicDecision(g, best, best.cost, float(drag_step), [], rule)
        lengths = drag_options(remaining_stroke, drag_step)
        m = self._maps(depth_map)
        if m.shape[0] != 1:
            raise InputError("decide takes one depth map", field="depth_map")
        maps = np.concatenate([m, self.drag_sequence(m[0], drag_step, lengths.size)])
        res = self.optimise_scoop(maps, y_d, bounds)
        now = res[0]
        options = [HeuristicDragOption(float(v), r.cost, r.mean)
                   for v, r in zip(lengths, res[1:], strict=True)]
        best_drag = min((o.cost for o in options), default=math.inf)
        decision: Literal["scoop", "drag"] = "drag" if best_drag < now.cost else "scoop"
        return HeuristicDecision(decision, now, now.cost, float(drag_step), options, rule)


def _water_fill(g: np.ndarray, top: np.ndarray, volume: np.ndarray) -> np.ndarray:
    """Raise the surface ``g`` (R, C) level from below, each row capped at ``top`` (R,), by a
    height-sum ``volume`` (C,) per column (m, i.e. area / Δx); returns the rise (R, C).

    The level per column is found by bisection on the piecewise-linear added volume; the rise
    never exceeds ``volume`` (the remainder is what found no room)."""
    cap = np.maximum(top[:, None] - g, 0.0)  # room per cell (R, C)
    lo = g.min(axis=0)
    hi = np.maximum(top.max(), g.max(axis=0))
    for _ in range(64):
        mid = 0.5 * (lo + hi)
        added = np.clip(mid[None, :] - g, 0.0, cap).sum(axis=0)
        over = added > volume
        hi = np.where(over, mid, hi)
        lo = np.where(over, lo, mid)
    return np.asarray(np.clip(lo[None, :] - g, 0.0, cap))


__all__ = [
    "DECISION_RULES",
    "HeuristicDecision",
    "HeuristicDragOption",
    "HeuristicSettings",
    "ScoopResult",
    "SweptVolumeHeuristic",
    "check_bounds",
    "check_target",
    "drag_options",
]
