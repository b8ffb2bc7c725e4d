"""Settings of the thesis experiments (seed Chapter 4 on the simulator), one place for every size.

Units: metres for depths and lengths, fill factor as a **fraction** in every setting (the
reports print percent). Every experiment is reproducible from its ``seed``.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from typing import Any

from bucketfill.core.errors import InputError
from bucketfill.core.exploration import DEFAULT_FOCUS_SHARE, ExplorationSettings
from bucketfill.core.limits import MAX_TARGET_FILL

TARGETS: tuple[float, ...] = (0.40, 0.65, 0.95)
"""The seed's target fill factors (Fig 4-6)."""
CONTROLLERS: tuple[str, ...] = ("vhgpr", "homoscedastic", "heuristic")
"""The controllers a closed-loop run compares by default."""
CONTROLLER_NAMES: tuple[str, ...] = (*CONTROLLERS, "sparse-vhgpr")
"""Every controller a closed-loop run can name (``sparse-vhgpr``: a bundle set of that kind,
trained or under ``--bundles ROOT/sparse-vhgpr``)."""


def _pos_int(obj: Any, name: str, minimum: int = 1) -> None:
    v = getattr(obj, name)
    if isinstance(v, bool) or not isinstance(v, int) or v < minimum:
        raise InputError(f"{name} must be an integer >= {minimum}, got {v!r}", field=name)


def check_replays(value: Any) -> None:
    """Raise ``InputError`` unless ``value`` is a number of scoop reruns: 0 (none) or an
    integer >= 2 (a spread needs two)."""
    if isinstance(value, bool) or not isinstance(value, int) or value < 0 or value == 1:
        raise InputError(f"replays must be 0 (none) or at least 2 (a spread needs two), got "
                         f"{value!r}", field="replays")


def _seed(obj: Any) -> None:
    _pos_int(obj, "seed", 0)


def _range(obj: Any, name: str, lo: float = 0.0) -> None:
    r = getattr(obj, name)
    try:
        a, b = (float(v) for v in r)
    except (TypeError, ValueError):
        raise InputError(f"{name} must be two numbers (min, max), got {r!r}",
                         field=name) from None
    if not (math.isfinite(a) and math.isfinite(b) and lo <= a < b):
        raise InputError(f"{name} must satisfy {lo} <= min < max, got {r!r}", field=name)
    object.__setattr__(obj, name, (a, b))


def _targets(obj: Any) -> None:
    t = tuple(float(v) for v in obj.targets)
    if not t or not all(math.isfinite(v) and 0.0 < v <= MAX_TARGET_FILL for v in t):
        raise InputError(f"targets must be fill fractions in (0, {MAX_TARGET_FILL:g}], got "
                         f"{obj.targets!r}",
                         field="targets")
    if len({target_key(v) for v in t}) != len(t):
        raise InputError(f"targets must differ by at least one percent point: {t}",
                         field="targets")
    object.__setattr__(obj, "targets", t)


def target_key(target: float) -> str:
    """The JSON key of a target fill fraction: its rounded percent (0.65 -> ``"65"``)."""
    return str(round(100 * float(target)))


@dataclass(frozen=True)
class DataSettings:
    """Training data and model sizes shared by the experiments that train controllers.

    - ``trials``: simulated random trials collected (:func:`bucketfill.sim.collector.collect`)
      when no data set is given; 20 % of them are held out by the training.
    - ``fill_points``, ``soil_points``: training points of the fill model and of each soil
      model (METHOD §2; the seed's saturation sizes are 250 and 1000).
    - ``boundary_share``: share of the collected trials' scoop actions on the scoop box's faces,
      edges and corners (:class:`bucketfill.core.exploration.ExplorationSettings`; 0: all
      uniform in the box); ``focus_share`` the share of them drawn in the exploration's focus
      region (``ExplorationSettings.focus_share``: scooping straight after a deep penetration).
    """

    trials: int = 400
    fill_points: int = 250
    soil_points: int = 1000
    seed: int = 0
    boundary_share: float = 0.0
    focus_share: float = DEFAULT_FOCUS_SHARE

    def __post_init__(self) -> None:
        _pos_int(self, "trials", 4)
        _pos_int(self, "fill_points", 2)
        _pos_int(self, "soil_points", 2)
        _seed(self)
        self.design()  # raises on a bad share

    def design(self) -> ExplorationSettings:
        """The collection's design (the shares; everything else at its default)."""
        return ExplorationSettings(boundary_share=self.boundary_share,
                                   focus_share=self.focus_share)


@dataclass(frozen=True)
class StatsSettings:
    """Bootstrap of the per-target statistics: ``resamples`` episode resamples (with
    replacement), percentile intervals of level ``level``, ``tolerance`` the half-width (fill
    fraction) of the "within" share (0.10 = ±10 percent points)."""

    resamples: int = 2000
    level: float = 0.95
    tolerance: float = 0.10
    seed: int = 0

    def __post_init__(self) -> None:
        _pos_int(self, "resamples", 10)
        _seed(self)
        if not 0.5 <= float(self.level) < 1.0:
            raise InputError(f"level must be in [0.5, 1), got {self.level!r}", field="level")
        if not 0.0 < float(self.tolerance) < 1.0:
            raise InputError(f"tolerance must be in (0, 1), got {self.tolerance!r}",
                             field="tolerance")


@dataclass(frozen=True)
class ClosedLoopSettings:
    """Closed-loop fill control (seed Fig 4-6).

    - ``episodes``: trials per target and controller; the same seeded worlds and penetration
      depths for every controller and every target (a paired comparison).
    - ``depth_range``: penetration depths drawn uniformly (m) (default: the collection's range,
      so the controllers act where they were trained).
    - ``samples``: importance samples k per drag option (None: the controller's default).
    - ``controllers``: which of ``vhgpr``, ``homoscedastic``, ``heuristic`` (default: all
      three) and ``sparse-vhgpr`` to run.
    - ``replays``: reruns of each executed scoop in a copy of its world from just before it
      (:mod:`bucketfill.experiments.replays`), for the world-expected scores; 0: none.
    """

    episodes: int = 30
    targets: tuple[float, ...] = TARGETS
    depth_range: tuple[float, float] = (0.005, 0.05)
    samples: int | None = None
    controllers: tuple[str, ...] = CONTROLLERS
    seed: int = 0
    replays: int = 16
    data: DataSettings = field(default_factory=DataSettings)
    stats: StatsSettings = field(default_factory=StatsSettings)

    def __post_init__(self) -> None:
        _pos_int(self, "episodes", 1)
        check_replays(self.replays)
        _seed(self)
        _targets(self)
        _range(self, "depth_range")
        if self.samples is not None:
            _pos_int(self, "samples", 1)
        c = tuple(self.controllers)
        if not c or any(x not in CONTROLLER_NAMES for x in c) or len(set(c)) != len(c):
            raise InputError(f"controllers must be distinct names from {CONTROLLER_NAMES}, got "
                             f"{c}",
                             field="controllers")
        object.__setattr__(self, "controllers", c)


@dataclass(frozen=True)
class LearningCurveSettings:
    """Learning curves (seed Fig 4-3, 4-4): NMSE and NLPD on held-out trials against the
    training-set size, nested random subsets, VHGPR and the homoscedastic GP on the same points.

    - ``fill_sizes``: training sizes of the fill model; ``soil_sizes``: of each soil model.
    - ``holdout``: share of the trials held out (split by trial); ``max_eval_points``: held-out
      points evaluated at most per model; ``repeats``: independent subsets per size (averaged).
    - ``components``: encoder components (soil-state dimension).
    - ``fresh_trials``: fresh simulator trials (uniform random design, world seed stream
      ``fresh_seed``, the data set's world) every fit is scored on as well: a test set larger
      than the held-out share and independent of the data (0: none).
    """

    fill_sizes: tuple[int, ...] = (25, 50, 100, 175, 250)
    soil_sizes: tuple[int, ...] = (100, 250, 500, 1000)
    holdout: float = 0.2
    max_eval_points: int = 500
    repeats: int = 1
    components: int = 2
    fresh_trials: int = 250
    fresh_seed: int = 50
    seed: int = 0
    data: DataSettings = field(default_factory=DataSettings)

    def __post_init__(self) -> None:
        for name in ("fill_sizes", "soil_sizes"):
            sizes = tuple(getattr(self, name))
            if not sizes or any(isinstance(n, bool) or not isinstance(n, int) or n < 4
                                for n in sizes):
                raise InputError(f"{name} must be integers >= 4, got {sizes!r}", field=name)
            object.__setattr__(self, name, tuple(sorted(set(sizes))))
        if not 0.05 <= float(self.holdout) <= 0.5:
            raise InputError(f"holdout must be in [0.05, 0.5], got {self.holdout!r}",
                             field="holdout")
        _pos_int(self, "max_eval_points", 2)
        _pos_int(self, "repeats", 1)
        _pos_int(self, "components", 1)
        _pos_int(self, "fresh_trials", 0)
        if self.fresh_trials == 1:
            raise InputError("fresh_trials must be 0 (none) or at least 2, got 1",
                             field="fresh_trials")
        _pos_int(self, "fresh_seed", 0)
        _seed(self)


@dataclass(frozen=True)
class CostTraceSettings:
    """Predicted against actual scoop cost along one drag (seed Fig 4-5).

    One world (``seed``), penetrated to ``depth`` (m), dragged step by step to the end of the
    stroke. At every step the model's optimal scoop u_opt(s) and its predicted cost
    C_s(s, u_opt) are recorded; the actual cost E[(y − y_d)²] is estimated by running that scoop
    in ``replays`` copies of the world with fresh random streams. ``target``: y_d (fraction).
    """

    target: float = 0.65
    depth: float = 0.03
    replays: int = 12
    samples: int | None = None
    seed: int = 0
    data: DataSettings = field(default_factory=DataSettings)

    def __post_init__(self) -> None:
        t = float(self.target)
        if not (math.isfinite(t) and 0.0 < t <= MAX_TARGET_FILL):
            raise InputError(f"target must be a fill fraction in (0, {MAX_TARGET_FILL:g}], got "
                             f"{self.target!r}", field="target")
        d = float(self.depth)
        if not (math.isfinite(d) and d > 0):
            raise InputError(f"depth must be > 0 m, got {self.depth!r}", field="depth")
        _pos_int(self, "replays", 2)
        if self.samples is not None:
            _pos_int(self, "samples", 1)
        _seed(self)


@dataclass(frozen=True)
class HeteroExperimentSettings:
    """The heteroscedasticity study (seed Table 4.1): ``repeats`` trials per group."""

    repeats: int = 30
    seed: int = 0

    def __post_init__(self) -> None:
        _pos_int(self, "repeats", 2)
        _seed(self)
