"""Parameters of the simulated soil bin, bucket, camera and force sensor (every unit stated).

All lengths in metres, angles in radians unless a name ends in ``_deg`` (degrees), masses in kg,
forces in newtons, densities in kg/m^3. Fill factor is a fraction (1.0 = struck capacity).
"""

from __future__ import annotations

import dataclasses
import math
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from bucketfill.core.errors import InputError
from bucketfill.core.geometry import (
    BucketGeometry,
    DepthMapSpec,
    clip_below,
    polygon_area,
    rotate_profile,
)
from bucketfill.core.rig import RigSpec


@dataclass(frozen=True)
class CameraParams:
    """A fixed depth camera over the bin (pinhole, stereo-like noise).

    - ``width``, ``height``: image size (pixels).
    - ``fx``, ``fy``, ``cx``, ``cy``: intrinsics (pixels).
    - ``eye``: camera centre in the world frame (m); ``target``: the world point on the optical
      axis (m); ``up``: the world direction that appears upward in the image.
    - ``noise_base``: depth noise standard deviation at zero range (m); ``noise_quadratic``: its
      growth with range, sigma = base + quadratic * depth^2 (1/m), as for a stereo camera.
    - ``dropout``: probability that a valid pixel is reported missing (stereo matching failure).
    - ``min_range``, ``max_range``: valid depth range (m); outside it pixels are missing.
    - ``bucket_sample``: spacing of the sample points on the bucket's plates when rendering (m).
    """

    width: int = 128
    height: int = 96
    fx: float = 106.0
    fy: float = 106.0
    cx: float = 63.5
    cy: float = 47.5
    eye: tuple[float, float, float] = (0.50, 0.0, 0.85)
    target: tuple[float, float, float] = (0.42, 0.0, 0.15)
    up: tuple[float, float, float] = (1.0, 0.0, 0.0)
    noise_base: float = 0.0005
    noise_quadratic: float = 0.0025
    dropout: float = 0.02
    min_range: float = 0.2
    max_range: float = 2.0
    bucket_sample: float = 0.003


@dataclass(frozen=True)
class ForceSensorParams:
    """A 6-axis wrist force/torque sensor carrying the bucket.

    - ``bucket_mass``: mass of the empty bucket and tool flange (kg).
    - ``gravity``: gravitational acceleration (m/s^2).
    - ``noise_force``: per-reading force noise standard deviation (N); ``noise_torque`` (N m).
    - ``bias``: constant force offset of the raw sensor, [Fx, Fy, Fz] (N) (removed by tare).
    - ``lever_x``: x distance from the sensor to the bucket centre (m), giving the torque.
    - ``drag_resistance``: passive-pressure coefficient of the cutting force while dragging,
      F = coefficient * density * g * width * depth^2 (dimensionless).
    """

    bucket_mass: float = 1.8
    gravity: float = 9.81
    noise_force: float = 0.04
    noise_torque: float = 0.01
    bias: tuple[float, float, float] = (0.8, -0.3, 2.5)
    lever_x: float = 0.25
    drag_resistance: float = 3.0


@dataclass(frozen=True)
class WorldParams:
    """The soil bin, the soil, the bucket and the rules of the height-field world.

    Bin and soil:
    - ``bin_length`` (x), ``bin_width`` (y): bin size (m); the bin's centre line is y = 0, its
      back wall x = 0. ``soil_depth``: initial soil depth (m). ``cell``: height-field cell (m).
    - ``roughness``: standard deviation of the initial surface roughness (m), smoothed 3x3.
    - ``density``: bulk density of the soil (kg/m^3), fine low-density granular soil.
    - ``repose_deg``: mean angle of repose (degrees); ``repose_spread_deg``: half-width of the
      uniform per-cell spread of the repose threshold (degrees): avalanches start at random.
    - ``relax_rate``: fraction of the over-steep height difference moved per pass per neighbour,
      scaled by a uniform random factor in [0.5, 1] per cell and pass; ``relax_tol``: a pass
      sequence stops when no slope exceeds its threshold by more than this (m of height);
      ``relax_passes_substep``: passes after each drag/scoop sub-step; ``relax_passes_step``:
      the cap after each command (the pile may still be moving when the camera looks);
      ``relax_passes_settle``: the cap of a full settle (after a scoop, or ``World.settle``).
      ``relax_margin``: the relaxed window reaches this far (m) around the bucket and the
      surcharge (the rest of the bin is left alone).

    Bucket and motion:
    - ``bucket``: the :class:`BucketGeometry` (profile, width 0.15 m, ~1.26 L struck).
    - ``x_start``: x of the bucket centre at the start (m); ``stroke``: how far the cutting edge
      may drag forward from there (m) (the workspace, L of METHOD [2.1]); ``drag_step``: the
      drag step d (m). ``clearance``: height of the bucket's lowest point above the soil when
      free (m). ``floor_margin``: the bucket must stay this far above the bin floor (m).
    - ``depth_min``, ``depth_max``: allowed penetration depth of the cutting edge below the local
      surface (m).
    - ``scoop_box``: (3, 2) min/max of the scoop action u = [u1, u2, u3] (m).
    - ``theta_end``: bucket rotation at the end of a scoop (rad), from 0; ``scoop_substeps``:
      samples of the scoop trajectory.

    Soil entering the bucket:
    - ``penetrate_entry``: fraction of the soil displaced by penetration that is retained inside
      the bucket (the rest is pushed out of the opening as surcharge).
    - ``entry_rate``: fraction of the cut soil that slides up the floor into the bucket while it
      is empty during a drag; it falls linearly to 0 as the content reaches
      ``drag_fill_limit`` times the struck capacity (a forward-facing bucket cannot be filled by
      dragging alone); ``entry_noise``: relative standard deviation of that fraction per
      sub-step (grain-scale noise of the cut).
    - ``deposit_reach``: how far in front of the cutting edge the surcharge wedge may reach (m).
    - ``scoop_retention``: mean fraction of the soil the floor sweeps during a scoop that stays
      in the bucket (the rest flows round the sides and over the edge into the surcharge);
      ``scoop_retention_sd``: its standard deviation, one draw per scoop, clipped to [0, 1].
    - ``collapse_rate``: per-pass fraction of the surcharge standing above the cutting edge that
      falls over the edge into the bucket while it curls (when the pile loses the bucket's
      support); ``collapse_mobility_sd``: log-normal spread of that rate per scoop (how fast the
      pile gives way is random and grows with the pile's height).
    - ``heap_deg``: mean angle (degrees) of the heap a lifted bucket holds above its lip
      (vibration keeps it below the static repose); ``heap_sd_deg``: its standard deviation per
      scoop, clipped to ±2.5 sd; whatever lies above that heap spills.
    """

    bin_length: float = 1.0
    bin_width: float = 0.4
    soil_depth: float = 0.15
    cell: float = 0.005
    roughness: float = 0.0006
    density: float = 900.0
    repose_deg: float = 33.0
    repose_spread_deg: float = 4.0
    relax_rate: float = 0.25
    relax_tol: float = 3e-4
    relax_passes_substep: int = 2
    relax_passes_step: int = 15
    relax_passes_settle: int = 6000
    relax_margin: float = 0.05
    bucket: BucketGeometry = field(default_factory=BucketGeometry.lab)
    x_start: float = 0.12
    stroke: float = 0.36
    drag_step: float = 0.03
    clearance: float = 0.02
    floor_margin: float = 0.01
    depth_min: float = 0.005
    depth_max: float = 0.06
    scoop_box: tuple[tuple[float, float], ...] = ((0.0, 0.03), (0.0, 0.06), (0.0, 0.06))
    theta_end: float = 0.75
    scoop_substeps: int = 24
    penetrate_entry: float = 0.25
    entry_rate: float = 0.55
    drag_fill_limit: float = 0.55
    entry_noise: float = 0.25
    deposit_reach: float = 0.25
    scoop_retention: float = 0.85
    scoop_retention_sd: float = 0.06
    collapse_rate: float = 0.15
    collapse_mobility_sd: float = 1.0
    heap_deg: float = 10.0
    heap_sd_deg: float = 1.5
    camera: CameraParams = field(default_factory=CameraParams)
    force: ForceSensorParams = field(default_factory=ForceSensorParams)

    def __post_init__(self) -> None:
        positive = ("bin_length", "bin_width", "soil_depth", "cell", "density", "drag_step",
                    "stroke", "theta_end")
        for name in positive:
            v = getattr(self, name)
            if not (isinstance(v, int | float) and math.isfinite(v) and v > 0):
                raise InputError(f"{name} must be a positive number, got {v!r}", field=name)
        box = np.asarray(self.scoop_box, dtype=float)
        if box.shape != (3, 2) or not np.all(np.isfinite(box)) or np.any(box[:, 0] > box[:, 1]):
            raise InputError("scoop_box must be (3, 2) finite [min, max] rows", field="scoop_box")
        if box[0, 0] < 0 or box[1, 0] < 0:
            raise InputError("scoop_box needs u1 >= 0 and u2 >= 0", field="scoop_box")
        if not 0 <= self.depth_min < self.depth_max < self.soil_depth:
            raise InputError("need 0 <= depth_min < depth_max < soil_depth", field="depth_max")
        if self.drag_step > self.stroke:
            raise InputError("drag_step must not exceed the stroke", field="drag_step")
        if self.scoop_substeps < 2:
            raise InputError("scoop_substeps must be >= 2", field="scoop_substeps")

    @property
    def scoop_box_array(self) -> np.ndarray:
        """The scoop-action box (3, 2): rows u1, u2, u3; columns min, max (m)."""
        return np.asarray(self.scoop_box, dtype=float)

    @property
    def struck_capacity(self) -> float:
        """Struck capacity of the bucket (m^3)."""
        return self.bucket.struck_capacity

    def heap_capacity_area(self, heap_deg: float) -> float:
        """Cross-section (m^2) a bucket at ``theta_end`` holds with a heap at ``heap_deg``.

        The interior below the lower of its two lips (cutting edge, top of the back), plus a
        triangular heap of that slope over the opening's chord at that level.
        """
        prof = rotate_profile(self.bucket.profile, self.theta_end)
        lip = min(prof[0, 1], prof[-1, 1])
        below = clip_below(prof, lip)
        area = abs(polygon_area(below)) if len(below) >= 3 else 0.0
        at_lip = below[np.isclose(below[:, 1], lip)] if len(below) else below
        chord = float(np.ptp(at_lip[:, 0])) if len(at_lip) >= 2 else 0.0
        return area + 0.25 * chord**2 * math.tan(math.radians(heap_deg))

    @property
    def heaped_fill_max(self) -> float:
        """The largest fill factor (fraction) a lifted bucket can hold (heap at its steepest)."""
        steepest = self.heap_deg + 2.5 * self.heap_sd_deg
        return self.heap_capacity_area(steepest) / self.bucket.struck_area

    def rig_spec(self, spec: DepthMapSpec | None = None) -> RigSpec:
        """The rig of this world (:class:`bucketfill.core.rig.RigSpec`): its bucket, soil
        density, stroke, drag step, scoop box, final scoop rotation and penetration depths;
        ``spec`` the depth-map grid (default :class:`DepthMapSpec`); the manifest's ``world``
        is :meth:`to_dict`."""
        return RigSpec(bucket=self.bucket, density=float(self.density),
                       stroke=float(self.stroke), drag_step=float(self.drag_step),
                       scoop_box=tuple(tuple(r) for r in self.scoop_box_array.tolist()),
                       theta_end=float(self.theta_end), spec=spec or DepthMapSpec(),
                       depth_range=(float(self.depth_min), float(self.depth_max)),
                       world=self.to_dict())

    @classmethod
    def from_rig(cls, rig: RigSpec) -> WorldParams:
        """The world whose :meth:`rig_spec` is ``rig``: the rig's facts, and the simulator's
        other parameters from ``rig.world`` (as :func:`bucketfill.core.rig.rig_of_dataset`
        leaves them; absent ones take their defaults). Raises :class:`InputError` for a rig no
        simulated world can have (a scoop that does not start at rotation 0, unknown world
        parameters)."""
        if rig.theta_start != 0.0:
            raise InputError("a simulated scoop starts at rotation 0", field="theta_start")
        lo, hi = rig.depth_range
        return cls.from_dict({**rig.world, "bucket": rig.bucket.to_dict(),
                              "density": rig.density, "stroke": rig.stroke,
                              "drag_step": rig.drag_step,
                              "scoop_box": [list(r) for r in rig.scoop_box],
                              "theta_end": rig.theta_end, "depth_min": lo, "depth_max": hi})

    def to_dict(self) -> dict[str, Any]:
        """JSON-ready parameters (for data-set manifests)."""
        out: dict[str, Any] = {}
        for f in dataclasses.fields(self):
            v = getattr(self, f.name)
            if isinstance(v, BucketGeometry):
                out[f.name] = v.to_dict()
            elif dataclasses.is_dataclass(v):
                out[f.name] = {k: (list(x) if isinstance(x, tuple) else x)
                               for k, x in dataclasses.asdict(v).items()}  # type: ignore[arg-type]
            elif isinstance(v, tuple):
                out[f.name] = [list(r) if isinstance(r, tuple) else r for r in v]
            else:
                out[f.name] = v
        return out

    @classmethod
    def from_dict(cls, d: dict[str, Any]) -> WorldParams:
        """Inverse of :meth:`to_dict`; raises InputError naming an unknown or bad field."""
        names = {f.name for f in dataclasses.fields(cls)}
        unknown = set(d) - names
        if unknown:
            raise InputError(f"unknown world parameters: {sorted(unknown)}", field="world")
        kw: dict[str, Any] = {}
        for k, v in d.items():
            if k == "bucket":
                kw[k] = BucketGeometry.from_dict(v)
            elif k in ("camera", "force"):
                sub: dict[str, Any] = {a: tuple(b) if isinstance(b, list) else b
                                       for a, b in v.items()}
                kind: Any = CameraParams if k == "camera" else ForceSensorParams
                try:
                    kw[k] = kind(**sub)
                except TypeError as exc:
                    raise InputError(f"malformed {k} parameters: {exc}", field=k) from exc
            elif k == "scoop_box":
                kw[k] = tuple(tuple(float(x) for x in row) for row in v)
            else:
                kw[k] = v
        try:
            return cls(**kw)
        except TypeError as exc:
            raise InputError(f"malformed world parameters: {exc}", field="world") from exc
