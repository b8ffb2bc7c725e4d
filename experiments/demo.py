"""``bucketfill demo``: the whole system on the simulator, end to end, in a few minutes.

1. **Collect** random training trials in the simulated world (:func:`bucketfill.sim.collector.
   collect`: random depth, drag steps and scoop, weighed by the simulated force sensor).
2. **Train** the controller's models (:func:`bucketfill.models.training.train_bundle_set`: PCA
   encoder, VHGPR fill model, VHGPR soil models) into a bundle set.
3. **Serve** them: ``bucketfill serve`` as a subprocess on a free loopback port, waited on until
   ``/readyz`` answers 200.
4. **Run the edge client** (:class:`bucketfill.client.loop.DigLoop` on the simulated rig, over
   HTTP) for each target fill factor with the VHGPR controller (the service), and the same
   trials (same worlds, same penetration depths) with the volume-swept heuristic deciding
   locally (Singh & Simmons' baseline, METHOD.md §4).
5. **Report** the achieved fill factors per target and controller: mean, standard deviation and
   RMSE to the target, and the time each phase took.

Everything is written under ``--workdir`` (a temporary folder by default): the training data
set, the bundle set, the trial log (``demo-log.sqlite``) and the results (``demo-results.json``).
Fill factors are fractions of the struck capacity (the table prints them so).
"""

from __future__ import annotations

import contextlib
import dataclasses
import json
import math
import os
import signal
import socket
import subprocess
import sys
import tempfile
import time
from collections.abc import Iterator
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import click
import numpy as np

from bucketfill.client.loop import outside_interval
from bucketfill.core.errors import InputError, ServiceError
from bucketfill.core.exploration import DEFAULT_FOCUS_SHARE, ExplorationSettings
from bucketfill.core.limits import check_targets
from bucketfill.experiments.settings import check_replays
from bucketfill.sim.options import boundary_share_option, focus_share_option


@dataclass(frozen=True)
class DemoSettings:
    """The demo's sizes (chosen so that the demo runs in well under 10 minutes on 2 cores).

    - ``train_trials``: simulated training trials; ``fill_points`` / ``soil_points``: training
      points of the fill model and of each soil model (subsampled from the trials);
      ``fill_points=None`` (the default) fits the fill model on every training trial's scoop
      (the trials not held out, 480 of the default 600). Measured at seeds 0 / 1 / 2 against
      the earlier 400 trials / 250 points (README, "demo"): lower held-out fill error at every
      seed and lower world-expected RMSE at 0.95, about half a minute more on 2 cores.
    - ``episodes``: closed-loop trials per target and controller.
    - ``targets``: target fill factors (fractions).
    - ``depth``: penetration depth of every closed-loop trial (m), or ``None`` (the default):
      drawn uniformly per trial over the training collection's depth range, as the seed varies
      it.
    - ``samples``: importance samples per drag option of a transition decision (None: the
      service's default).
    - ``boundary_share``: share of the training collection's scoop actions on the scoop box's
      faces, edges and corners (:class:`bucketfill.core.exploration.ExplorationSettings`;
      0: all uniform in the box); ``focus_share`` the share of its trials drawn in the
      exploration's focus region (``ExplorationSettings.focus_share``).
    - ``seed``: seeds the training collection, the training and the closed-loop worlds.
    - ``serve_timeout_s``: how long to wait for the service to become ready.
    - ``replays``: reruns of each trial's scoop in a copy of its world from just before it
      (:mod:`bucketfill.experiments.replays`), for the world-expected RMSE beside the realised
      one (0: none).
    """

    train_trials: int = 600
    fill_points: int | None = None
    soil_points: int = 500
    episodes: int = 10
    targets: tuple[float, ...] = (0.40, 0.65, 0.95)
    depth: float | None = None
    samples: int | None = None
    boundary_share: float = 0.0
    focus_share: float = DEFAULT_FOCUS_SHARE
    seed: int = 0
    serve_timeout_s: float = 180.0
    replays: int = 16

    def __post_init__(self) -> None:
        for name in ("train_trials", "fill_points", "soil_points", "episodes"):
            v = getattr(self, name)
            if name == "fill_points" and v is None:
                continue
            if isinstance(v, bool) or not isinstance(v, int) or v < 1:
                raise InputError(f"{name} must be a positive integer, got {v!r}", field=name)
        if self.train_trials < 4:
            raise InputError("train_trials must be >= 4 (training needs 4 trials)",
                             field="train_trials")
        check_targets(self.targets)
        check_replays(self.replays)
        ExplorationSettings(boundary_share=self.boundary_share,
                            focus_share=self.focus_share)  # raises on a bad share


    def fill_points_used(self) -> int:
        """The fill model's training-point cap given to training: ``fill_points``, or with
        ``None`` the number of trials (each trial has one scoop, so every training trial's
        scoop is kept)."""
        return self.train_trials if self.fill_points is None else self.fill_points


def free_port() -> int:
    """A TCP port free on 127.0.0.1 now."""
    with socket.socket() as sock:
        sock.bind(("127.0.0.1", 0))
        return int(sock.getsockname()[1])


@contextlib.contextmanager
def serve(model_dir: Path, *, port: int | None = None, timeout_s: float = 180.0,
          log_path: Path | None = None, env: dict[str, str] | None = None,
          ) -> Iterator[tuple[str, subprocess.Popen[bytes]]]:
    """Run ``bucketfill serve --model-dir MODEL_DIR`` on 127.0.0.1 until it is ready; yield
    ``(base URL, process)``; stop it (SIGTERM, then SIGKILL) on exit.

    Raises :class:`~bucketfill.core.errors.ServiceError` when it exits or is not ready in
    ``timeout_s`` (with the tail of its output).
    """
    from bucketfill.client.service_client import ServiceClient, ServiceClientSettings

    port = free_port() if port is None else port
    cmd = [sys.executable, "-m", "bucketfill.cli", "serve", "--model-dir", str(model_dir),
           "--host", "127.0.0.1", "--port", str(port), "--log-level", "warning"]
    out = open(log_path, "w+b") if log_path is not None else tempfile.TemporaryFile()
    proc = subprocess.Popen(cmd, stdout=out, stderr=subprocess.STDOUT,
                            env={**os.environ, "BUCKETFILL_TORCH_THREADS": "1", **(env or {})})
    url = f"http://127.0.0.1:{port}"
    try:
        probe = ServiceClient(url, settings=ServiceClientSettings(probe_timeout_s=1.0,
                                                                  connect_timeout_s=1.0))
        deadline = time.monotonic() + timeout_s
        with probe:
            while True:
                if proc.poll() is not None:
                    out.seek(0)
                    tail = out.read().decode(errors="replace").strip().splitlines()[-3:]
                    raise ServiceError(f"bucketfill serve exited with {proc.returncode}: "
                                       + " | ".join(tail))
                try:
                    if probe.is_ready(deadline_s=1.0):
                        break
                except ServiceError:
                    pass
                if time.monotonic() > deadline:
                    raise ServiceError(f"bucketfill serve not ready within {timeout_s:g} s")
                time.sleep(0.2)
        yield url, proc
    finally:
        if proc.poll() is None:
            proc.send_signal(signal.SIGTERM)
            try:
                proc.wait(timeout=20)
            except subprocess.TimeoutExpired:
                proc.kill()
                proc.wait()
        out.close()


@dataclass(frozen=True)
class DemoResult:
    """Per (controller, target): the achieved fill factors; the phase timings (s)."""

    fills: dict[tuple[str, float], list[float]]
    statuses: dict[tuple[str, float], list[str]]
    timings: dict[str, float]
    model_version: str | None
    predictions: dict[tuple[str, float], list[tuple[float, float | None]]] = \
        dataclasses.field(default_factory=dict)
    """Per (controller, target), for each trial the controller finished itself: the predicted
    mean and variance (None when the model has none) of the fill of the scoop it ran."""
    world: dict[tuple[str, float], list[dict[str, Any]]] = \
        dataclasses.field(default_factory=dict)
    """Per (controller, target), for each trial the controller finished itself: the
    :func:`~bucketfill.experiments.replays.replay_record` of its scoop's reruns (empty lists
    without reruns)."""

    def rows(self) -> list[dict[str, Any]]:
        """Table rows: target, controller, n (trials the controller finished itself), mean,
        std, RMSE (fractions), the prediction's bias (mean predicted − realised, fraction) and
        90 % coverage (normal approximation of the predictive distribution; None without a
        variance), trials finished by the fallback and aborted trials (not in the statistics);
        ``world_mean`` / ``world_rmse``: the same trials' world-expected mean fill and RMSE over
        their scoops' reruns (None without reruns for every one of them).
        """
        out = []
        for (ctrl, target), ys in sorted(self.fills.items(), key=lambda kv: (kv[0][1], kv[0][0]
                                                                             != "vhgpr")):
            y = np.asarray(ys, dtype=float)
            st = self.statuses[(ctrl, target)]
            preds = self.predictions.get((ctrl, target), [])
            err = np.array([m - f for (m, _), f in zip(preds, ys, strict=False)])
            cov = [not outside_interval(f, m, v) for (m, v), f in
                   zip(preds, ys, strict=False) if v is not None]
            # the trials the model saw coming: the target outside the 90 % interval of the
            # scoop it ran (out of reach from that state)
            seen = [bool(outside_interval(target, m, v)) for m, v in preds if v is not None]
            judged = bool(seen) and len(seen) == len(preds) == y.size
            others = y[~np.asarray(seen, dtype=bool)] if judged else y[:0]
            out.append({
                "target": target, "controller": ctrl, "n": int(y.size),
                "mean": float(y.mean()) if y.size else math.nan,
                "std": float(y.std(ddof=1)) if y.size > 1 else math.nan,
                "rmse": float(np.sqrt(np.mean((y - target) ** 2))) if y.size else math.nan,
                "bias": float(err.mean()) if err.size else math.nan,
                "coverage_90": float(np.mean(cov)) if cov and len(cov) == len(preds) else None,
                "foreseen_miss": int(sum(seen)) if judged else None,
                "rmse_unforeseen": float(np.sqrt(np.mean((others - target) ** 2)))
                if others.size else None,
                "fallback": sum(s == "degraded" for s in st),
                "aborted": sum(s == "aborted" for s in st),
                **_world_row(self.world.get((ctrl, target), []), y.size),
            })
        return out

    def table(self) -> str:
        """The achieved fill factors (fractions of struck capacity) as a text table."""
        head = (f"{'target':>6}  {'controller':<10} {'n':>3} {'mean fill':>9} {'std':>7} "
                f"{'RMSE':>7} {'world mean':>10} {'world RMSE':>10} {'pred bias':>9} {'cov 90':>6} "
                f"{'foreseen':>8} {'RMSE oth':>8} {'fallback':>8} {'aborted':>7}")
        lines = [head, "-" * len(head)]
        for r in self.rows():
            cov = "-" if r["coverage_90"] is None else f"{r['coverage_90']:.2f}"
            seen = "-" if r["foreseen_miss"] is None else str(r["foreseen_miss"])
            oth = "-" if r["rmse_unforeseen"] is None else f"{r['rmse_unforeseen']:.3f}"
            world = "-" if r["world_rmse"] is None else f"{r['world_rmse']:.3f}"
            wmean = "-" if r["world_mean"] is None else f"{r['world_mean']:.3f}"
            lines.append(f"{r['target']:6.2f}  {r['controller']:<10} {r['n']:3d} "
                         f"{r['mean']:9.3f} {r['std']:7.3f} {r['rmse']:7.3f} {wmean:>10} "
                         f"{world:>10} "
                         f"{r['bias']:+9.3f} {cov:>6} {seen:>8} {oth:>8} {r['fallback']:8d} "
                         f"{r['aborted']:7d}")
        return "\n".join(lines)


def _world_row(records: list[dict[str, Any]], n: int) -> dict[str, float | None]:
    """``world_mean`` and ``world_rmse`` (fractions) of a row's ``n`` trials from their rerun
    records; both None unless every one of them has one."""
    if not records or len(records) != n:
        return {"world_mean": None, "world_rmse": None}
    return {"world_mean": float(np.mean([r["mean"] for r in records])),
            "world_rmse": float(np.sqrt(np.mean([r["mse"] for r in records])))}


def run_demo(workdir: Path, settings: DemoSettings, *, progress: bool = True,
             echo: Any = print) -> DemoResult:
    """Collect, train, serve, run both controllers, and return the results (see the module
    docstring). ``echo`` receives the progress lines."""
    from bucketfill.client.loop import (
        DigLoop,
        HeuristicController,
        LoopSettings,
        ServiceController,
        TrialPlan,
        make_plans,
    )
    from bucketfill.client.service_client import ServiceClient, ServiceClientSettings
    from bucketfill.client.store import TrialStore
    from bucketfill.experiments.controllers import RecordingController
    from bucketfill.experiments.replays import ReplayingSimRobot, replay_record
    from bucketfill.models.training import TrainConfig, train_bundle_set
    from bucketfill.sim.collector import CollectSettings, collect
    from bucketfill.sim.devices import SimDepthCamera, SimRig

    s = settings
    workdir.mkdir(parents=True, exist_ok=True)
    timings: dict[str, float] = {}
    t_all = time.perf_counter()

    t = time.perf_counter()
    data = workdir / "trials"
    res = collect(data, s.train_trials, seed=s.seed,
                  settings=CollectSettings(boundary_share=s.boundary_share,
                                           focus_share=s.focus_share), progress=progress)
    timings["collect"] = time.perf_counter() - t
    echo(f"[demo] collected {s.train_trials} training trials ({res.written} new) in "
         f"{timings['collect']:.1f} s -> {data}")

    t = time.perf_counter()
    models = workdir / "models"
    bundle = train_bundle_set(data, models, name="bucketfill-demo",
                              config=TrainConfig(fill_points=s.fill_points_used(),
                                                 soil_points=s.soil_points, seed=s.seed),
                              log=lambda m: echo(f"[train] {m}"))
    timings["train"] = time.perf_counter() - t
    echo(f"[demo] trained the models in {timings['train']:.1f} s -> {bundle}")

    t = time.perf_counter()
    sim = SimRig(seed=s.seed)
    robot, camera = ReplayingSimRobot(rig=sim), SimDepthCamera(rig=sim)
    rig = sim.rig_spec()
    def reset(plan: TrialPlan) -> None:
        sim.reset(plan.seed)
        robot.forget()

    reruns: list[dict[str, Any] | None] = []  # per trial of one run, in order

    def rerun(plan: TrialPlan, outcome: Any) -> None:
        # the trial's scoop rerun in its world, while the rig still holds it
        fills = robot.replay(s.replays, plan.seed) \
            if s.replays and outcome.fill_factor is not None else None
        reruns.append(None if fills is None else replay_record(fills, plan.target, None))

    fills: dict[tuple[str, float], list[float]] = {}
    statuses: dict[tuple[str, float], list[str]] = {}
    predictions: dict[tuple[str, float], list[tuple[float, float | None]]] = {}
    world: dict[tuple[str, float], list[dict[str, Any]]] = {}
    version = None
    # authentication off for this private loopback service, whatever the environment says
    with serve(models, timeout_s=s.serve_timeout_s, log_path=workdir / "serve.log",
               env={"BUCKETFILL_AUTH_TOKENS": ""}) as (url, _p):
        timings["serve_start"] = time.perf_counter() - t
        echo(f"[demo] service ready at {url} in {timings['serve_start']:.1f} s")
        client = ServiceClient(url, settings=ServiceClientSettings(deadline_s=120.0,
                                                                   read_timeout_s=60.0))
        controllers = {"vhgpr": RecordingController(ServiceController(client,
                                                                      samples=s.samples)),
                       "heuristic": RecordingController(HeuristicController(rig))}
        depth_range = CollectSettings().depth_range  # the training collection's
        with TrialStore(workdir / "demo-log.sqlite") as store, robot, camera:
            for name, ctrl in controllers.items():
                t = time.perf_counter()
                loop = DigLoop(robot, camera, store, ctrl, rig, fallback="heuristic",
                               settings=LoopSettings(service_deadline_s=120.0),
                               prepare_trial=reset,
                               run_config={"command": "demo", "controller": name},
                               run_seed=s.seed)
                for target in s.targets:
                    # the same worlds and depths for both controllers: a paired comparison
                    plans = [TrialPlan(target, p.depth, p.seed) for p in
                             make_plans(rig, target, s.episodes, depth=s.depth,
                                        depth_range=depth_range, seed=s.seed + 1000)]
                    first = len(ctrl.trials)
                    reruns.clear()
                    outs = loop.run(plans, progress=progress, desc=f"{name} {target:.2f}",
                                    on_trial=rerun)
                    logs = ctrl.trials[first:]
                    # trials the controller finished itself; fallback ones are counted apart
                    own = [(o, lg[-1] if lg else {}, rec)
                           for o, lg, rec in zip(outs, logs, reruns, strict=False)
                           if o.status == "ok" and o.fill_factor is not None]
                    fills[(name, target)] = [o.fill_factor for o, _, _ in own]
                    predictions[(name, target)] = [_predicted(lg) for _, lg, _ in own]
                    world[(name, target)] = [rec for _, _, rec in own if rec is not None]
                    statuses[(name, target)] = [o.status for o in outs]
                timings[f"run_{name}"] = time.perf_counter() - t
                n = len(s.targets) * s.episodes
                echo(f"[demo] {name}: {n} trials in {timings[f'run_{name}']:.1f} s "
                     f"({timings[f'run_{name}'] / n:.2f} s per trial)")
            version = controllers["vhgpr"].model_version
        client.close()
    timings["total"] = time.perf_counter() - t_all
    result = DemoResult(fills=fills, statuses=statuses, timings=timings, model_version=version,
                        predictions=predictions, world=world)
    (workdir / "demo-results.json").write_text(json.dumps({
        "settings": {k: getattr(s, k) for k in s.__dataclass_fields__},
        "rows": result.rows(), "timings_s": timings, "model_version": version,
        "fills": {f"{c}@{tg}": ys for (c, tg), ys in fills.items()}}, indent=1))
    return result


def _predicted(log: dict[str, Any]) -> tuple[float, float | None]:
    """(mean, variance) of the fill the scoop's decision predicted, from its decision record
    (:mod:`bucketfill.core.decision`; NaN mean when the controller predicted none)."""
    mean = log.get("predicted_fill")
    var = log.get("predicted_var")
    return (float(mean) if mean is not None else math.nan,
            float(var) if var is not None and var >= 0 else None)


def _targets(text: str) -> tuple[float, ...]:
    try:
        values = tuple(float(v) for v in text.split(",") if v.strip())
    except ValueError:
        raise InputError(f"--targets must be comma-separated fill fractions, got {text!r}",
                         field="targets") from None
    return values


@click.command("demo")
@click.option("--train-trials", type=int, default=DemoSettings.train_trials, show_default=True,
              help="Simulated training trials.")
@click.option("--fill-points", type=int, default=None,
              help="Training points of the fill model; default: every training trial's scoop "
              "(the trials not held out, 80 % of --train-trials).")
@click.option("--soil-points", type=int, default=DemoSettings.soil_points, show_default=True)
@click.option("--episodes", type=int, default=DemoSettings.episodes, show_default=True,
              help="Closed-loop trials per target and controller.")
@click.option("--targets", default="0.40,0.65,0.95", show_default=True,
              help="Target fill factors (fractions), comma-separated.")
@click.option("--depth", type=float, default=None,
              help="Penetration depth of every closed-loop trial (m); default: drawn per trial "
              "over the training collection's depth range (0.005-0.05 m).")
@click.option("--samples", type=int, default=None,
              help="Importance samples per drag option (default: the service's).")
@boundary_share_option
@focus_share_option
@click.option("--replays", type=int, default=DemoSettings.replays, show_default=True,
              help="Rerun each trial's scoop this many times in its world, for the "
              "world-expected RMSE beside the realised one (0: none).")
@click.option("--seed", type=int, default=0, show_default=True)
@click.option("--workdir", type=click.Path(file_okay=False), default=None,
              help="Keep everything here (default: a temporary folder, removed at the end).")
@click.option("--progress/--no-progress", default=True, show_default=True)
def demo(train_trials: int, fill_points: int | None, soil_points: int, episodes: int,
         targets: str, depth: float | None, samples: int | None, boundary_share: float,
         focus_share: float, replays: int, seed: int, workdir: str | None,
         progress: bool) -> None:
    """Collect, train, serve and run: achieved fill factors of VHGPR and the heuristic."""
    settings = DemoSettings(train_trials=train_trials, fill_points=fill_points,
                            soil_points=soil_points, episodes=episodes,
                            targets=_targets(targets), depth=depth, samples=samples,
                            boundary_share=boundary_share, focus_share=focus_share,
                            replays=replays, seed=seed)
    if seed < 0:
        raise InputError("--seed must be >= 0", field="seed")

    def say(msg: str) -> None:
        click.echo(msg, err=True)

    if workdir is None:
        with tempfile.TemporaryDirectory(prefix="bucketfill-demo-") as tmp:
            result = run_demo(Path(tmp), settings, progress=progress, echo=say)
    else:
        result = run_demo(Path(workdir), settings, progress=progress, echo=say)
    click.echo("")
    click.echo(f"Achieved fill factor (fraction of struck capacity), {settings.episodes} trials "
               f"per target and controller, model {result.model_version}:")
    click.echo(result.table())
    tm = result.timings
    click.echo("")
    click.echo("time (s): " + ", ".join(f"{k} {v:.1f}" for k, v in tm.items()))
