"""The data flywheel: how a rig improves its own models (``bucketfill experiment flywheel``).

1. Collect ``initial_trials`` random simulator trials (:func:`bucketfill.sim.collector.collect`,
   stratified over depth × drag steps) and train model 0 on them.
2. Round r = 1 … R: run ``episodes`` closed-loop episodes per target with model r − 1 through
   the edge client's dig loop (:class:`bucketfill.client.loop.DigLoop` on the simulated rig)
   into a trial log (:class:`bucketfill.client.store.TrialStore`), export the log as a trial data
   set (``TrialStore.export``, what ``bucketfill-edge export`` does), merge it with everything
   collected before, and train model r on the lot. With ``explore_sd`` / ``explore_drag`` the
   collection episodes explore about the controller's choices (an
   :class:`~bucketfill.experiments.controllers.ExploringController`), so that the data they add
   do not sit only at the points the model currently thinks best.
3. Evaluate every model 0 … R, and a reference model trained on ``reference_trials`` random
   trials, on the same ``eval_episodes`` seeded worlds and depths per target.

Per model the report gives the data size, and per target the RMSE to the target, the model's
prediction bias (mean predicted − realised fill of the executed scoop), its error sd and the
share of fills inside the central 90 % predictive interval (points; shares in [0, 1]).
Outputs in ``--out``: ``flywheel.json``, ``flywheel.png``, ``report.md``, and per round the log,
the exported trials, the merged data set and the bundle set.
"""

from __future__ import annotations

import itertools
import math
import time
from collections.abc import Callable, Sequence
from dataclasses import asdict, dataclass
from pathlib import Path
from typing import Any

import numpy as np

from bucketfill.core.errors import InputError
from bucketfill.core.exploration import DEFAULT_FOCUS_SHARE, ExplorationSettings
from bucketfill.core.limits import check_targets
from bucketfill.core.trials import TrialDataset, TrialRecord, TrialWriter
from bucketfill.experiments.closed_loop import (
    paired_episodes,
    prediction_scores,
    realised_sq,
    world_sq,
)
from bucketfill.experiments.controllers import check_exploration
from bucketfill.experiments.replays import ReplayingSimRobot, attach_replays, world_scores
from bucketfill.experiments.report import Report, fmt, new_figure
from bucketfill.experiments.settings import TARGETS, check_replays, target_key
from bucketfill.models.bundleset import ControllerBundle

Echo = Callable[[str], None]
_MANIFEST_KEYS = ("world", "scoop_box", "drag_step", "depth_map", "bucket")


def _quiet(_msg: str) -> None:
    return None


@dataclass(frozen=True)
class FlywheelSettings:
    """Sizes of the flywheel experiment (see the module docstring).

    ``rounds`` R; ``episodes`` closed-loop episodes per target and round (they become training
    data); ``initial_trials`` random trials of model 0; ``reference_trials`` random trials of the
    reference model; ``eval_episodes`` evaluation episodes per target and model (the same worlds
    for every model); ``fill_points`` / ``soil_points`` training sizes; ``samples`` importance
    samples per drag option (None: the controller's default); ``depth_range`` penetration depths
    (m) of every episode; ``boundary_share`` the share of the random collections' scoop actions
    (model 0's and the reference's) on the scoop box's faces, edges and corners
    (:class:`bucketfill.core.exploration.ExplorationSettings`; 0: all uniform) and
    ``focus_share`` the share of their trials in its focus region;
    ``explore_sd`` and ``explore_drag`` how the collection rounds' episodes explore about the
    controller's choices (:class:`~bucketfill.experiments.controllers.ExploringController`: the
    scoop's Gaussian step in box widths, the chance of one more drag where it would scoop; the
    evaluation episodes never explore); ``replays`` reruns of every evaluation episode's scoop
    in its world for the world-expected scores (:mod:`bucketfill.experiments.replays`; 0:
    none); ``holdout`` the share of a data set's trials its training holds out for the bundle's
    metrics (default 0: every model, the reference too, trains on everything it has — a
    round's retraining on everything collected; the models are judged in the closed loop);
    ``seed`` seeds everything.
    """

    rounds: int = 3
    episodes: int = 10
    initial_trials: int = 150
    reference_trials: int = 400
    eval_episodes: int = 10
    targets: tuple[float, ...] = TARGETS
    fill_points: int = 250
    soil_points: int = 500
    samples: int | None = None
    depth_range: tuple[float, float] = (0.005, 0.05)
    boundary_share: float = 0.0
    focus_share: float = DEFAULT_FOCUS_SHARE
    explore_sd: float = 0.0
    explore_drag: float = 0.0
    replays: int = 16
    holdout: float = 0.0
    seed: int = 0

    def __post_init__(self) -> None:
        for name, low in (("rounds", 1), ("episodes", 1), ("initial_trials", 4),
                          ("reference_trials", 4), ("eval_episodes", 1), ("fill_points", 2),
                          ("soil_points", 2)):
            v = getattr(self, name)
            if isinstance(v, bool) or not isinstance(v, int) or v < low:
                raise InputError(f"{name} must be an integer >= {low}, got {v!r}", field=name)
        if self.samples is not None and (isinstance(self.samples, bool)
                                         or not isinstance(self.samples, int)
                                         or self.samples < 1):
            raise InputError(f"samples must be a positive integer, got {self.samples!r}",
                             field="samples")
        if isinstance(self.seed, bool) or not isinstance(self.seed, int) or self.seed < 0:
            raise InputError(f"seed must be a non-negative integer, got {self.seed!r}",
                             field="seed")
        check_targets(self.targets)
        check_replays(self.replays)
        if isinstance(self.holdout, bool) or not isinstance(self.holdout, int | float) \
                or not 0.0 <= self.holdout < 1.0:
            raise InputError(f"holdout must be a share in [0, 1), got {self.holdout!r}",
                             field="holdout")
        ExplorationSettings(boundary_share=self.boundary_share,
                            focus_share=self.focus_share)  # raises on a bad share
        check_exploration(self.explore_sd, self.explore_drag, ("explore_sd", "explore_drag"))
        lo, hi = self.depth_range
        if not (math.isfinite(lo) and math.isfinite(hi) and 0 <= lo < hi):
            raise InputError(f"depth_range must be MIN < MAX (m), got {self.depth_range}",
                             field="depth_range")


def merge_datasets(sources: Sequence[Path], out: Path) -> int:
    """Write every trial of the data sets ``sources`` into the new data set ``out``, numbered
    0, 1, … in order (the manifest of the first source, its seed and its ``exploration``
    design record cleared). Returns the trial count. Raises :class:`InputError` when the
    sources were recorded on different rigs (their world, scoop box, drag step, depth-map grid
    or bucket differ) or ``out`` exists."""
    if out.exists():
        raise InputError(f"{out} exists already: a merged data set is written once", field="out")
    sets = [TrialDataset(p) for p in sources]
    if not sets:
        raise InputError("nothing to merge", field="sources")
    first = sets[0].manifest
    for p, ds in zip(sources, sets, strict=True):
        diff = [k for k in _MANIFEST_KEYS if ds.manifest.get(k) != first.get(k)]
        if diff:
            raise InputError(f"{p} was recorded on another rig (differs in {diff})",
                             field="sources")
    # a merged set mixes designs (random trials and closed-loop episodes): no exploration record
    merged = {k: v for k, v in first.items() if k != "exploration"}
    writer = TrialWriter(out, {**merged, "seed": None})
    n = 0
    for ds in sets:
        for rec in ds:
            writer.append(TrialRecord(trial_id=n, seed=rec.seed, drag_depth=rec.drag_depth,
                                      drag_lengths=rec.drag_lengths, maps=rec.maps, u=rec.u,
                                      fill_factor=rec.fill_factor, meta=rec.meta))
            n += 1
    return n


def target_scores(episodes: list[dict[str, Any]], targets: Sequence[float]
                  ) -> dict[str, dict[str, Any]]:
    """Per target key: n, mean fill and RMSE to the target (points), and
    :func:`~bucketfill.experiments.closed_loop.prediction_scores` of those episodes."""
    out: dict[str, dict[str, Any]] = {}
    for t in targets:
        eps = [e for e in episodes if e["target"] == t]
        y = np.array([100.0 * e["fill"] for e in eps if e["fill"] is not None])
        out[target_key(t)] = {
            "n": int(y.size),
            "mean": float(y.mean()) if y.size else None,
            "rmse": float(np.sqrt(np.mean((y - 100 * t) ** 2))) if y.size else None,
            **prediction_scores(eps),
            "world": world_scores(eps),
        }
    return out


def paired_scores(a: list[dict[str, Any]], b: list[dict[str, Any]], targets: Sequence[float]
                  ) -> dict[str, dict[str, Any] | None]:
    """Per target key: RMSE(a) − RMSE(b) in points on the evaluation episodes both models
    finished (paired by episode: the same world, depth and seed), with its bootstrap interval
    (:func:`~bucketfill.experiments.closed_loop.paired_episodes`) and a verdict — "better" (the
    interval below 0), "worse" (above 0) or "same" (it holds 0); None without common episodes.
    Under ``"world"`` the same for the world-expected RMSEs of the episodes both replayed
    (:func:`~bucketfill.experiments.stats.paired_rmse_difference`; None without reruns)."""
    out: dict[str, dict[str, Any] | None] = {}
    for t in targets:
        d = paired_episodes(a, b, t, realised_sq)
        if d is not None:
            world = paired_episodes(a, b, t, world_sq)
            d = _verdict(d) | {"world": _verdict(world) if world is not None else None}
        out[target_key(t)] = d
    return out


def _verdict(d: dict[str, Any]) -> dict[str, Any]:
    lo, hi = d["ci"]
    d["verdict"] = "better" if hi < 0 else "worse" if lo > 0 else "same"
    return d


class _Rig:
    """The simulated rig, its devices and the plans' world resets, for running episodes."""

    def __init__(self, data: Path, seed: int) -> None:
        from bucketfill.client.loop import RigSpec
        from bucketfill.core.geometry import DepthMapSpec
        from bucketfill.sim.devices import SimDepthCamera, SimRig
        from bucketfill.sim.params import WorldParams

        man = TrialDataset(data).manifest
        self.params = WorldParams.from_dict(man["world"])
        self.spec = DepthMapSpec.from_dict(man["depth_map"])
        self.rig = RigSpec.from_world_params(self.params, spec=self.spec)
        self.sim = SimRig(seed=seed, params=self.params)
        self.robot = ReplayingSimRobot(rig=self.sim)
        self.camera = SimDepthCamera(rig=self.sim)

    def _reset(self, plan: Any) -> None:
        self.sim.reset(plan.seed)
        self.robot.forget()

    def run(self, bundle: ControllerBundle, plans: Sequence[Any], log: Path, name: str,
            samples: int | None, seed: int, explore: tuple[float, float] = (0.0, 0.0),
            replays: int = 0) -> list[dict[str, Any]]:
        """Run ``plans`` with ``bundle``'s controller into the trial log ``log``; return one
        record per episode (the closed-loop experiment's episode records). ``explore``:
        (action_sd, extra_drag) of an :class:`ExploringController` (0, 0: the plain one);
        ``replays``: reruns of each episode's scoop (:func:`attach_replays`; 0: none)."""
        from bucketfill.client.loop import DigLoop
        from bucketfill.client.store import TrialStore
        from bucketfill.experiments.closed_loop import _episode_record
        from bucketfill.experiments.controllers import ExploringController, RecordingController

        ctrl = RecordingController(ExploringController(
            bundle, action_sd=explore[0], extra_drag=explore[1], name=name, samples=samples))
        episodes = []
        with TrialStore(log) as store, self.robot, self.camera:
            loop = DigLoop(self.robot, self.camera, store, ctrl, self.rig, fallback="stop",
                           prepare_trial=self._reset,
                           run_config={"command": "experiment flywheel", "controller": name},
                           run_seed=seed)
            for i, plan in enumerate(plans):
                outcome = loop.run_trial(plan)
                rec = _episode_record(name, i, plan, outcome, ctrl.trials[-1])
                rec["explored"] = [x["explored"] for x in ctrl.trials[-1] if "explored" in x]
                attach_replays(rec, self.robot, replays, plan.seed)
                episodes.append(rec)
        return episodes


def _plans(rig: Any, s: FlywheelSettings, n: int, seed: int) -> list[Any]:
    from bucketfill.client.loop import TrialPlan, make_plans

    base = make_plans(rig, s.targets[0], n, depth_range=s.depth_range, seed=seed)
    return [TrialPlan(t, p.depth, p.seed) for t in s.targets for p in base]


def run_flywheel(out: str | Path, settings: FlywheelSettings, *, progress: bool = False,
                 echo: Echo = _quiet) -> dict[str, Any]:
    """Run the flywheel into ``out`` (see the module docstring); returns ``flywheel.json``'s
    content."""
    from bucketfill.client.store import TrialStore
    from bucketfill.models.training import TrainConfig, train_bundle_set
    from bucketfill.sim.collector import CollectSettings, collect

    s = settings
    design = CollectSettings(boundary_share=s.boundary_share, focus_share=s.focus_share)
    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    t_all = time.perf_counter()
    cfg = TrainConfig(fill_points=s.fill_points, soil_points=s.soil_points,
                      holdout=s.holdout, seed=s.seed)

    def train(data: Path, name: str) -> ControllerBundle:
        t = time.perf_counter()
        path = train_bundle_set(data, out / "models", name=name, config=cfg)
        bundle = ControllerBundle.load(path)
        echo(f"[flywheel] trained {name} on {len(TrialDataset(data))} trials in "
             f"{time.perf_counter() - t:.0f} s")
        return bundle

    random_data = out / "random"
    collect(random_data, s.initial_trials, seed=s.seed, settings=design, progress=progress)
    rig = _Rig(random_data, s.seed)
    data = random_data
    models: list[tuple[int, Path, ControllerBundle]] = [(0, data, train(data, "round0"))]
    rounds: list[dict[str, Any]] = []
    for r in range(1, s.rounds + 1):
        rdir = out / f"round{r}"
        rdir.mkdir(exist_ok=True)
        log = rdir / "log.sqlite"
        for suffix in ("", "-wal", "-shm", ".lock"):
            Path(f"{log}{suffix}").unlink(missing_ok=True)
        plans = _plans(rig.rig, s, s.episodes, seed=s.seed + 100 * r)
        eps = rig.run(models[-1][2], plans, log, f"round{r - 1}", s.samples, s.seed,
                      explore=(s.explore_sd, s.explore_drag))
        with TrialStore(log, readonly=True) as store:
            exported = store.export(rdir / "exported")
        merged = rdir / "data"
        if merged.exists():
            import shutil

            shutil.rmtree(merged)
        n = merge_datasets([data, rdir / "exported"], merged)
        data = merged
        rounds.append({"round": r, "model": f"round{r - 1}", "episodes": len(eps),
                       "exported": exported.written,
                       "skipped": len(exported.skipped) + len(exported.damaged),
                       "explored": {k: sum(e["explored"].count(k) for e in eps)
                                    for k in ("action", "drag")},
                       "scores": target_scores(eps, s.targets)})
        echo(f"[flywheel] round {r}: {len(eps)} episodes with model round{r - 1}, data now "
             f"{n} trials")
        models.append((r, data, train(data, f"round{r}")))

    reference_data = out / "reference"
    collect(reference_data, s.reference_trials, seed=s.seed + 1, settings=design,
            progress=progress)
    reference = train(reference_data, "reference")

    eval_plans = _plans(rig.rig, s, s.eval_episodes, seed=s.seed + 7777)
    evaluation: dict[str, Any] = {}
    for r, d, bundle in [*models, (-1, reference_data, reference)]:
        key = "reference" if r < 0 else f"round{r}"
        log = out / "eval" / f"{key}.sqlite"
        log.parent.mkdir(exist_ok=True)
        for suffix in ("", "-wal", "-shm", ".lock"):
            Path(f"{log}{suffix}").unlink(missing_ok=True)
        eps = rig.run(bundle, eval_plans, log, key, s.samples, s.seed, replays=s.replays)
        evaluation[key] = {"n_trials": len(TrialDataset(d)), "scores": target_scores(
            eps, s.targets), "episodes": eps}
        sc = evaluation[key]["scores"]
        echo(f"[flywheel] eval {key}: " + ", ".join(
            f"{k} %: RMSE {fmt(v['rmse'])} bias {fmt(v['pred_bias'])}" for k, v in sc.items()))
    keys = [f"round{r}" for r, _, _ in models]
    paired = {
        # each round against the reference (the goal: the last matches or beats it) and
        # against the round before it (the flywheel improves)
        "vs_reference": {k: paired_scores(evaluation[k]["episodes"],
                                          evaluation["reference"]["episodes"], s.targets)
                         for k in keys},
        "vs_previous": {k: paired_scores(evaluation[k]["episodes"],
                                         evaluation[prev]["episodes"], s.targets)
                        for prev, k in itertools.pairwise(keys)},
    }
    result = {"settings": asdict(s), "rounds": rounds,
              "evaluation": {k: {kk: vv for kk, vv in v.items() if kk != "episodes"}
                             for k, v in evaluation.items()},
              "paired_rmse": paired,
              "seconds": time.perf_counter() - t_all}
    report = Report(out, "The data flywheel on the simulator")
    report.json("flywheel.json", result)
    report.json("flywheel_episodes.json", {k: v["episodes"] for k, v in evaluation.items()})
    _write_report(report, s, result)
    report.write()
    return result


def _write_report(report: Report, s: FlywheelSettings, result: dict[str, Any]) -> None:
    ev = result["evaluation"]
    keys = [k for k in ev if k != "reference"]
    report.section("Set-up", f"""
Model 0 on {s.initial_trials} random trials; each of {s.rounds} rounds runs {s.episodes}
closed-loop episodes per target with the newest model through the dig loop and trial log,
exports them and retrains on everything. Every model and a reference trained on
{s.reference_trials} random trials is evaluated on the same {s.eval_episodes} worlds per
target (depths uniform in {s.depth_range[0]:g}–{s.depth_range[1]:g} m, seed {s.seed}); fill
in percent of struck capacity, bias = mean(predicted − realised), coverage = share of fills in
the central 90 % predictive interval.""")
    rows = []
    for k in [*keys, "reference"]:
        for t in s.targets:
            sc = ev[k]["scores"][target_key(t)]
            w = sc.get("world") or {}
            rows.append([k, ev[k]["n_trials"], f"{target_key(t)} %", fmt(sc["mean"]),
                         fmt(sc["rmse"]), fmt(w.get("rmse")), fmt(sc["pred_bias"]),
                         fmt(w.get("bias")), fmt(sc["pred_err_sd"]),
                         fmt(sc["coverage_90"], 2), fmt(w.get("coverage_90"), 2)])
    report.section("Evaluation", f"""`world`: world-expected, each evaluation scoop rerun
{s.replays} times in its world (`-` without reruns).""")
    report.table(["model", "trials", "target", "mean", "RMSE", "world RMSE", "pred bias",
                  "world bias", "pred err sd", "cov 90", "world cov 90"], rows)

    def cell(d: dict[str, Any] | None) -> str:
        if d is None:
            return "-"
        return f"{d['rmse_diff']:+.1f} [{d['ci'][0]:+.1f}, {d['ci'][1]:+.1f}] {d['verdict']}"

    paired = result["paired_rmse"]
    report.section("Paired RMSE differences", """
RMSE of a model minus RMSE of another on the evaluation episodes both finished (the same
worlds; points, 95 % bootstrap interval): "better" where the interval lies below 0, "worse"
above, "same" where it holds 0.""")
    report.table(["model", "against", *[f"{target_key(t)} %" for t in s.targets],
                  *[f"world {target_key(t)} %" for t in s.targets]],
                 [[k, against, *[cell(paired[group][k][target_key(t)]) for t in s.targets],
                   *[cell((paired[group][k][target_key(t)] or {}).get("world"))
                     for t in s.targets]]
                  for group, against_of in (("vs_previous", None), ("vs_reference", "reference"))
                  for k in paired[group]
                  for against in [against_of or keys[keys.index(k) - 1]]])
    fig, axes = new_figure(ncols=2, size=(4.6, 3.4))
    x = np.arange(len(keys))
    for t in s.targets:
        k = target_key(t)
        for ax, stat, f in ((axes[0][0], "rmse", float), (axes[0][1], "pred_bias", abs)):
            vals = [f(ev[m]["scores"][k][stat]) if ev[m]["scores"][k][stat] is not None
                    else math.nan for m in keys]
            line = ax.plot(x, vals, marker="o", label=f"{k} %")[0]
            ref = ev["reference"]["scores"][k][stat]
            if ref is not None:
                ax.axhline(f(ref), color=line.get_color(), ls="--", lw=1)
    axes[0][0].set_ylabel("RMSE to target (points)")
    axes[0][1].set_ylabel("|prediction bias| (points)")
    for ax in axes[0]:
        ax.set_xticks(x, [str(ev[m]["n_trials"]) for m in keys])
        ax.set_xlabel("training trials (round 0, 1, …)")
        ax.legend(fontsize=7)
    fig.tight_layout()
    report.figure("flywheel.png", fig, "RMSE and |bias| of each round's model on the evaluation "
                  "worlds; dashed: the reference model on random trials.")
