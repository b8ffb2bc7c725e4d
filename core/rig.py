"""The rig: what the dig loop, the trial data set and the simulator share about the machine.

:class:`RigSpec` describes one rig (bucket, soil density, stroke, drag step, scoop-action box,
scoop rotation, depth-map grid, penetration depths). Its two sources:

- a **rig file** (JSON, :meth:`RigSpec.to_dict`'s keys; see :func:`load_rig`): the lab UR10e rig is
  ``core/rigs/ur10e-lab.json`` (:data:`LAB_RIG`), read by the edge client for ``--robot ur10e``;
- the **simulator**: :meth:`bucketfill.sim.params.WorldParams.rig_spec` builds the rig of a
  simulated world (this module cannot import the simulator; the simulator reads this type).

The simulator is modelled on the lab rig, so the lab file and the default world's rig agree
(checked by the tests). Units: metres, radians, kilograms per cubic metre.
"""

from __future__ import annotations

import json
import math
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from bucketfill.core.errors import InputError
from bucketfill.core.geometry import BucketGeometry, DepthMapSpec
from bucketfill.core.trials import make_manifest

#: The folder of the rig files shipped with the package.
RIGS_DIR = Path(__file__).resolve().parent / "rigs"
#: The name of the lab UR10e rig's file (``RIGS_DIR / "ur10e-lab.json"``).
LAB_RIG = "ur10e-lab"


def _is_number(v: Any) -> bool:
    return (not isinstance(v, bool) and isinstance(v, int | float | np.floating | np.integer)
            and math.isfinite(float(v)))


@dataclass(frozen=True)
class RigSpec:
    """The rig as the loop (and the trial data set) needs it.

    - ``bucket``: the bucket geometry (struck capacity for the fill factor, the heuristic's
      sweep); ``density``: bulk density of the soil (kg/m^3).
    - ``stroke``: how far the bucket may drag after penetrating (m), L of METHOD [2.1];
      ``drag_step``: the drag step d (m).
    - ``scoop_box``: (3, 2) min/max of the scoop action u (m).
    - ``theta_start``, ``theta_end``: bucket rotation at the start and end of a scoop (rad).
    - ``spec``: the depth-map grid (must be the one the served models were trained on).
    - ``depth_range``: allowed penetration depths (m).
    - ``world``: a JSON description of the rig for the data-set manifest (world parameters of
      the simulator, or notes on the lab rig).
    """

    bucket: BucketGeometry
    density: float
    stroke: float
    drag_step: float
    scoop_box: tuple[tuple[float, float], ...]
    theta_end: float
    spec: DepthMapSpec = field(default_factory=DepthMapSpec)
    theta_start: float = 0.0
    depth_range: tuple[float, float] = (0.005, 0.06)
    world: dict[str, Any] = field(default_factory=dict)

    def __post_init__(self) -> None:
        if not isinstance(self.bucket, BucketGeometry):
            raise InputError("bucket must be a BucketGeometry", field="bucket")
        if not isinstance(self.spec, DepthMapSpec):
            raise InputError("spec must be a DepthMapSpec", field="spec")
        for name in ("density", "stroke", "drag_step"):
            v = getattr(self, name)
            if not _is_number(v) or v <= 0:
                raise InputError(f"{name} must be a finite number > 0, got {v!r}", field=name)
        if self.drag_step > self.stroke:
            raise InputError("drag_step must not exceed the stroke", field="drag_step")
        box = np.asarray(self.scoop_box, dtype=float)
        if box.shape != (3, 2) or not np.all(np.isfinite(box)) or np.any(box[:, 0] > box[:, 1]):
            raise InputError("scoop_box must be (3, 2) finite [min, max] rows", field="scoop_box")
        object.__setattr__(self, "scoop_box", tuple(tuple(float(v) for v in r) for r in box))
        for name in ("theta_start", "theta_end"):
            if not _is_number(getattr(self, name)):
                raise InputError(f"{name} must be a finite number (rad)", field=name)
        lo, hi = (float(v) for v in self.depth_range)
        if not (math.isfinite(lo) and math.isfinite(hi) and 0 <= lo < hi):
            raise InputError("depth_range must be [min, max] with 0 <= min < max (m)",
                             field="depth_range")
        object.__setattr__(self, "depth_range", (lo, hi))
        if not isinstance(self.world, dict):
            raise InputError("world must be a JSON object", field="world")

    @property
    def scoop_box_array(self) -> np.ndarray:
        """The scoop-action box (3, 2) (m)."""
        return np.asarray(self.scoop_box, dtype=float)

    @property
    def mass_per_fill(self) -> float:
        """Soil mass (kg) of a fill factor of 1 (struck capacity times density)."""
        return self.bucket.struck_capacity * self.density

    @property
    def max_drag_steps(self) -> int:
        """How many drag steps of ``drag_step`` fit the stroke."""
        return math.floor(self.stroke / self.drag_step + 1e-9)

    @classmethod
    def from_world_params(cls, params: Any, spec: DepthMapSpec | None = None) -> RigSpec:
        """The rig of a simulated world: ``params.rig_spec(spec)`` (see
        :meth:`bucketfill.sim.params.WorldParams.rig_spec`, the home of that mapping)."""
        rig: RigSpec = params.rig_spec(spec)
        return rig

    def manifest(self, seed: int | None) -> dict[str, Any]:
        """The trial data-set manifest (:func:`bucketfill.core.trials.make_manifest`): the
        bucket, drag step, scoop box and depth-map grid at its top, and in its ``world`` the
        rig's notes with the facts :data:`WORLD_FACTS` where the notes do not record them (a
        simulated world's parameters do, under the same names), so that :func:`rig_of_dataset`
        reads the whole rig back."""
        lo, hi = self.depth_range
        facts: dict[str, Any] = {"density": self.density, "stroke": self.stroke,
                                 "theta_end": self.theta_end, "depth_min": lo, "depth_max": hi}
        if self.theta_start != 0.0:
            facts["theta_start"] = self.theta_start
        world = {**facts, **self.world}
        return make_manifest(world=world, scoop_box=self.scoop_box_array,
                             drag_step=self.drag_step, depth_map=self.spec.to_dict(),
                             bucket=self.bucket.to_dict(), seed=seed)

    # -- rig files ------------------------------------------------------------------------------

    def to_dict(self) -> dict[str, Any]:
        """The JSON-ready description a rig file holds (inverse: :meth:`from_dict`)."""
        bucket = self.bucket.to_dict()
        bucket.pop("struck_capacity", None)  # derived from the profile and width
        return {"bucket": bucket, "density": self.density, "stroke": self.stroke,
                "drag_step": self.drag_step, "scoop_box": [list(r) for r in self.scoop_box],
                "theta_start": self.theta_start, "theta_end": self.theta_end,
                "depth_map": self.spec.to_dict(), "depth_range": list(self.depth_range),
                "world": self.world}

    @classmethod
    def from_dict(cls, d: Any) -> RigSpec:
        """The rig described by ``d`` (:meth:`to_dict`'s keys; an ``about`` text is allowed and
        ignored). Raises :class:`InputError` naming the first malformed or unknown field."""
        if not isinstance(d, dict):
            raise InputError("a rig description must be a JSON object", field="rig")
        known = {"bucket", "density", "stroke", "drag_step", "scoop_box", "theta_start",
                 "theta_end", "depth_map", "depth_range", "world", "about"}
        unknown = sorted(set(d) - known)
        if unknown:
            raise InputError(f"unknown rig field(s): {', '.join(unknown)}", field=unknown[0])
        required = ("bucket", "density", "stroke", "drag_step", "scoop_box", "theta_end",
                    "depth_map", "depth_range")
        missing = [k for k in required if k not in d]
        if missing:
            raise InputError(f"rig description lacks {', '.join(missing)}", field=missing[0])
        for name in ("density", "stroke", "drag_step", "theta_end", "theta_start"):
            if name in d and not _is_number(d[name]):
                raise InputError(f"{name} must be a finite number, got {d[name]!r}", field=name)
        if not isinstance(d["bucket"], dict) or not isinstance(d["depth_map"], dict):
            field_ = "bucket" if not isinstance(d["bucket"], dict) else "depth_map"
            raise InputError(f"{field_} must be a JSON object", field=field_)
        try:
            box = np.asarray(d["scoop_box"], dtype=float)
            depth_range = tuple(float(v) for v in d["depth_range"])
        except (TypeError, ValueError) as exc:
            raise InputError(f"malformed scoop_box or depth_range: {exc}",
                             field="scoop_box") from None
        if len(depth_range) != 2:
            raise InputError("depth_range must be [min, max] (m)", field="depth_range")
        return cls(bucket=BucketGeometry.from_dict(d["bucket"]), density=float(d["density"]),
                   stroke=float(d["stroke"]), drag_step=float(d["drag_step"]),
                   scoop_box=tuple(tuple(r) for r in box.tolist()),
                   theta_start=float(d.get("theta_start", 0.0)),
                   theta_end=float(d["theta_end"]),
                   spec=DepthMapSpec.from_dict(d["depth_map"]),
                   depth_range=(depth_range[0], depth_range[1]),
                   world=d.get("world", {}))


#: The rig facts a data-set manifest's ``world`` records by name (the simulator's parameters
#: use the same names); ``theta_start`` is 0 where absent.
WORLD_FACTS = ("density", "stroke", "theta_start", "theta_end", "depth_min", "depth_max")
#: The rig facts at a data-set manifest's top (a simulated world's parameters repeat them).
TOP_FACTS = ("bucket", "drag_step", "scoop_box", "depth_map")


def rig_of_dataset(manifest: Any) -> RigSpec:
    """The rig a trial data set's manifest describes (:meth:`RigSpec.manifest`, or a simulated
    collection's): its top-level bucket, drag step, scoop box and depth-map grid, and the
    :data:`WORLD_FACTS` of its ``world``; the rest of the world (the simulator's other
    parameters, a rig's notes) becomes the rig's ``world``, so no fact is kept twice. Raises
    :class:`InputError` naming what is missing or malformed."""
    if not isinstance(manifest, dict):
        raise InputError("a data-set manifest must be a JSON object", field="manifest")
    world = manifest.get("world")
    if not isinstance(world, dict):
        raise InputError("the data-set manifest has no world description", field="world")
    missing = [k for k in ("density", "stroke", "theta_end", "depth_min", "depth_max")
               if k not in world] + [k for k in TOP_FACTS if k not in manifest]
    if missing:
        raise InputError(f"the data-set manifest does not record the rig's "
                         f"{', '.join(missing)}", field=missing[0])
    notes = {k: v for k, v in world.items() if k not in WORLD_FACTS and k not in TOP_FACTS}
    return RigSpec.from_dict({
        "bucket": manifest["bucket"], "density": world["density"], "stroke": world["stroke"],
        "drag_step": manifest["drag_step"], "scoop_box": manifest["scoop_box"],
        "theta_start": world.get("theta_start", 0.0), "theta_end": world["theta_end"],
        "depth_map": manifest["depth_map"],
        "depth_range": [world["depth_min"], world["depth_max"]], "world": notes})


def rig_path(source: str | Path) -> Path:
    """The file of ``source``: a shipped rig's name (``"ur10e-lab"``, a file in
    :data:`RIGS_DIR`) or the path of a rig file."""
    text = str(source)
    if text and "/" not in text and "\\" not in text and not text.endswith(".json"):
        return RIGS_DIR / f"{text}.json"
    return Path(source)


def load_rig(source: str | Path = LAB_RIG) -> RigSpec:
    """Read a rig file (a shipped rig's name or a path; see :func:`rig_path`).

    Raises :class:`InputError` when the file is missing, not JSON, or not a valid rig.
    """
    path = rig_path(source)
    try:
        text = path.read_text(encoding="utf-8")
    except FileNotFoundError:
        shipped = ", ".join(available_rigs()) or "none"
        raise InputError(f"no rig file {path} (shipped rigs: {shipped})", field="rig") from None
    except OSError as exc:
        raise InputError(f"cannot read rig file {path}: {exc.strerror}", field="rig") from None
    try:
        data = json.loads(text)
    except json.JSONDecodeError as exc:
        raise InputError(f"rig file {path} is not JSON: {exc.msg} (line {exc.lineno})",
                         field="rig") from None
    return RigSpec.from_dict(data)


def available_rigs() -> list[str]:
    """Names of the rig files shipped in :data:`RIGS_DIR`, sorted."""
    return sorted(p.stem for p in RIGS_DIR.glob("*.json"))
