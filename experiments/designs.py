"""Collection designs compared over several data seeds (``bucketfill experiment designs``).

One closed-loop run judges a design by one draw of its data: which trials are collected and
which of them the fill model gets moves a closed-loop figure by a point or more (measured: the
same focus design at 400 and 444 trials put seed 1's deep first-scoop bias at +0.7 and +4.9
points). This study runs every design at every seed of ``seeds`` (design and seed pair the
collections: a trial outside the focus is the same trial for every focus share,
:class:`~bucketfill.core.exploration.ExplorationSettings`) and reports per design:

- the closed loop with VHGPR alone (:func:`~bucketfill.experiments.closed_loop.run_closed_loop`,
  ``episodes`` per target): per seed the RMSE per target, its world-expected RMSE (every
  executed scoop rerun in its world, :mod:`bucketfill.experiments.replays`: the same states
  without the luck of each scoop's one draw), the prediction bias and 90 % coverage per
  target, the largest |bias| of the depth bins with at least 5 episodes, and whether every
  such bin lies within ±2.5 points (the issue's goal);
- the fill model at fixed states, free of the closed loop's choices: RMSE and bias (points) on
  ``fresh_trials`` fresh random trials of every kind (no focus) and on ``focus_trials`` fresh
  trials all drawn in the focus region (scooping straight after a deep penetration);
- the mean of each over the seeds, and per seed the difference to the first design (paired by
  seed), with its mean and standard error over the seeds.

Outputs in ``--out``: ``designs.json``, ``report.md``, and each run's closed-loop folder
``s<seed>_focus<share>/``.
"""

from __future__ import annotations

import math
import time
from collections.abc import Callable, Sequence
from dataclasses import asdict, dataclass
from pathlib import Path
from typing import Any

import numpy as np

from bucketfill.core.errors import InputError
from bucketfill.core.exploration import ExplorationSettings
from bucketfill.core.limits import check_targets
from bucketfill.experiments.report import Report, fmt
from bucketfill.experiments.settings import TARGETS, ClosedLoopSettings, DataSettings, target_key

Echo = Callable[[str], None]
BIN_GOAL = 2.5
"""The depth-bin goal (points): every bin with at least :data:`BIN_MIN_N` episodes within it."""
BIN_MIN_N = 5


def _quiet(_msg: str) -> None:
    return None


@dataclass(frozen=True)
class DesignSettings:
    """Sizes of the design study (see the module docstring): ``focus_shares`` the designs
    (the first is the reference of the paired differences), ``seeds`` the data seeds,
    ``trials`` / ``fill_points`` / ``soil_points`` each design's collection and models,
    ``episodes`` closed-loop episodes per target, ``fresh_trials`` and ``focus_trials`` the
    fixed-state test sets (collected once, seeds 50 and 51)."""

    focus_shares: tuple[float, ...] = (0.0, 0.1)
    seeds: tuple[int, ...] = (0, 1, 2, 3)
    trials: int = 400
    fill_points: int = 250
    soil_points: int = 1000
    episodes: int = 30
    targets: tuple[float, ...] = TARGETS
    fresh_trials: int = 250
    focus_trials: int = 150

    def __post_init__(self) -> None:
        if not self.focus_shares or len(set(self.focus_shares)) != len(self.focus_shares):
            raise InputError(f"focus_shares must be distinct shares, got {self.focus_shares!r}",
                             field="focus_shares")
        for share in self.focus_shares:
            ExplorationSettings(focus_share=share)  # raises on a bad share
        if not self.seeds or len(set(self.seeds)) != len(self.seeds) or any(
                isinstance(s, bool) or not isinstance(s, int) or s < 0 for s in self.seeds):
            raise InputError(f"seeds must be distinct non-negative integers, got {self.seeds!r}",
                             field="seeds")
        for name, low in (("trials", 4), ("fill_points", 2), ("soil_points", 2),
                          ("episodes", 1), ("fresh_trials", 1), ("focus_trials", 1)):
            v = getattr(self, name)
            if isinstance(v, bool) or not isinstance(v, int) or v < low:
                raise InputError(f"{name} must be an integer >= {low}, got {v!r}", field=name)
        check_targets(self.targets)


def max_bin_bias(bins: Sequence[dict[str, Any]], min_n: int = BIN_MIN_N) -> float | None:
    """The largest |bias| (points) of the depth bins with at least ``min_n`` episodes (None:
    no such bin)."""
    vals = [abs(float(b["bias"])) for b in bins
            if b.get("n", 0) >= min_n and b.get("bias") is not None
            and math.isfinite(float(b["bias"]))]
    return max(vals) if vals else None


def fill_scores(bundle: Any, records: Sequence[Any]) -> dict[str, float]:
    """RMSE and mean error (predicted − weighed, points) of ``bundle``'s fill model at the
    scoops of ``records`` (trial records), with n."""
    from bucketfill.models.training import fill_xy

    X, y = fill_xy(list(records), bundle.encoder, bundle.fill_inputs)
    mean, _ = bundle.fill_model.predict(X)
    err = 100.0 * (np.asarray(mean) - y)
    return {"n": int(y.size), "rmse": float(np.sqrt(np.mean(err**2))),
            "bias": float(err.mean())}


def run_scores(summary: dict[str, Any], targets: Sequence[float]) -> dict[str, Any]:
    """One run's closed-loop scores from its ``closed_loop.json`` content (VHGPR)."""
    v = summary["vhgpr"]
    keys = [target_key(t) for t in targets]
    worst = max_bin_bias(summary["bins"]["vhgpr"])
    world = [v[k].get("world") for k in keys]
    return {
        "rmse": {k: v[k]["rmse"] for k in keys},
        "world_rmse": {k: w["rmse"] if w else None for k, w in zip(keys, world, strict=True)},
        "mean_world_rmse": float(np.mean([w["rmse"] for w in world]))
        if all(world) else None,
        "pred_bias": {k: v[k]["pred_bias"] for k in keys},
        "coverage_90": {k: v[k]["coverage_90"] for k in keys},
        "mean_rmse": float(np.mean([v[k]["rmse"] for k in keys])),
        "max_bin_bias": worst,
        "bins_within_goal": worst is not None and worst <= BIN_GOAL,
    }


def _mean_se(x: Sequence[float]) -> dict[str, float | None]:
    a = np.asarray(x, dtype=float)
    return {"mean": float(a.mean()) if a.size else None,
            "se": float(a.std(ddof=1) / math.sqrt(a.size)) if a.size > 1 else None}


def _mean_or_none(x: Sequence[float | None]) -> float | None:
    """The mean of ``x``, ``None`` when any value is missing (runs without reruns)."""
    if not x or any(v is None for v in x):
        return None
    return float(np.mean([float(v) for v in x if v is not None]))


def _paired(a: dict[int, dict[str, Any]], b: dict[int, dict[str, Any]],
            get: Callable[[dict[str, Any]], float | None]) -> dict[str, Any]:
    """Per seed both designs ran, ``get(a) − get(b)`` (seeds where either is None left out),
    with the mean and standard error over the seeds."""
    per = []
    for seed in sorted(set(a) & set(b)):
        x, y = get(a[seed]), get(b[seed])
        if x is not None and y is not None:
            per.append(x - y)
    return {"per_seed": per, **_mean_se(per)}


def summarise(runs: dict[str, dict[int, dict[str, Any]]], targets: Sequence[float]
              ) -> dict[str, Any]:
    """Per design (key): means over its seeds, and the per-seed differences to the first
    design (mean RMSE over the targets, largest depth-bin |bias|, fresh-trial RMSEs), with
    mean and standard error."""
    keys = [target_key(t) for t in targets]
    designs = list(runs)
    out: dict[str, Any] = {}
    for d in designs:
        rs = runs[d]
        out[d] = {
            "seeds": sorted(rs),
            "rmse": {k: float(np.mean([r["closed_loop"]["rmse"][k] for r in rs.values()]))
                     for k in keys},
            "mean_rmse": float(np.mean([r["closed_loop"]["mean_rmse"] for r in rs.values()])),
            "mean_world_rmse": _mean_or_none([r["closed_loop"].get("mean_world_rmse")
                                              for r in rs.values()]),
            "abs_pred_bias": {k: float(np.mean([abs(r["closed_loop"]["pred_bias"][k])
                                                for r in rs.values()])) for k in keys},
            "seeds_bins_within_goal": sum(bool(r["closed_loop"]["bins_within_goal"])
                                          for r in rs.values()),
            "fresh_rmse": float(np.mean([r["fresh"]["rmse"] for r in rs.values()])),
            "focus_rmse": float(np.mean([r["focus"]["rmse"] for r in rs.values()])),
        }
        if d != designs[0]:
            ref = runs[designs[0]]
            out[d]["vs_first"] = {
                "mean_rmse": _paired(rs, ref, lambda r: r["closed_loop"]["mean_rmse"]),
                "mean_world_rmse": _paired(rs, ref,
                                           lambda r: r["closed_loop"].get("mean_world_rmse")),
                "max_bin_bias": _paired(rs, ref, lambda r: r["closed_loop"]["max_bin_bias"]),
                "fresh_rmse": _paired(rs, ref, lambda r: r["fresh"]["rmse"]),
                "focus_rmse": _paired(rs, ref, lambda r: r["focus"]["rmse"]),
            }
    return out


def design_key(share: float) -> str:
    return f"focus {share:g}"


def run_designs(out: str | Path, settings: DesignSettings, *, progress: bool = False,
                echo: Echo = _quiet) -> dict[str, Any]:
    """Run the study into ``out`` (see the module docstring); returns ``designs.json``'s
    content."""
    from bucketfill.core.trials import TrialDataset
    from bucketfill.experiments.closed_loop import run_closed_loop
    from bucketfill.experiments.data import load_controllers
    from bucketfill.sim.collector import collect

    s = settings
    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    t_all = time.perf_counter()
    tests = {}
    for name, n, seed, share in (("fresh", s.fresh_trials, 50, 0.0),
                                 ("focus", s.focus_trials, 51, 1.0)):
        path = out / f"test_{name}"
        collect(path, n, seed=seed, settings=ExplorationSettings(focus_share=share),
                progress=progress)
        tests[name] = list(TrialDataset(path))
    runs: dict[str, dict[int, dict[str, Any]]] = {}
    for share in s.focus_shares:
        key = design_key(share)
        runs[key] = {}
        for seed in s.seeds:
            t = time.perf_counter()
            cl = ClosedLoopSettings(
                episodes=s.episodes, targets=s.targets, controllers=("vhgpr",), seed=seed,
                data=DataSettings(trials=s.trials, fill_points=s.fill_points,
                                  soil_points=s.soil_points, seed=seed, focus_share=share))
            res = run_closed_loop(out / f"s{seed}_focus{share:g}", cl, progress=progress,
                                  echo=_quiet)
            bundle = load_controllers(res.out / "models", kinds=("vhgpr",))["vhgpr"]
            runs[key][seed] = {"closed_loop": run_scores(res.summary, s.targets),
                               **{k: fill_scores(bundle, recs) for k, recs in tests.items()}}
            r = runs[key][seed]
            echo(f"[designs] {key} seed {seed}: RMSE " + " / ".join(
                f"{fmt(v)}" for v in r["closed_loop"]["rmse"].values())
                + f", worst depth bin {fmt(r['closed_loop']['max_bin_bias'])}, fresh RMSE "
                f"{r['fresh']['rmse']:.2f} / focus region {r['focus']['rmse']:.2f} "
                f"({time.perf_counter() - t:.0f} s)")
    result = {"settings": asdict(s), "runs": {k: {str(sd): v for sd, v in r.items()}
                                              for k, r in runs.items()},
              "summary": summarise(runs, s.targets), "seconds": time.perf_counter() - t_all}
    report = Report(out, "Collection designs over data seeds")
    report.json("designs.json", result)
    _write_report(report, s, result)
    report.write()
    return result


def designs_table(result: dict[str, Any]) -> str:
    """The summary as text: per design the mean RMSE per target, mean |prediction bias|,
    seeds with every depth bin within the goal, fresh-trial RMSEs, and the paired
    differences to the first design."""
    s = result["settings"]
    keys = [target_key(t) for t in s["targets"]]
    n = len(s["seeds"])
    lines = [f"{'design':<12} " + " ".join(f"RMSE {k:>3}" for k in keys)
             + f"  {'world':>6}  {'|bias|':>6}  {'bins ok':>7}  {'fresh':>6}  {'focus':>6}"]
    for d, v in result["summary"].items():
        world = v.get("mean_world_rmse")
        lines.append(f"{d:<12} " + " ".join(f"{v['rmse'][k]:8.2f}" for k in keys)
                     + f"  {'-' if world is None else f'{world:.2f}':>6}"
                     + f"  {np.mean(list(v['abs_pred_bias'].values())):6.2f}"
                     + f"  {v['seeds_bins_within_goal']:>3}/{n:<3}  {v['fresh_rmse']:6.2f}"
                     + f"  {v['focus_rmse']:6.2f}")
    for d, v in result["summary"].items():
        if "vs_first" not in v:
            continue
        parts = []
        for name, dd in v["vs_first"].items():
            se = "" if dd["se"] is None else f" ± {dd['se']:.2f}"
            parts.append(f"{name} {fmt(dd['mean'])}{se}")
        lines.append(f"{d} − {next(iter(result['summary']))}, mean over seeds: "
                     + ", ".join(parts))
    return "\n".join(lines)


def _write_report(report: Report, s: DesignSettings, result: dict[str, Any]) -> None:
    report.section("Settings", f"focus shares {list(s.focus_shares)}, seeds {list(s.seeds)}, "
                   f"{s.trials} trials, fill n {s.fill_points}, soil n {s.soil_points}, "
                   f"{s.episodes} episodes per target (VHGPR), fresh trials {s.fresh_trials} "
                   f"(seed 50) and {s.focus_trials} in the focus region (seed 51); "
                   f"{result['seconds']:.0f} s.")
    report.section("Summary", "```\n" + designs_table(result) + "\n```")
    rows = []
    for d, rs in result["runs"].items():
        for seed, r in rs.items():
            c = r["closed_loop"]
            rows.append([d, seed, *(fmt(x) for x in c["rmse"].values()),
                         *(fmt(x) for x in c["pred_bias"].values()),
                         fmt(c["max_bin_bias"]), f"{r['fresh']['rmse']:.2f}",
                         f"{r['focus']['rmse']:.2f}"])
    keys = [target_key(t) for t in s.targets]
    report.section("Per seed")
    report.table(["design", "seed", *(f"RMSE {k}" for k in keys),
                  *(f"bias {k}" for k in keys), "worst bin", "fresh RMSE", "focus RMSE"], rows)
