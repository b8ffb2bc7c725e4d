"""The soil-bucket world: a height-field soil bin, a bucket, a depth camera and a wrist sensor.

State: the bed is a height field ``h`` (nx, ny) of soil-surface heights above the bin floor (m)
on square cells of ``params.cell``; the bucket holds a soil volume ``v_in`` (m^3), uniform over
its width, that moves with it. World frame: x forward along the bin from its back wall, y across
(centre line y = 0, the bucket's centre plane), z up from the bin floor.

Rules (each conserves ``sum(h) * cell^2 + v_in`` exactly, up to floating point):

1. **Cutting.** Wherever the bucket's outline reaches below the bed inside its width, the soil
   above its lower boundary is removed from those columns. Below the floor (from the heel
   forward) that soil is *cut*; below the back (behind the heel) it is pushed backward into the
   first column behind the bucket (the heel ploughs).
2. **Entry and surcharge.** While dragging, a fraction of the cut soil slides up the floor into
   the bucket: ``entry_rate * (1 - v_in / (drag_fill_limit * capacity))`` clipped to [0, 1],
   times ``1 + entry_noise * N(0, 1)`` per sub-step. The rest is piled in front of the cutting
   edge (the surcharge), in the same row across the width; the next advance cuts it again. While
   penetrating, ``penetrate_entry`` of the displaced soil stays inside. During the scoop, the
   opening turns up and a fraction ``scoop_retention`` (random per scoop) of what the floor
   sweeps stays in; the rest joins the surcharge.
3. **Relaxation.** Repeated passes over a window around the bucket move soil from a cell to each
   4-neighbour wherever the height difference exceeds ``tan(phi_cell) * cell``; per-cell repose
   thresholds ``phi_cell`` are drawn uniformly in ``repose_deg ± repose_spread_deg`` and the
   moved fraction ``relax_rate * U(0.5, 1)`` is random per cell and pass, so avalanches are
   seeded but not deterministic across seeds. Cells under the bucket are walls (no flow). So the
   surcharge spills forward and around the bucket's sides, and the trench walls collapse.
4. **Collapse over the edge.** While the bucket curls, the surcharge loses its support: soil in
   the row in front of the cutting edge standing higher than the edge (plus one repose step)
   falls into the bucket at ``collapse_rate * m`` per pass, where the mobility ``m`` is
   log-normal (sd ``collapse_mobility_sd``) per scoop. A tall pile thus gives a large, random
   catch; a low one gives little.
5. **Scoop kinematics.** The bucket rotates from 0 to ``theta_end`` at constant angular velocity
   about its centre while the centre follows the parabola ``u`` (core.geometry.scoop_trajectory).
6. **Spill.** Lifted, the bucket holds the interior below its lower lip plus a heap of random
   angle ``N(heap_deg, heap_sd_deg)`` (clipped to ±2.5 sd) over the opening; the rest spills in
   front of the edge onto the bed. Then the bed settles.

The fill factor is ``v_in / capacity`` (fraction). Commands out of the workspace or colliding
with the bin raise :class:`~bucketfill.core.errors.WorldError` and leave the world unchanged.
"""

from __future__ import annotations

import copy as _copy
import math

import numpy as np

from bucketfill.core.errors import InputError, WorldError
from bucketfill.core.geometry import (
    BucketPose,
    clip_below,
    polygon_area,
    rotate_profile,
    scoop_trajectory,
)
from bucketfill.sim.camera import SimCamera
from bucketfill.sim.force import WristForceSensor
from bucketfill.sim.params import WorldParams

FREE = "free"
DRAGGING = "dragging"
SCOOPED = "scooped"


def _finite_scalar(value: object, field: str) -> float:
    try:
        v = float(value)  # type: ignore[arg-type]
    except (TypeError, ValueError) as exc:
        raise InputError(f"{field} must be a number, got {value!r}", field=field) from exc
    if not math.isfinite(v):
        raise InputError(f"{field} must be finite, got {v}", field=field)
    return v


def _lower_envelope(poly: np.ndarray, xs: np.ndarray) -> np.ndarray:
    """Lowest z of the closed polygon ``poly`` (n, 2) at each x of ``xs`` (m,); inf outside."""
    p1 = poly
    p2 = np.roll(poly, -1, axis=0)
    x1, z1, x2, z2 = p1[:, 0], p1[:, 1], p2[:, 0], p2[:, 1]
    lo = np.minimum(x1, x2)
    hi = np.maximum(x1, x2)
    span = hi - lo
    safe = np.where(span > 0, x2 - x1, 1.0)
    t = (xs[:, None] - x1) / safe
    z = z1 + t * (z2 - z1)
    inside = (xs[:, None] >= lo) & (xs[:, None] <= hi) & (span > 0)
    return np.where(inside, z, np.inf).min(axis=1)


class World:
    """The simulated soil bin with its bucket, camera (``camera``) and wrist sensor.

    ``seed`` fixes everything random: the initial roughness, the per-cell repose thresholds, the
    avalanches, the entry noise, the heap angles (one stream), the camera noise and the force
    noise (their own streams, so observing never changes the soil).
    """

    def __init__(self, seed: int = 0, params: WorldParams | None = None) -> None:
        if isinstance(seed, bool) or not isinstance(seed, int | np.integer) or seed < 0:
            raise InputError(f"seed must be a non-negative integer, got {seed!r}", field="seed")
        self.params = params if params is not None else WorldParams()
        if not isinstance(self.params, WorldParams):
            raise InputError("params must be a WorldParams", field="params")
        p = self.params
        self.seed = int(seed)
        phys, cam, force = np.random.SeedSequence(self.seed).spawn(3)
        self.rng = np.random.default_rng(phys)
        self.nx = round(p.bin_length / p.cell)
        self.ny = round(p.bin_width / p.cell)
        self.xc = (np.arange(self.nx) + 0.5) * p.cell
        self.yc = -p.bin_width / 2 + (np.arange(self.ny) + 0.5) * p.cell
        strip = np.nonzero(np.abs(self.yc) < p.bucket.width / 2)[0]
        self.j0, self.j1 = int(strip[0]), int(strip[-1]) + 1
        # initial bed: flat with smoothed roughness, then settled everywhere
        noise = self.rng.normal(size=(self.nx + 2, self.ny + 2)) * p.roughness * 3.0
        smooth = sum(noise[a:a + self.nx, b:b + self.ny] for a in range(3) for b in range(3)) / 9
        self.h = p.soil_depth + smooth
        phi = np.radians(p.repose_deg + p.repose_spread_deg * (2 * self.rng.random(
            (self.nx, self.ny)) - 1))
        self.tan_thr = np.tan(phi)
        self.v_in = 0.0
        self.phase = FREE
        self.drag_depth = 0.0
        self.drag_force = 0.0
        self._edge = p.bucket.cutting_edge
        lowest = float(p.bucket.profile[:, 1].min())
        self.x = p.x_start
        self.z = float(self.h.max()) + p.clearance - lowest
        self.theta = 0.0
        self._edge_x0 = self.x + float(self._edge[0])
        self._dirty: list[int] | None = None  # [i0, i1, j0, j1] of cells touched
        self._relax(0, self.nx, 0, self.ny, None, p.relax_passes_settle)
        self._dirty = None
        self._plates = self._plate_points()
        self.camera = SimCamera(p.camera, self._scene_points, np.random.default_rng(cam))
        self.force_sensor = WristForceSensor(p.force, np.random.default_rng(force))

    # ------------------------------------------------------------------ queries
    def bucket_pose(self) -> BucketPose:
        """The bucket's pose: centre (x, y=0, z) in the world frame (m) and rotation (rad)."""
        return BucketPose(x=self.x, z=self.z, theta=self.theta, y=0.0)

    def fill_factor(self) -> float:
        """Soil volume held over struck capacity (fraction; mass / (density * capacity))."""
        return self.v_in / self.params.struck_capacity

    def soil_mass(self) -> float:
        """Mass of soil in the bucket (kg)."""
        return self.v_in * self.params.density

    def bed_volume(self) -> float:
        """Soil volume in the bin (m^3)."""
        return float(self.h.sum()) * self.params.cell**2

    def total_volume(self) -> float:
        """Soil volume in the bin plus in the bucket (m^3); conserved by every command."""
        return self.bed_volume() + self.v_in

    def heights(self) -> np.ndarray:
        """A copy of the bed height field (nx, ny) (m above the bin floor)."""
        return self.h.copy()

    def cutting_edge_x(self) -> float:
        """World x of the cutting edge (m)."""
        return self.x + float(rotate_profile(self._edge[None, :], self.theta)[0, 0])

    def remaining_stroke(self) -> float:
        """How far (m) the cutting edge may still drag forward in the workspace (L of [2.1])."""
        if self.phase == SCOOPED:
            return 0.0
        end = self._edge_x0 + self.params.stroke
        return max(0.0, end - self.cutting_edge_x())

    def wrist_force(self) -> np.ndarray:
        """A tared F/T reading (6,) [Fx, Fy, Fz (N), Tx, Ty, Tz (N m)] with sensor noise."""
        return self.force_sensor.read(self.soil_mass(), self.drag_force)

    def tare(self) -> None:
        """Zero the wrist sensor at the current load (do it with the empty bucket in the air)."""
        self.force_sensor.tare(self.soil_mass(), self.drag_force)

    def copy(self) -> World:
        """An independent deep copy (same state and the same random streams' positions)."""
        return _copy.deepcopy(self)

    # ------------------------------------------------------------------ commands
    def penetrate(self, depth: float) -> None:
        """Lower the bucket (level, opening forward) until its cutting edge is ``depth`` (m) below
        the local surface in front of it. Only from the start pose."""
        d = _finite_scalar(depth, "depth")
        p = self.params
        if self.phase != FREE:
            raise WorldError(f"penetrate needs the bucket free above the soil, it is {self.phase}",
                             field="depth")
        if not p.depth_min <= d <= p.depth_max:
            raise WorldError(f"penetration depth {d} m outside [{p.depth_min}, {p.depth_max}] m",
                             field="depth")
        ex = self.cutting_edge_x()
        front = (self.xc > ex) & (self.xc <= ex + 0.02)
        surface = float(self.h[front][:, self.j0:self.j1].mean())
        z_edge = surface - d
        lowest = float(p.bucket.profile[:, 1].min()) - float(self._edge[1])
        if z_edge + lowest < p.floor_margin:
            raise WorldError("penetration would hit the bin floor", field="depth")
        self.z = z_edge - float(self._edge[1])
        self.theta = 0.0
        self.drag_depth = d
        cut = self._cut()
        kept = p.penetrate_entry * float(cut.sum())
        self.v_in += kept
        self._deposit_front(cut * (1 - p.penetrate_entry))
        self.phase = DRAGGING
        self._relax_local(p.relax_passes_step)
        self.drag_force = self._drag_resistance()

    def drag(self, length: float) -> None:
        """Drag the bucket forward by ``length`` (m) at constant depth, in cell-sized sub-steps."""
        v = _finite_scalar(length, "length")
        p = self.params
        if self.phase != DRAGGING:
            raise WorldError(f"drag needs a penetrated bucket, it is {self.phase}", field="length")
        if v <= 0:
            raise WorldError(f"drag length must be > 0 m, got {v}", field="length")
        left = self.remaining_stroke()
        if v > left + 1e-9:
            raise WorldError(f"drag of {v:.4f} m exceeds the {left:.4f} m left in the workspace",
                             field="length")
        n = max(1, math.ceil(v / p.cell - 1e-9))
        step = v / n
        cap = p.drag_fill_limit * p.struck_capacity
        for _ in range(n):
            self.x += step
            cut = self._cut()
            total = float(cut.sum())
            if total > 0:
                eta = p.entry_rate * max(0.0, 1.0 - self.v_in / cap)
                eta *= 1.0 + p.entry_noise * float(self.rng.normal())
                eta = min(1.0, max(0.0, eta))
                self.v_in += eta * total
                self._deposit_front(cut * (1.0 - eta))
            self._relax_local(p.relax_passes_substep)
        self._relax_local(p.relax_passes_step)
        self.drag_force = self._drag_resistance()

    def scoop_trajectory(self, u: object):  # type: ignore[no-untyped-def]
        """The scoop path for action ``u`` from the current pose (core ScoopTrajectory)."""
        p = self.params
        ua = np.asarray(u, dtype=float)
        traj = scoop_trajectory(ua, (self.x, self.z), 0.0, p.theta_end, n=p.scoop_substeps)
        return traj

    def scoop(self, u: object, settle: bool = True) -> float:
        """Scoop with ``u = [u1, u2, u3]`` (m) inside ``params.scoop_box``, then lift clear.

        Returns the fill factor (fraction). ``settle=False`` skips the final settling of the
        bed (the fill is the same; a collector that discards the world saves the time).
        Refused (WorldError) outside the box, when the bucket is not penetrated, or when the
        path hits the bin floor or leaves the bin.
        """
        p = self.params
        if self.phase != DRAGGING:
            raise WorldError(f"scoop needs a penetrated bucket, it is {self.phase}", field="u")
        ua = np.asarray(u, dtype=float)
        if ua.shape != (3,) or not np.all(np.isfinite(ua)):
            raise InputError(f"scoop action must be 3 finite numbers, got {u!r}", field="u")
        box = p.scoop_box_array
        if np.any(ua < box[:, 0] - 1e-12) or np.any(ua > box[:, 1] + 1e-12):
            raise WorldError(f"scoop action {ua.tolist()} outside the box {box.tolist()}",
                             field="u")
        traj = self.scoop_trajectory(ua)
        for xk, zk, tk in zip(traj.x, traj.z, traj.theta, strict=True):
            poly = rotate_profile(p.bucket.profile, float(tk))
            if zk + poly[:, 1].min() < p.floor_margin:
                raise WorldError("the scoop would hit the bin floor", field="u")
            if xk + poly[:, 0].max() > p.bin_length - 2 * p.cell:
                raise WorldError("the scoop would leave the bin", field="u")
        mobility = math.exp(p.collapse_mobility_sd * float(self.rng.normal()))
        rate = min(1.0, p.collapse_rate * mobility)
        keep = min(1.0, max(0.0, p.scoop_retention
                            + p.scoop_retention_sd * float(self.rng.normal())))
        for xk, zk, tk in zip(traj.x[1:], traj.z[1:], traj.theta[1:], strict=True):
            self.x, self.z, self.theta = float(xk), float(zk), float(tk)
            cut = self._cut()
            self.v_in += keep * float(cut.sum())
            self._deposit_front(cut * (1.0 - keep))
            self._collapse(rate)
            self._relax_local(p.relax_passes_substep)
        heap = p.heap_deg + p.heap_sd_deg * float(np.clip(self.rng.normal(), -2.5, 2.5))
        hold = p.heap_capacity_area(heap) * p.bucket.width
        if self.v_in > hold:
            spill = self.v_in - hold
            self.v_in = hold
            per_row = np.full(self.j1 - self.j0, spill / (self.j1 - self.j0))
            self._deposit_front(per_row)
        self.phase = SCOOPED
        self.drag_force = 0.0
        # lift clear and settle what was disturbed
        lowest = float(rotate_profile(p.bucket.profile, self.theta)[:, 1].min())
        self.z = float(self.h.max()) + p.clearance - lowest
        if settle:
            self.settle()
        return self.fill_factor()

    # ------------------------------------------------------------------ internals
    def _polygon(self) -> np.ndarray:
        poly = rotate_profile(self.params.bucket.profile, self.theta)
        poly[:, 0] += self.x
        poly[:, 1] += self.z
        return poly

    def _footprint(self) -> tuple[int, int, np.ndarray, float]:
        """Columns ``i0:i1`` under the bucket, their lower boundary z (i1-i0,), and heel x."""
        poly = self._polygon()
        c = self.params.cell
        i0 = max(0, math.ceil(poly[:, 0].min() / c - 0.5))
        i1 = min(self.nx, math.floor(poly[:, 0].max() / c - 0.5) + 1)
        if i1 <= i0:
            return i0, i0, np.zeros(0), float(poly[self.params.bucket.heel_index, 0])
        zl = _lower_envelope(poly, self.xc[i0:i1])
        return i0, i1, zl, float(poly[self.params.bucket.heel_index, 0])

    def _touch(self, i0: int, i1: int, j0: int, j1: int) -> None:
        if self._dirty is None:
            self._dirty = [i0, i1, j0, j1]
        else:
            d = self._dirty
            self._dirty = [min(d[0], i0), max(d[1], i1), min(d[2], j0), max(d[3], j1)]

    def _cut(self) -> np.ndarray:
        """Apply rule 1 at the current pose; return the cut volume per strip row (m^3)."""
        c2 = self.params.cell**2
        i0, i1, zl, heel_x = self._footprint()
        out = np.zeros(self.j1 - self.j0)
        if i1 <= i0:
            return out
        block = self.h[i0:i1, self.j0:self.j1]
        ex = np.maximum(block - zl[:, None], 0.0)
        if not np.any(ex > 0):
            return out
        block -= ex
        floor = self.xc[i0:i1] >= heel_x
        out = ex[floor].sum(axis=0) * c2
        back = ex[~floor].sum(axis=0)
        if np.any(back > 0):
            ib = max(0, i0 - 1)
            self.h[ib, self.j0:self.j1] += back
        self._touch(max(0, i0 - 1), i1, self.j0, self.j1)
        return out

    def _front_index(self) -> int:
        ex = self.cutting_edge_x()
        return min(self.nx - 1, math.floor(ex / self.params.cell + 0.5))

    def _deposit_front(self, per_row: np.ndarray) -> None:
        """Pile ``per_row`` volumes (m^3) in front of the cutting edge, row by row, as a wedge at
        repose: the new surface of row j is ``max(h, H_j - sum of pair thresholds * cell)`` going
        forward from the edge (the seeded per-cell thresholds, so the wedge is rough), with the
        level ``H_j`` solved exactly so the added volume matches."""
        p = self.params
        if not np.any(per_row > 0):
            return
        i_f = self._front_index()
        i_e = min(self.nx, i_f + round(p.deposit_reach / p.cell))
        g = self.h[i_f:i_e, self.j0:self.j1]
        t = self.tan_thr[i_f:i_e, self.j0:self.j1]
        drop = np.zeros_like(g)
        drop[1:] = np.cumsum(0.5 * (t[1:] + t[:-1]), axis=0) * p.cell
        target = per_row / p.cell**2
        # added(H) = sum_k max(0, H - a_k) is piecewise linear in H: solve it exactly per row
        a = np.sort(drop + g, axis=0)
        m = np.arange(1, len(a) + 1)[:, None]
        level = (target[None, :] + np.cumsum(a, axis=0)) / m
        nxt = np.vstack([a[1:], np.full((1, a.shape[1]), np.inf)])
        ok = (level >= a) & (level <= nxt)
        pick = np.argmax(ok, axis=0)
        lv = level[pick, np.arange(a.shape[1])]
        lv = np.where(target > 0, lv, -np.inf)
        g += np.maximum(lv[None, :] - drop - g, 0.0)
        self._touch(i_f, i_e, self.j0, self.j1)

    def _collapse(self, rate: float) -> None:
        """Rule 4: the surcharge above the cutting edge falls into the curling bucket."""
        p = self.params
        i_f = self._front_index()
        poly = self._polygon()
        z_edge = float(poly[0, 1])
        row = self.h[i_f, self.j0:self.j1]
        over = row - (z_edge + self.tan_thr[i_f, self.j0:self.j1] * p.cell)
        q = rate * np.maximum(over, 0.0)
        if np.any(q > 0):
            row -= q
            self.v_in += float(q.sum()) * p.cell**2

    def _relax_local(self, passes: int) -> None:
        p = self.params
        m = round(p.relax_margin / p.cell)
        i0, i1, _, _ = self._footprint()
        i_f = self._front_index()
        lo = max(0, min(i0, i_f) - m)
        hi = min(self.nx, max(i1, i_f) + 2 * m)
        j_lo = max(0, self.j0 - m)
        j_hi = min(self.ny, self.j1 + m)
        mask = None
        if self.phase != SCOOPED and i1 > i0:
            mask = np.ones((hi - lo, j_hi - j_lo), dtype=bool)
            mask[i0 - lo:i1 - lo, self.j0 - j_lo:self.j1 - j_lo] = False
        self._relax(lo, hi, j_lo, j_hi, mask, passes)

    def _relax(self, i0: int, i1: int, j0: int, j1: int, active: np.ndarray | None,
               passes: int) -> int:
        """Rule 3 on the window ``[i0:i1, j0:j1]``; ``active`` False cells are walls.

        The threshold of a neighbour pair is the mean of its two cells' ``tan(phi)``. Returns
        the number of passes run (stops early once no height difference exceeds its threshold
        by more than ``relax_tol``)."""
        p = self.params
        self._touch(i0, i1, j0, j1)
        h = self.h[i0:i1, j0:j1]
        t = self.tan_thr[i0:i1, j0:j1] * p.cell
        tx = 0.5 * (t[1:, :] + t[:-1, :])
        ty = 0.5 * (t[:, 1:] + t[:, :-1])
        if active is not None:
            tx = np.where(active[1:, :] & active[:-1, :], tx, np.inf)
            ty = np.where(active[:, 1:] & active[:, :-1], ty, np.inf)
        nxp = tx.size
        rate = p.relax_rate
        for k in range(passes):
            r = self.rng.random(nxp + ty.size)
            r *= 0.5 * rate
            r += 0.5 * rate
            d = h[1:, :] - h[:-1, :]
            e = np.abs(d) - tx
            mx = float(e.max()) if e.size else 0.0
            if mx > 0:
                np.maximum(e, 0.0, out=e)
                e *= r[:nxp].reshape(e.shape)
                f = np.copysign(e, d)
                h[:-1, :] += f
                h[1:, :] -= f
            d = h[:, 1:] - h[:, :-1]
            e = np.abs(d) - ty
            my = float(e.max()) if e.size else 0.0
            if my > 0:
                np.maximum(e, 0.0, out=e)
                e *= r[nxp:].reshape(e.shape)
                f = np.copysign(e, d)
                h[:, :-1] += f
                h[:, 1:] -= f
            if max(mx, my) <= p.relax_tol:
                return k + 1
        return passes

    def settle(self, passes: int | None = None) -> int:
        """Relax every disturbed part of the bed (plus a margin) until it is at repose.

        ``passes`` caps the passes (default ``relax_passes_settle``); returns the passes run.
        """
        p = self.params
        if self._dirty is None:
            return 0
        i0, i1, j0, j1 = self._dirty
        m = round(p.relax_margin / p.cell)
        mask = None
        lo, hi = max(0, i0 - m), min(self.nx, i1 + m)
        jl, jh = max(0, j0 - m), min(self.ny, j1 + m)
        if self.phase == DRAGGING:
            f0, f1, _, _ = self._footprint()
            mask = np.ones((hi - lo, jh - jl), dtype=bool)
            a, b = max(f0, lo), min(f1, hi)
            if b > a:
                mask[a - lo:b - lo, self.j0 - jl:self.j1 - jl] = False
        return self._relax(lo, hi, jl, jh, mask,
                           p.relax_passes_settle if passes is None else passes)

    def max_excess_slope(self) -> float:
        """Largest amount (dimensionless slope) by which any bed slope between 4-neighbours
        exceeds the pair's repose threshold (mean of the two cells' ``tan(phi)``); <= 0 when
        everything is at or below repose. Pairs with a cell under the bucket are skipped while
        the bucket is in the soil."""
        c = self.params.cell
        tx = 0.5 * (self.tan_thr[1:, :] + self.tan_thr[:-1, :])
        ty = 0.5 * (self.tan_thr[:, 1:] + self.tan_thr[:, :-1])
        ex = np.abs(self.h[1:, :] - self.h[:-1, :]) / c - tx
        ey = np.abs(self.h[:, 1:] - self.h[:, :-1]) / c - ty
        if self.phase == DRAGGING:
            f0, f1, _, _ = self._footprint()
            under = np.zeros((self.nx, self.ny), dtype=bool)
            under[f0:f1, self.j0:self.j1] = True
            ex = np.where(under[1:, :] | under[:-1, :], -np.inf, ex)
            ey = np.where(under[:, 1:] | under[:, :-1], -np.inf, ey)
        return float(max(ex.max(), ey.max()))

    def _drag_resistance(self) -> float:
        p = self.params
        if self.phase != DRAGGING:
            return 0.0
        return (p.force.drag_resistance * p.density * p.force.gravity * p.bucket.width
                * self.drag_depth**2)

    # ------------------------------------------------------------------ rendering
    def _plate_points(self) -> np.ndarray:
        """Sample points (N, 3) on the bucket's floor, back and side plates, bucket frame."""
        b = self.params.bucket
        s = self.params.camera.bucket_sample
        ys = np.linspace(-b.width / 2, b.width / 2, max(2, round(b.width / s) + 1))
        pts = []
        prof = b.profile
        for k in range(len(prof) - 1):
            a, c = prof[k], prof[k + 1]
            n = max(2, round(float(np.hypot(*(c - a))) / s) + 1)
            t = np.linspace(0, 1, n)
            seg = a[None, :] + t[:, None] * (c - a)[None, :]
            xx = np.repeat(seg[:, 0], len(ys))
            zz = np.repeat(seg[:, 1], len(ys))
            pts.append(np.stack([xx, np.tile(ys, n), zz], axis=1))
        lo, hi = prof.min(axis=0), prof.max(axis=0)
        gx, gz = np.meshgrid(np.arange(lo[0], hi[0], s), np.arange(lo[1], hi[1], s),
                             indexing="ij")
        inside = b.contains(gx, gz)
        for side in (-b.width / 2, b.width / 2):
            pts.append(np.stack([gx[inside], np.full(inside.sum(), side), gz[inside]], axis=1))
        return np.concatenate(pts)

    def _content_points(self) -> np.ndarray:
        """Sample points (N, 3) on the free surface of the soil in the bucket, world frame."""
        p = self.params
        b = p.bucket
        if self.v_in <= 1e-9:
            return np.zeros((0, 3))
        s = p.camera.bucket_sample
        poly = self._polygon()
        area = self.v_in / b.width
        ys = np.linspace(-b.width / 2, b.width / 2, max(2, round(b.width / s) + 1))
        if area < b.struck_area:
            lo, hi = float(poly[:, 1].min()), float(poly[:, 1].max())
            for _ in range(40):
                mid = 0.5 * (lo + hi)
                clipped = clip_below(poly, mid)
                a = abs(polygon_area(clipped)) if len(clipped) >= 3 else 0.0
                lo, hi = (mid, hi) if a < area else (lo, mid)
            level = 0.5 * (lo + hi)
            clipped = clip_below(poly, level)
            top = clipped[np.isclose(clipped[:, 1], level)]
            if len(top) < 2:
                return np.zeros((0, 3))
            xs = np.arange(top[:, 0].min(), top[:, 0].max(), s)
            zs = np.full_like(xs, level)
        else:
            e, t = poly[0], poly[-1]
            n = max(2, round(float(np.hypot(*(e - t))) / s))
            tt = np.linspace(0, 1, n)
            xs = t[0] + tt * (e[0] - t[0])
            heap_h = 2 * (area - b.struck_area) / max(abs(e[0] - t[0]), 1e-6)
            zs = t[1] + tt * (e[1] - t[1]) + heap_h * (1 - np.abs(2 * tt - 1))
        xx = np.repeat(xs, len(ys))
        return np.stack([xx, np.tile(ys, len(xs)), np.repeat(zs, len(ys))], axis=1)

    def _scene_points(self) -> np.ndarray:
        """Everything the camera can see, as world points (N, 3)."""
        xx, yy = np.meshgrid(self.xc, self.yc, indexing="ij")
        bed = np.stack([xx.ravel(), yy.ravel(), self.h.ravel()], axis=1)
        c, s = math.cos(self.theta), math.sin(self.theta)
        pl = self._plates
        plates = np.stack([self.x + c * pl[:, 0] - s * pl[:, 2], pl[:, 1],
                           self.z + s * pl[:, 0] + c * pl[:, 2]], axis=1)
        return np.concatenate([bed, plates, self._content_points()])
