"""Closed-loop fill control (seed Fig 4-6): VHGPR, homoscedastic GP and volume-swept heuristic
controllers on the same seeded simulated worlds, at each target fill factor.

Each episode is one trial of the edge client's dig loop (:class:`bucketfill.client.loop.DigLoop`)
on the simulated rig (:mod:`bucketfill.client.backends.sim`): a fresh world seeded by the plan,
penetrate to the plan's depth (drawn uniformly in ``depth_range``), observe → decide → drag one
step until the controller scoops (or the stroke is spent), scoop, weigh with the wrist sensor.
The GP controllers decide in process (:class:`~bucketfill.experiments.controllers.
BundleController` over a bundle set trained by :func:`bucketfill.models.training.
train_bundle_set` on the same data, ``model_kind`` ``vhgpr`` or ``homoscedastic``); the
heuristic is :class:`bucketfill.client.loop.HeuristicController`. Every episode is logged in
``closed_loop_log.sqlite`` (the edge client's trial store).

Outputs in the report folder: ``closed_loop.json`` ({controller: {target percent: {n, mean, std,
rmse, within_10, the prediction scores, world}}, bins}, fill in percent of struck capacity,
``within_10`` a share in [0, 1]; see :mod:`bucketfill.experiments.stats` for the definitions;
``world`` the world-expected scores of :mod:`bucketfill.experiments.replays`, ``null`` with
``replays`` 0), ``closed_loop_details.json`` (bootstrap intervals, paired RMSE differences,
realised and world-expected, every episode with its reruns, the reachability numbers, the goals),
``closed_loop_hist.png``, ``closed_loop_rmse.png`` and ``report.md``.
"""

from __future__ import annotations

import math
import time
from collections.abc import Callable
from dataclasses import asdict, dataclass
from pathlib import Path
from typing import Any

import numpy as np

from bucketfill.core.errors import InputError
from bucketfill.core.geometry import DepthMapSpec
from bucketfill.core.rig import RigSpec
from bucketfill.core.trials import TrialDataset
from bucketfill.experiments.controllers import BundleController, RecordingController
from bucketfill.experiments.data import ensure_data, load_controllers, train_controllers
from bucketfill.experiments.replays import (
    ReplayingSimRobot,
    attach_replays,
    noise_tracking,
    world_scores,
)
from bucketfill.experiments.report import Report, fmt, new_figure, text_table
from bucketfill.experiments.settings import ClosedLoopSettings, StatsSettings, target_key
from bucketfill.experiments.stats import (
    mean_interval,
    paired_rmse_difference,
    proportion_interval,
    sd_interval,
    summarise,
)
from bucketfill.models.bundleset import ControllerBundle
from bucketfill.sim.params import WorldParams

Echo = Callable[[str], None]
GOAL_MEAN_POINTS = 3.0
GOAL_RMSE_POINTS = 8.0
COLOURS = {"vhgpr": "tab:blue", "homoscedastic": "tab:orange", "heuristic": "tab:green"}


@dataclass
class ClosedLoopResult:
    """Per controller and target key: statistics (percent, with ``ci``); every episode; the
    summary ``closed_loop.json`` content; goals; timings (s)."""

    stats: dict[str, dict[str, dict[str, Any]]]
    episodes: list[dict[str, Any]]
    summary: dict[str, dict[str, dict[str, Any]]]
    goals: dict[str, Any]
    timings: dict[str, float]
    out: Path

    def table(self) -> str:
        return results_table(self.stats, self.episodes)


def _print(msg: str) -> None:
    print(msg, flush=True)


def _episode_record(ctrl: str, ep: int, plan: Any, outcome: Any,
                    logs: list[dict[str, Any]]) -> dict[str, Any]:
    last = logs[-1] if logs else {}
    lat = [float(x["latency_s"]) for x in logs if "latency_s" in x]
    pvar = last.get("predicted_var")
    nvar = last.get("noise_var")
    return {
        "controller": ctrl, "target": plan.target, "episode": ep, "depth": plan.depth,
        "seed": plan.seed, "status": outcome.status, "fill": outcome.fill_factor,
        "drags": outcome.drags, "decisions": outcome.decisions,
        "predicted_fill": last.get("predicted_fill"),
        "predicted_sd": math.sqrt(pvar) if pvar is not None and pvar >= 0 else None,
        "noise_sd": math.sqrt(nvar) if nvar is not None and nvar >= 0 else None,
        "interval_90": last.get("interval_90"),
        "action": last.get("action"), "decision_s": lat, "faults": list(outcome.faults),
        "elapsed_s": outcome.elapsed_s,
    }


def prediction_scores(episodes: list[dict[str, Any]]) -> dict[str, Any]:
    """How the model's own prediction of the executed scoop compared with the fill it got, over
    ``episodes`` (records of :func:`_episode_record`, fills as fractions): ``pred_bias`` (mean of
    predicted − realised, points), ``pred_err_sd`` (their sd, n − 1, points), ``coverage_90``
    (share of episodes whose fill lies in the logged central 90 % predictive interval; ``None``
    when the model logs no interval, e.g. the deterministic heuristic), ``n_scored``; with
    their 95 % intervals, so that a score outside its goal can be told from the sampling error
    of n episodes (at n = 30 a perfectly calibrated 90 % interval covers 26 to 28 of them, a
    share within 0.85–0.95, only 64 % of the time): ``pred_bias_ci`` (Student t),
    ``pred_err_sd_ci`` (chi-square) and ``coverage_90_ci`` (Wilson score interval of the
    binomial share). ``foreseen_miss``: how many of them the model saw coming — the target
    outside the 90 % interval of the very scoop it ran (a target out of reach from that state,
    e.g. 0.95 after a full stroke at a few millimetres; None without intervals), and
    ``rmse_unforeseen`` the RMSE to the target (points) of the others: the figure of the
    episodes the model expected to hit (the goals stay on every episode)."""
    scored = [e for e in episodes
              if e.get("fill") is not None and e.get("predicted_fill") is not None]
    pairs = [(e["predicted_fill"], e["fill"], e.get("interval_90")) for e in scored]
    err = np.array([100.0 * (p - y) for p, y, _ in pairs])
    inside = [lo <= y <= hi for _, y, iv in pairs if iv is not None for lo, hi in [iv]]
    covered = bool(inside) and len(inside) == len(pairs)
    judged = covered and all(e.get("target") is not None for e in scored)
    foreseen = [not e["interval_90"][0] <= e["target"] <= e["interval_90"][1]
                for e in scored] if judged else []
    rest = np.array([100.0 * (e["fill"] - e["target"])
                     for e, f in zip(scored, foreseen, strict=True) if not f]
                    ) if judged else np.array([])
    return {
        "foreseen_miss": int(sum(foreseen)) if judged else None,
        "rmse_unforeseen": float(np.sqrt(np.mean(rest**2))) if rest.size else None,
        "pred_bias": float(err.mean()) if err.size else None,
        "pred_err_sd": float(err.std(ddof=1)) if err.size > 1 else None,
        "coverage_90": float(np.mean(inside)) if covered else None,
        "n_scored": int(err.size),
        "pred_bias_ci": mean_interval(err) if err.size > 1 else None,
        "pred_err_sd_ci": sd_interval(err) if err.size > 1 else None,
        "coverage_90_ci": proportion_interval(int(sum(inside)), len(inside)) if covered
        else None,
    }


def depth_bins(episodes: list[dict[str, Any]], depth_range: tuple[float, float],
               n_bins: int = 5) -> list[dict[str, Any]]:
    """Prediction bias (mean of predicted − realised, points) in ``n_bins`` equal-width bins of
    the penetration depth over ``depth_range`` (m): [{depth_lo, depth_hi, n, bias,
    world_bias}] (``bias`` ``None`` in an empty bin; ``world_bias`` the mean of predicted −
    world mean over the bin's replayed episodes, ``None`` without replays). The last bin
    includes its upper edge."""
    edges = np.linspace(depth_range[0], depth_range[1], n_bins + 1)
    out = []
    for i in range(n_bins):
        lo, hi = float(edges[i]), float(edges[i + 1])
        inside = [e for e in episodes
                  if e.get("fill") is not None and e.get("predicted_fill") is not None
                  and (lo <= e["depth"] < hi or (i == n_bins - 1 and e["depth"] == hi))]
        errs = [100.0 * (e["predicted_fill"] - e["fill"]) for e in inside]
        world = [100.0 * (e["predicted_fill"] - e["replays"]["mean"]) for e in inside
                 if e.get("replays")]
        out.append({"depth_lo": lo, "depth_hi": hi, "n": len(errs),
                    "bias": float(np.mean(errs)) if errs else None,
                    "world_bias": float(np.mean(world)) if world else None})
    return out


def depth_bins_by_controller(episodes: list[dict[str, Any]], s: ClosedLoopSettings
                             ) -> dict[str, list[dict[str, Any]]]:
    """:func:`depth_bins` of each controller's episodes over the settings' depth range."""
    return {c: depth_bins([e for e in episodes if e["controller"] == c], s.depth_range)
            for c in s.controllers}


def _reachability(data: Path | None, params: WorldParams,
                  targets: tuple[float, ...]) -> dict[str, Any]:
    """What the world and the training data say about each target (percent)."""
    out: dict[str, Any] = {"heaped_fill_max": 100.0 * float(params.heaped_fill_max)}
    if data is None:
        return out
    recs = list(TrialDataset(data))
    y = 100.0 * np.array([r.fill_factor for r in recs])
    steps = np.array([len(r.drag_lengths) for r in recs])
    out["training_fill"] = {
        "n": int(y.size), "min": float(y.min()), "p05": float(np.percentile(y, 5)),
        "median": float(np.median(y)), "p95": float(np.percentile(y, 95)),
        "max": float(y.max()),
    }
    out["training_within_10"] = {target_key(t): float(np.mean(np.abs(y - 100 * t) <= 10))
                                 for t in targets}
    full = steps >= steps.max() - 1
    out["training_fill_long_drags"] = {
        "n": int(full.sum()), "median": float(np.median(y[full])),
        "max": float(y[full].max()),
    }
    return out


def _goals(stats: dict[str, dict[str, dict[str, Any]]],
           targets: tuple[float, ...]) -> dict[str, Any]:
    keys = [target_key(t) for t in targets]
    g: dict[str, Any] = {}
    v = stats.get("vhgpr")
    if v is None:
        return g
    if "heuristic" in stats:
        g["vhgpr_rmse_below_heuristic_every_target"] = all(
            v[k]["rmse"] < stats["heuristic"][k]["rmse"] for k in keys)
    if "homoscedastic" in stats:
        mv = float(np.mean([v[k]["rmse"] for k in keys]))
        mh = float(np.mean([stats["homoscedastic"][k]["rmse"] for k in keys]))
        g["vhgpr_mean_rmse"] = mv
        g["homoscedastic_mean_rmse"] = mh
        g["vhgpr_rmse_below_homoscedastic_on_average"] = mv < mh
    g["vhgpr_mean_within_3_points_every_target"] = all(
        abs(v[k]["mean"] - 100 * t) <= GOAL_MEAN_POINTS for k, t in zip(keys, targets,
                                                                        strict=True))
    g["vhgpr_rmse_at_most_8_points_every_target"] = all(
        v[k]["rmse"] <= GOAL_RMSE_POINTS for k in keys)
    return g


GOAL_STATE_RMSE = 4.0
GOAL_STATE_ABS_BIAS = 1.5
GOAL_STATE_ERR_SD = 3.0
GOAL_STATE_COVERAGE = (0.85, 0.95)
GOAL_STATE_BIN_BIAS = 2.5
GOAL_STATE_BIN_MIN_N = 5
"""The per-state goals of VHGPR in the closed loop (points; coverage a share; bins with at
least ``GOAL_STATE_BIN_MIN_N`` episodes)."""


def _every(test: Callable[[Any], bool], values: list[Any]) -> bool | None:
    """``test`` holds for every value; ``None`` without values or with a missing one."""
    if not values or any(x is None for x in values):
        return None
    return all(test(x) for x in values)


def state_goals(stats: dict[str, dict[str, dict[str, Any]]],
                bins: dict[str, list[dict[str, Any]]],
                paired: dict[str, dict[str, Any]], world_paired: dict[str, dict[str, Any]],
                targets: tuple[float, ...]) -> dict[str, bool | None]:
    """VHGPR against the per-state goals at every target, once on the realised episodes and
    once world-expected (``world_`` keys, from the reruns; ``None`` without them): RMSE,
    |prediction bias|, prediction error sd, 90 % coverage, every depth bin with enough episodes
    within the bin goal, and the RMSE resolvably below each other controller's (the paired 95 %
    interval below 0) at every target. Empty without a VHGPR controller."""
    v = stats.get("vhgpr")
    if v is None:
        return {}
    keys = [target_key(t) for t in targets]
    lo_cov, hi_cov = GOAL_STATE_COVERAGE
    realised = [v[k]["prediction"] | {"rmse": v[k]["rmse"]} for k in keys]
    world: list[dict[str, Any]] = [v[k]["world"] for k in keys if v[k].get("world")]
    out: dict[str, bool | None] = {}
    for prefix, cells, names, bias_key, pairs in (
            ("", realised, ("pred_bias", "pred_err_sd"), "bias", paired),
            ("world_", world if len(world) == len(keys) else [], ("bias", "err_sd"),
             "world_bias",
             world_paired)):
        out[f"{prefix}rmse_at_most_{GOAL_STATE_RMSE:g}_every_target"] = _every(
            lambda x: x <= GOAL_STATE_RMSE, [c["rmse"] for c in cells])
        out[f"{prefix}abs_pred_bias_at_most_{GOAL_STATE_ABS_BIAS:g}_every_target"] = _every(
            lambda x: abs(x) <= GOAL_STATE_ABS_BIAS, [c[names[0]] for c in cells])
        out[f"{prefix}pred_err_sd_at_most_{GOAL_STATE_ERR_SD:g}_every_target"] = _every(
            lambda x: x <= GOAL_STATE_ERR_SD, [c[names[1]] for c in cells])
        out[f"{prefix}coverage_90_within_{lo_cov:g}_{hi_cov:g}_every_target"] = _every(
            lambda x: lo_cov <= x <= hi_cov, [c["coverage_90"] for c in cells])
        judged = [b.get(bias_key) for b in bins.get("vhgpr", [])
                  if b["n"] >= GOAL_STATE_BIN_MIN_N]
        out[f"{prefix}depth_bins_within_{GOAL_STATE_BIN_BIAS:g}"] = _every(
            lambda x: abs(x) <= GOAL_STATE_BIN_BIAS, judged)
        for other, per in pairs.items():
            out[f"{prefix}vhgpr_below_{other}_every_target"] = _every(
                lambda d: d["ci"][1] < 0, [per.get(k) for k in keys])
    return out


def _interval(ci: list[float] | None, digits: int = 2) -> str:
    return "-" if ci is None else f"[{ci[0]:.{digits}f}, {ci[1]:.{digits}f}]"


def pooled_calibration(episodes: list[dict[str, Any]], controllers: tuple[str, ...]
                       ) -> dict[str, dict[str, Any]]:
    """:func:`prediction_scores` per controller over every target's episodes together: the
    model's calibration with ~1/sqrt(targets) of one target's sampling error."""
    return {c: prediction_scores([e for e in episodes if e["controller"] == c])
            for c in controllers}


def results_table(stats: dict[str, dict[str, dict[str, Any]]],
                  episodes: list[dict[str, Any]]) -> str:
    """The printed table: per target and controller, n, mean, std, RMSE, share within ±10
    (percent / share) with 95 % bootstrap intervals, mean drags and seconds per decision."""
    header = ["target", "controller", "n", "mean [95% CI]", "std", "RMSE [95% CI]",
              "within ±10 [95% CI]", "pred bias", "pred err sd", "cov 90", "cov 90 95% CI",
              "foreseen miss", "RMSE others", "drags", "s/decision"]
    rows = []
    keys = sorted({k for c in stats.values() for k in c}, key=float)
    for k in keys:
        for ctrl, per in stats.items():
            st = per[k]
            eps = [e for e in episodes if e["controller"] == ctrl
                   and target_key(e["target"]) == k]
            lat = [x for e in eps for x in e["decision_s"]]
            rows.append([
                f"{k} %", ctrl, st["n"],
                f"{fmt(st['mean'])} [{fmt(st['ci']['mean'][0])}, {fmt(st['ci']['mean'][1])}]",
                fmt(st["std"]),
                f"{fmt(st['rmse'])} [{fmt(st['ci']['rmse'][0])}, {fmt(st['ci']['rmse'][1])}]",
                f"{fmt(st['within_10'], 2)} [{fmt(st['ci']['within_10'][0], 2)}, "
                f"{fmt(st['ci']['within_10'][1], 2)}]",
                *(fmt(v, nd) if v is not None else "-" for v, nd in (
                    (st.get("prediction", {}).get("pred_bias"), 1),
                    (st.get("prediction", {}).get("pred_err_sd"), 1),
                    (st.get("prediction", {}).get("coverage_90"), 2))),
                _interval(st.get("prediction", {}).get("coverage_90_ci")),
                *(fmt(v, nd) if v is not None else "-" for v, nd in (
                    (st.get("prediction", {}).get("foreseen_miss"), 0),
                    (st.get("prediction", {}).get("rmse_unforeseen"), 1))),
                fmt(np.mean([e["drags"] for e in eps]) if eps else math.nan),
                fmt(np.mean(lat) if lat else math.nan, 2),
            ])
    return text_table(header, rows)


def _histograms(report: Report, episodes: list[dict[str, Any]], controllers: tuple[str, ...],
                targets: tuple[float, ...]) -> None:
    fig, axes = new_figure(ncols=len(targets), nrows=len(controllers), size=(3.6, 2.4))
    bins = np.arange(0, 141, 5)
    for i, ctrl in enumerate(controllers):
        for j, t in enumerate(targets):
            ax = axes[i][j]
            y = [100 * e["fill"] for e in episodes if e["controller"] == ctrl
                 and e["target"] == t and e["fill"] is not None]
            ax.hist(y, bins=bins, color=COLOURS.get(ctrl, "grey"), alpha=0.85)
            ax.axvspan(100 * t - 10, 100 * t + 10, color="grey", alpha=0.15)
            ax.axvline(100 * t, color="k", lw=1)
            ax.set_title(f"{ctrl}, target {target_key(t)} %", fontsize=9)
            if i == len(controllers) - 1:
                ax.set_xlabel("fill factor (% of struck capacity)")
            if j == 0:
                ax.set_ylabel("episodes")
    fig.tight_layout()
    report.figure("closed_loop_hist.png", fig,
                  "Achieved fill factors per controller (rows) and target (columns); the line is "
                  "the target, the band ±10 points (cf. seed Fig 4-6).")


def _rmse_plot(report: Report, stats: dict[str, dict[str, dict[str, Any]]],
               targets: tuple[float, ...]) -> None:
    fig, axes = new_figure(ncols=2, size=(4.6, 3.4))
    x = np.arange(len(targets))
    width = 0.8 / max(1, len(stats))
    for i, (ctrl, per) in enumerate(stats.items()):
        for ax, stat in zip(axes[0], ("rmse", "mean"), strict=True):
            vals = np.array([per[target_key(t)][stat] for t in targets])
            lo = np.array([per[target_key(t)]["ci"][stat][0] for t in targets])
            hi = np.array([per[target_key(t)]["ci"][stat][1] for t in targets])
            err = np.vstack([np.maximum(vals - lo, 0), np.maximum(hi - vals, 0)])
            ax.bar(x + (i - (len(stats) - 1) / 2) * width, vals, width, yerr=err, capsize=3,
                   label=ctrl, color=COLOURS.get(ctrl, "grey"))
    axes[0][0].axhline(GOAL_RMSE_POINTS, color="k", ls="--", lw=1, label="goal 8 points")
    axes[0][0].set_ylabel("RMSE to target (points)")
    axes[0][1].scatter(x, [100 * t for t in targets], marker="_", s=600, color="k",
                       label="target", zorder=3)
    axes[0][1].set_ylabel("mean fill factor (%)")
    for ax in axes[0]:
        ax.set_xticks(x, [f"{target_key(t)} %" for t in targets])
        ax.set_xlabel("target")
        ax.legend(fontsize=7)
    fig.tight_layout()
    report.figure("closed_loop_rmse.png", fig,
                  "RMSE to target and mean fill per controller with 95 % bootstrap intervals.")


def run_closed_loop(out: str | Path, settings: ClosedLoopSettings, *,
                    data: str | Path | None = None, bundles: str | Path | None = None,
                    trained: dict[str, ControllerBundle] | None = None,
                    progress: bool = True, echo: Echo = _print) -> ClosedLoopResult:
    """Run the closed-loop experiment into the report folder ``out`` (see the module docstring).

    ``data``: a trial data set to train on (default: collect ``settings.data.trials`` into
    ``out/trials``); ``bundles``: a root holding trained ``vhgpr/`` and ``homoscedastic/``
    bundle sets to use instead of training (then ``data`` defaults to their training data);
    ``trained``: already loaded bundle sets by kind (used by ``experiment all``).
    """
    s = settings
    out = Path(out)
    report = Report(out, "Closed-loop fill control on the simulator")
    timings: dict[str, float] = {}
    t_all = time.perf_counter()
    t = time.perf_counter()
    models, data_path = _models_and_data(out, s, data, bundles, trained, progress, echo)
    timings["data_and_training"] = time.perf_counter() - t
    params, rig = _simulated_rig(s, data_path, models)
    episodes = _run_episodes(out, s, params, rig, models, timings, progress, echo)
    stats, summary, paired, model_floor = _score(s, episodes, tuple(models))
    reach = _reachability(data_path, params, s.targets)
    world_paired = paired_vs_vhgpr(s, episodes, world_sq)
    tracking = {c: noise_tracking([e for e in episodes if e["controller"] == c])
                for c in s.controllers}
    goals = _goals(stats, s.targets)
    goals.update(state_goals(stats, summary["bins"], paired, world_paired, s.targets))
    timings["total"] = time.perf_counter() - t_all

    report.json("closed_loop.json", summary)
    report.json("closed_loop_details.json", {
        "settings": asdict(s), "stats": stats, "paired_rmse_vs_vhgpr": paired,
        "paired_world_rmse_vs_vhgpr": world_paired, "noise_tracking": tracking,
        "model_predicted": model_floor, "reachability": reach, "goals": goals,
        "calibration_pooled": pooled_calibration(episodes, s.controllers),
        "timings_s": timings, "episodes": episodes,
        "bundles": {k: {"name": b.name, "version": b.version, "metrics": b.metrics}
                    for k, b in models.items()},
        "data": str(data_path) if data_path is not None else None,
    })
    _write_report(report, s, stats, episodes, paired, model_floor, reach, goals, timings,
                  world_paired, tracking)
    _histograms(report, episodes, s.controllers, s.targets)
    _rmse_plot(report, stats, s.targets)
    report.write()
    return ClosedLoopResult(stats=stats, episodes=episodes, summary=summary, goals=goals,
                            timings=timings, out=out)


def _models_and_data(out: Path, s: ClosedLoopSettings, data: str | Path | None,
                     bundles: str | Path | None, trained: dict[str, ControllerBundle] | None,
                     progress: bool, echo: Echo
                     ) -> tuple[dict[str, ControllerBundle], Path | None]:
    """The GP controllers' bundle sets by kind (given, loaded from ``bundles`` or trained) and
    the data set they were trained on (``None`` when it is not known)."""
    kinds = tuple(c for c in s.controllers if c != "heuristic")
    models: dict[str, ControllerBundle] = {}
    if trained is not None:
        models = {k: trained[k] for k in kinds}
    elif bundles is not None and kinds:
        models = load_controllers(bundles, kinds)
    data_path: Path | None = None
    if data is not None or not models:
        data_path = ensure_data(out, data, s.data, progress=progress, echo=echo)
    else:
        guess = Path(next(iter(models.values())).manifest.get("training", {}).get("data_dir", ""))
        data_path = guess if (guess / "manifest.json").is_file() else None
    if kinds and not models:
        assert data_path is not None
        models = train_controllers(data_path, out / "models", s.data, kinds, echo=echo)
    return models, data_path


def _simulated_rig(s: ClosedLoopSettings, data_path: Path | None,
                   models: dict[str, ControllerBundle]) -> tuple[WorldParams, RigSpec]:
    """The world the episodes run in and its rig: the data set's (else the first bundle set's
    rig), checked against the bundles' depth maps and the settings' depth range."""
    if data_path is not None:
        ds = TrialDataset(data_path)
        params = WorldParams.from_dict(ds.manifest["world"]) if ds.manifest.get("world") \
            else WorldParams()
        spec = DepthMapSpec.from_dict(ds.manifest["depth_map"])
    elif models:
        bundle_rig = next(iter(models.values())).rig
        params, spec = WorldParams.from_rig(bundle_rig), bundle_rig.spec
    else:
        params, spec = WorldParams(), DepthMapSpec()
    rig = RigSpec.from_world_params(params, spec=spec)
    for kind, b in models.items():
        if tuple(b.depth_map_shape) != spec.shape:
            raise InputError(f"the {kind} bundle's depth maps are {b.depth_map_shape}, the "
                             f"rig's {spec.shape}", field="bundles")
    lo, hi = s.depth_range
    if lo < rig.depth_range[0] or hi > rig.depth_range[1]:
        raise InputError(f"depth range {s.depth_range} m outside the world's "
                         f"{rig.depth_range} m", field="depth_range")
    return params, rig


def _run_episodes(out: Path, s: ClosedLoopSettings, params: WorldParams, rig: RigSpec,
                  models: dict[str, ControllerBundle], timings: dict[str, float],
                  progress: bool, echo: Echo) -> list[dict[str, Any]]:
    """Every controller on the same seeded worlds and depths at every target, through the dig
    loop on the simulated rig, logged in ``closed_loop_log.sqlite``; one record per episode
    (:func:`_episode_record`); each controller's wall time into ``timings``."""
    from bucketfill.client.loop import DigLoop, TrialPlan, make_plans
    from bucketfill.client.store import TrialStore
    from bucketfill.sim.devices import SimDepthCamera, SimRig

    base = make_plans(rig, s.targets[0], s.episodes, depth_range=s.depth_range, seed=s.seed)
    plans = {t: [TrialPlan(t, p.depth, p.seed) for p in base] for t in s.targets}
    sim = SimRig(seed=s.seed, params=params)
    robot, camera = ReplayingSimRobot(rig=sim), SimDepthCamera(rig=sim)

    def reset(plan: TrialPlan) -> None:
        sim.reset(plan.seed)
        robot.forget()

    log_path = out / "closed_loop_log.sqlite"
    for suffix in ("", "-wal", "-shm"):
        Path(f"{log_path}{suffix}").unlink(missing_ok=True)
    episodes: list[dict[str, Any]] = []
    with TrialStore(log_path) as store, robot, camera:
        for ctrl_name in s.controllers:
            ctrl = RecordingController(_controller(ctrl_name, rig, models, s))
            loop = DigLoop(robot, camera, store, ctrl, rig, fallback="stop",
                           prepare_trial=reset,
                           run_config={"command": "experiment closed-loop",
                                       "controller": ctrl_name},
                           run_seed=s.seed)
            t = time.perf_counter()
            replay_s = 0.0
            total = len(s.targets) * s.episodes
            bar = None
            if progress:
                from tqdm import tqdm

                bar = tqdm(total=total, unit="episode", desc=f"closed-loop {ctrl_name}")
            try:
                for target in s.targets:
                    for ep, plan in enumerate(plans[target]):
                        outcome = loop.run_trial(plan)
                        logs = ctrl.trials[-1] if ctrl.trials else []
                        rec = _episode_record(ctrl_name, ep, plan, outcome, logs)
                        replay_s += attach_replays(rec, robot, s.replays, plan.seed)
                        episodes.append(rec)
                        if bar is not None:
                            bar.update(1)
                            if outcome.fill_factor is not None:
                                bar.set_postfix(target=target, fill=f"{outcome.fill_factor:.3f}")
            finally:
                if bar is not None:
                    bar.close()
            timings[f"run_{ctrl_name}"] = time.perf_counter() - t
            if s.replays:
                timings[f"replays_{ctrl_name}"] = replay_s
            echo(f"[closed-loop] {ctrl_name}: {total} episodes in "
                 f"{timings[f'run_{ctrl_name}']:.1f} s")
    return episodes


def _controller(name: str, rig: RigSpec, models: dict[str, ControllerBundle],
                s: ClosedLoopSettings) -> Any:
    """The controller called ``name``: the heuristic, or a GP bundle set deciding in process."""
    from bucketfill.client.loop import HeuristicController

    if name == "heuristic":
        return HeuristicController(rig)
    return BundleController(models[name], name=name, samples=s.samples)


def _score(s: ClosedLoopSettings, episodes: list[dict[str, Any]], kinds: tuple[str, ...]
           ) -> tuple[dict[str, dict[str, dict[str, Any]]], dict[str, Any],
                      dict[str, dict[str, Any]], dict[str, dict[str, Any]]]:
    """Per controller and target: the statistics (with the prediction scores), the summary of
    ``closed_loop.json`` (with the depth bins), the paired RMSE differences against VHGPR and
    what the GP models predicted at the scoops they ran."""
    stats: dict[str, dict[str, dict[str, Any]]] = {}
    for ctrl_name in s.controllers:
        stats[ctrl_name] = {}
        for t in s.targets:
            fills = [e["fill"] for e in episodes if e["controller"] == ctrl_name
                     and e["target"] == t and e["fill"] is not None]
            stats[ctrl_name][target_key(t)] = summarise(fills, t, s.stats)
    summary: dict[str, Any] = {
        c: {k: {f: v[f] for f in ("n", "mean", "std", "rmse", "within_10")}
            for k, v in per.items()} for c, per in stats.items()}
    for ctrl_name in s.controllers:
        for t in s.targets:
            eps = [e for e in episodes if e["controller"] == ctrl_name and e["target"] == t]
            scores = prediction_scores(eps)
            summary[ctrl_name][target_key(t)].update(
                {k: scores[k] for k in ("pred_bias", "pred_err_sd", "coverage_90",
                                        "pred_bias_ci", "pred_err_sd_ci", "coverage_90_ci",
                                        "foreseen_miss", "rmse_unforeseen")})
            stats[ctrl_name][target_key(t)]["prediction"] = scores
            world = world_scores(eps)
            summary[ctrl_name][target_key(t)]["world"] = world
            stats[ctrl_name][target_key(t)]["world"] = world
    summary["bins"] = depth_bins_by_controller(episodes, s)
    return stats, summary, paired_vs_vhgpr(s, episodes), _model_floor(s, episodes, kinds)


def realised_sq(e: dict[str, Any]) -> float | None:
    """An episode's squared error to its target (points²); ``None`` without a fill."""
    if e.get("fill") is None:
        return None
    return float((100.0 * e["fill"] - 100.0 * float(e["target"])) ** 2)


def world_sq(e: dict[str, Any]) -> float | None:
    """An episode's expected squared error over its scoop's reruns (points²); ``None``
    without reruns."""
    return 1e4 * e["replays"]["mse"] if e.get("replays") else None


def paired_episodes(a: list[dict[str, Any]], b: list[dict[str, Any]], target: float,
                    sq_of: Callable[[dict[str, Any]], float | None],
                    settings: StatsSettings | None = None) -> dict[str, Any] | None:
    """RMSE(a) − RMSE(b) (points) over the episodes at ``target`` that both lists scored,
    paired by episode number (the same world and depth), from the squared errors ``sq_of``
    (:func:`realised_sq` or :func:`world_sq`), with :func:`~bucketfill.experiments.stats.
    paired_rmse_difference`'s interval; ``None`` without a common episode."""
    def scored(eps: list[dict[str, Any]]) -> dict[int, float]:
        out = {}
        for e in eps:
            if e["target"] == target and (v := sq_of(e)) is not None:
                out[e["episode"]] = v
        return out

    sa, sb = scored(a), scored(b)
    common = sorted(set(sa) & set(sb))
    if not common:
        return None
    return paired_rmse_difference([sa[i] for i in common], [sb[i] for i in common], settings)


def paired_vs_vhgpr(s: ClosedLoopSettings, episodes: list[dict[str, Any]],
                    sq_of: Callable[[dict[str, Any]], float | None] = realised_sq
                    ) -> dict[str, dict[str, Any]]:
    """Paired RMSE differences, VHGPR against every other controller, per target, realised
    (default) or world-expected (``sq_of=world_sq``: the reruns' expected squared errors)."""
    if "vhgpr" not in s.controllers:
        return {}
    mine = [e for e in episodes if e["controller"] == "vhgpr"]
    out: dict[str, dict[str, Any]] = {}
    for other in s.controllers:
        if other == "vhgpr":
            continue
        theirs = [e for e in episodes if e["controller"] == other]
        out[other] = {}
        for t in s.targets:
            d = paired_episodes(mine, theirs, t, sq_of, s.stats)
            if d is not None:
                out[other][target_key(t)] = d
    return out


def _model_floor(s: ClosedLoopSettings, episodes: list[dict[str, Any]], kinds: tuple[str, ...]
                 ) -> dict[str, dict[str, Any]]:
    """Per GP controller and target: its mean predicted fill and sd at the scoops it ran and the
    RMSE those predictions imply (percent)."""
    model_floor: dict[str, dict[str, Any]] = {}
    for ctrl_name in kinds:
        model_floor[ctrl_name] = {}
        for t in s.targets:
            eps = [e for e in episodes if e["controller"] == ctrl_name and e["target"] == t
                   and e["predicted_sd"] is not None and e["fill"] is not None]
            if eps:
                sd = np.array([e["predicted_sd"] for e in eps]) * 100
                pm = np.array([e["predicted_fill"] for e in eps]) * 100
                model_floor[ctrl_name][target_key(t)] = {
                    "predicted_rmse": float(np.sqrt(np.mean(sd**2 + (pm - 100 * t) ** 2))),
                    "mean_predicted_sd": float(np.mean(sd)),
                    "mean_predicted_fill": float(np.mean(pm)),
                }
    return model_floor


def world_table(stats: dict[str, dict[str, dict[str, Any]]]) -> str:
    """The world-expected scores (:func:`bucketfill.experiments.replays.world_scores`) per
    target and controller beside the realised RMSE, as a text table."""
    header = ["target", "controller", "n", "world mean", "world RMSE", "realised RMSE",
              "scatter sd", "bias [95% CI]", "err sd", "cov 90 [95% CI]"]
    rows = []
    keys = sorted({k for c in stats.values() for k in c}, key=float)
    for k in keys:
        for ctrl, per in stats.items():
            w = per[k].get("world")
            if not w:
                continue
            rows.append([
                f"{k} %", ctrl, w["n"], fmt(w["mean"]), fmt(w["rmse"]), fmt(per[k]["rmse"]),
                fmt(w["scatter_sd"]),
                "-" if w["bias"] is None else f"{fmt(w['bias'], 1)} {_interval(w['bias_ci'], 1)}",
                "-" if w["err_sd"] is None else fmt(w["err_sd"], 1),
                "-" if w["coverage_90"] is None
                else f"{fmt(w['coverage_90'], 2)} {_interval(w['coverage_90_ci'])}"])
    return text_table(header, rows)


def _world_section(report: Report, s: ClosedLoopSettings,
                   stats: dict[str, dict[str, dict[str, Any]]],
                   bins: dict[str, list[dict[str, Any]]],
                   tracking: dict[str, dict[str, Any] | None]) -> None:
    report.section("World-expected scores", f"""
Each executed scoop rerun {s.replays} times in a copy of its world from just before it, each
rerun with its own physics stream (the same streams for every controller in the same world):
what the realised scores would be on these episodes' states without the luck of each scoop's
one draw. `world RMSE`: sqrt of the mean expected squared error to the target; `scatter sd`:
the scoops' own scatter; `bias`: mean of predicted − world mean (the model's error at the
states it scooped from); `err sd`: the expected sd of predicted − realised; `cov 90`: the
expected share of fills inside the model's 90 % interval.""")
    report.text("```\n" + world_table(stats) + "\n```")
    rows = [[c] + [f"{fmt(b['world_bias'], 1) if b['world_bias'] is not None else '-'} "
                   f"(n {b['n']})" for b in per] for c, per in bins.items()]
    edges = next(iter(bins.values()))
    report.text("Predicted − world mean fill (points) by penetration depth, all targets:")
    report.table(["controller"] + [f"{1000 * b['depth_lo']:.0f}–{1000 * b['depth_hi']:.0f} mm"
                                   for b in edges], rows)
    report.text("Does the model know which scoops scatter? Over each controller's episodes, "
                "the correlation of its log predicted sd (total, and its noise part alone) "
                "with the log sd of the scoop's reruns, the means (points), and its noise sd "
                "over the reruns' sd: median and share within ×1.5:")
    rows = []
    for c, nt in tracking.items():
        if nt is not None:
            rows.append([c, nt["n"], fmt(nt["corr"], 2), fmt(nt["noise_corr"], 2),
                         fmt(nt["predicted_sd"]), fmt(nt["noise_sd"]), fmt(nt["scatter_sd"]),
                         fmt(nt["ratio_median"], 2), fmt(nt["within_1_5"], 2)])
    report.table(["controller", "n", "corr(log sd)", "corr(log noise sd)", "predicted sd",
                  "noise sd", "scatter sd", "noise / scatter", "within ×1.5"], rows)


def _write_report(report: Report, s: ClosedLoopSettings,
                  stats: dict[str, dict[str, dict[str, Any]]], episodes: list[dict[str, Any]],
                  paired: dict[str, dict[str, Any]], model_floor: dict[str, dict[str, Any]],
                  reach: dict[str, Any], goals: dict[str, Any], timings: dict[str, float],
                  world_paired: dict[str, dict[str, Any]],
                  tracking: dict[str, dict[str, Any] | None]) -> None:
    report.section("Set-up", f"""
{s.episodes} episodes per target and controller, targets
{', '.join(target_key(t) + ' %' for t in s.targets)}; the same seeded worlds and penetration
depths (uniform in {s.depth_range[0]:g}–{s.depth_range[1]:g} m, seed {s.seed}) for every
controller and target. Models trained on {s.data.trials} simulator trials (unless a data set was
given) with {s.data.fill_points} fill points and {s.data.soil_points} soil points per component;
importance samples per drag option: {s.samples or 'the controller default'}. Fill factors in
percent of struck capacity; RMSE = sqrt(mean((y − y_d)²)), std with n − 1; "within ±10" is the
share of episodes within 10 points of the target; intervals are 95 % bootstrap percentile
intervals over episodes ({s.stats.resamples} resamples).""")
    report.section("Results")
    report.text("```\n" + results_table(stats, episodes) + "\n```")
    report.text("`pred bias`: mean of (predicted − realised) fill of the executed scoop, points; "
                "`pred err sd`: its standard deviation; `cov 90`: share of episodes whose fill "
                "lies in the model's central 90 % predictive interval.")
    pooled = pooled_calibration(episodes, s.controllers)
    report.table(["controller, all targets", "n", "pred bias [95% CI]", "pred err sd [95% CI]",
                  "cov 90 [95% CI]"],
                 [[c, p["n_scored"],
                   f"{fmt(p['pred_bias'], 1)} {_interval(p['pred_bias_ci'], 1)}",
                   f"{fmt(p['pred_err_sd'], 1)} {_interval(p['pred_err_sd_ci'], 1)}",
                   f"{fmt(p['coverage_90'], 2)} {_interval(p['coverage_90_ci'])}"
                   if p["coverage_90"] is not None else "-"]
                  for c, p in pooled.items() if p["n_scored"]])
    bins = depth_bins_by_controller(episodes, s)
    rows = [[c] + [f"{fmt(b['bias'], 1) if b['bias'] is not None else '-'} (n {b['n']})"
                   for b in per] for c, per in bins.items()]
    edges = next(iter(bins.values()))
    report.section("Prediction bias by penetration depth",
                   "Mean predicted − realised fill (points) of the executed scoops, all targets, "
                   "in five equal-width depth bins.")
    report.table(["controller"] + [f"{1000 * b['depth_lo']:.0f}–{1000 * b['depth_hi']:.0f} mm"
                                   for b in edges], rows)
    if s.replays:
        _world_section(report, s, stats, bins, tracking)
    if paired:
        rows = []
        for other, per in paired.items():
            for k, d in per.items():
                w = world_paired.get(other, {}).get(k)
                rows.append([f"{k} %", f"vhgpr − {other}", fmt(d["rmse_diff"]),
                             f"[{fmt(d['ci'][0])}, {fmt(d['ci'][1])}]", fmt(d["p_better"], 2),
                             "-" if w is None else
                             f"{fmt(w['rmse_diff'])} [{fmt(w['ci'][0])}, {fmt(w['ci'][1])}]"])
        report.section("Paired RMSE differences (same worlds)",
                       "Negative: VHGPR closer to the target. `P(better)` is the bootstrap "
                       "share of resamples in which VHGPR's RMSE is lower; `world-expected` the "
                       "same difference of the world-expected RMSEs (reruns of every scoop).")
        report.table(["target", "difference", "RMSE diff (points)", "95 % CI", "P(better)",
                      "world-expected diff [95 % CI]"], rows)
    if goals:
        report.section("Goals", "\n".join(f"- `{k}`: {v if not isinstance(v, float) else fmt(v)}"
                                          for k, v in goals.items()))
    rows = []
    for ctrl, per in model_floor.items():
        for k, m in per.items():
            rows.append([f"{k} %", ctrl, fmt(m["mean_predicted_fill"]),
                         fmt(m["mean_predicted_sd"]), fmt(m["predicted_rmse"]),
                         fmt(stats[ctrl][k]["rmse"])])
    if rows:
        report.section("What the models expected",
                       "Mean predicted fill and predicted standard deviation at the scoop each "
                       "GP controller ran, and the RMSE those predictions imply "
                       "(sqrt(mean(σ² + (ŷ − y_d)²))), beside the RMSE achieved. A predicted "
                       "standard deviation above 8 points means the model itself expects the "
                       "world's scatter to exceed the RMSE goal.")
        report.table(["target", "controller", "predicted fill", "predicted sd",
                      "implied RMSE", "achieved RMSE"], rows)
    lines = [f"- Largest fill a lifted bucket can hold (steepest heap): "
             f"{fmt(reach['heaped_fill_max'])} %."]
    if "training_fill" in reach:
        tf = reach["training_fill"]
        lines.append(f"- Training trials (random actions, {tf['n']}): fill min {fmt(tf['min'])}, "
                     f"5 % {fmt(tf['p05'])}, median {fmt(tf['median'])}, 95 % {fmt(tf['p95'])}, "
                     f"max {fmt(tf['max'])} %.")
        lf = reach["training_fill_long_drags"]
        lines.append(f"- Training trials dragged (nearly) the whole stroke ({lf['n']}): median "
                     f"{fmt(lf['median'])} %, max {fmt(lf['max'])} %.")
        lines.append("- Share of training trials within ±10 points of each target: " + ", ".join(
            f"{k} %: {fmt(v, 2)}" for k, v in reach["training_within_10"].items()) + ".")
    report.section("Reachability", "\n".join(lines))
    report.section("Run time", ", ".join(f"{k}: {v:.0f} s" for k, v in timings.items()))
