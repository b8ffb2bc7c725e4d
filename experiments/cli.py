"""``bucketfill experiment <name>``: the seed's Chapter 4 experiments on the simulator.

Each command writes a report folder (``--out``): ``report.md``, JSON results and PNG figures.
Torch runs single-threaded in these processes (``--threads``): on a shared two-core machine two
torch threads thrash.
"""

from __future__ import annotations

import time
from pathlib import Path
from typing import Any

import click

from bucketfill.core.errors import InputError
from bucketfill.experiments.settings import (
    TARGETS,
    ClosedLoopSettings,
    CostTraceSettings,
    DataSettings,
    HeteroExperimentSettings,
    LearningCurveSettings,
    StatsSettings,
)
from bucketfill.sim.options import boundary_share_option, focus_share_option


def _floats(text: str, name: str) -> tuple[float, ...]:
    try:
        vals = tuple(float(v) for v in text.split(",") if v.strip())
    except ValueError:
        raise InputError(f"--{name} must be comma-separated numbers, got {text!r}",
                         field=name) from None
    if not vals:
        raise InputError(f"--{name} is empty", field=name)
    return vals


def _ints(text: str, name: str) -> tuple[int, ...]:
    try:
        return tuple(int(v) for v in text.split(",") if v.strip())
    except ValueError:
        raise InputError(f"--{name} must be comma-separated integers, got {text!r}",
                         field=name) from None


def _pair(text: str, name: str) -> tuple[float, float]:
    vals = _floats(text, name)
    if len(vals) != 2:
        raise InputError(f"--{name} must be two numbers MIN,MAX, got {text!r}", field=name)
    return vals[0], vals[1]


def _threads(n: int) -> None:
    """Run torch with ``n`` threads until the command ends (then restore the count)."""
    import torch

    prev = torch.get_num_threads()
    torch.set_num_threads(n)
    ctx = click.get_current_context(silent=True)
    if ctx is not None:
        ctx.call_on_close(lambda: torch.set_num_threads(prev))


def _say(msg: str) -> None:
    click.echo(msg, err=True)


def _out(ctx_out: str) -> Path:
    p = Path(ctx_out)
    if p.exists() and not p.is_dir():
        raise InputError(f"--out {p} exists and is not a folder", field="out")
    return p


def data_options(f: Any) -> Any:
    """--data, --trials, --fill-points, --soil-points."""
    f = click.option("--soil-points", type=int, default=DataSettings.soil_points,
                     show_default=True, help="Training points of each soil model.")(f)
    f = click.option("--fill-points", type=int, default=DataSettings.fill_points,
                     show_default=True, help="Training points of the fill model.")(f)
    f = click.option("--trials", type=int, default=DataSettings.trials, show_default=True,
                     help="Simulator trials to collect when --data is not given.")(f)
    f = click.option("--data", type=click.Path(file_okay=False), default=None,
                     help="Train on this trial data set instead of collecting one.")(f)
    return f


def common_options(f: Any) -> Any:
    """--out, --seed, --threads, --progress."""
    f = click.option("--progress/--no-progress", default=True, show_default=True)(f)
    f = click.option("--threads", type=click.IntRange(min=1), default=1, show_default=True,
                     help="torch threads.")(f)
    f = click.option("--seed", type=click.IntRange(min=0), default=0, show_default=True)(f)
    f = click.option("--out", required=True, type=click.Path(), help="Report folder.")(f)
    return f


@click.group("experiment")
def experiment() -> None:
    """The seed's Chapter 4 experiments on the simulator (report folders: Markdown, JSON, PNG)."""


replays_option = click.option(
    "--replays", type=int, default=ClosedLoopSettings.replays, show_default=True,
    help="Rerun each executed (evaluation) scoop this many times in a copy of its world from "
         "just before it, for the world-expected scores (0: none).")


def _closed_loop_settings(episodes: int, seed: int, targets: str, depth_range: str,
                          samples: int | None, controllers: str, bootstrap: int,
                          data: DataSettings, replays: int = ClosedLoopSettings.replays
                          ) -> ClosedLoopSettings:
    return ClosedLoopSettings(
        episodes=episodes, seed=seed, targets=_floats(targets, "targets"),
        depth_range=_pair(depth_range, "depth-range"), samples=samples,
        controllers=tuple(c.strip() for c in controllers.split(",") if c.strip()),
        replays=replays, data=data, stats=StatsSettings(resamples=bootstrap, seed=seed))


@experiment.command("closed-loop")
@common_options
@data_options
@click.option("--bundles", type=click.Path(file_okay=False), default=None,
              help="Use the trained bundle sets ROOT/vhgpr and ROOT/homoscedastic instead of "
                   "training.")
@click.option("--episodes", type=int, default=ClosedLoopSettings.episodes, show_default=True,
              help="Episodes per target and controller.")
@click.option("--targets", default=",".join(f"{t:.2f}" for t in TARGETS), show_default=True,
              help="Target fill factors (fractions), comma-separated.")
@click.option("--depth-range", default="0.005,0.05", show_default=True,
              help="Penetration depths drawn uniformly in MIN,MAX (m).")
@click.option("--samples", type=int, default=None,
              help="Decide by importance sampling with this many samples per drag option "
              "(default: the controller's quadrature).")
@click.option("--controllers", default="vhgpr,homoscedastic,heuristic", show_default=True)
@click.option("--bootstrap", type=int, default=StatsSettings.resamples, show_default=True,
              help="Bootstrap resamples.")
@replays_option
@boundary_share_option
@focus_share_option
def closed_loop(out: str, seed: int, threads: int, progress: bool, data: str | None,
                trials: int, fill_points: int, soil_points: int, bundles: str | None,
                episodes: int, targets: str, depth_range: str, samples: int | None,
                controllers: str, bootstrap: int, replays: int, boundary_share: float,
                focus_share: float) -> None:
    """Closed-loop fill control: VHGPR, homoscedastic GP and heuristic (seed Fig 4-6)."""
    from bucketfill.experiments.closed_loop import run_closed_loop, world_table

    _threads(threads)
    t0 = time.perf_counter()
    ds = DataSettings(trials=trials, fill_points=fill_points, soil_points=soil_points, seed=seed,
                      boundary_share=boundary_share, focus_share=focus_share)
    s = _closed_loop_settings(episodes, seed, targets, depth_range, samples, controllers,
                              bootstrap, ds, replays)
    res = run_closed_loop(_out(out), s, data=data, bundles=bundles, progress=progress,
                          echo=_say)
    click.echo(res.table())
    if s.replays:
        click.echo(f"world-expected ({s.replays} reruns of every executed scoop):")
        click.echo(world_table(res.stats))
    for k, v in res.goals.items():
        click.echo(f"{k}: {v}")
    click.echo(f"report: {res.out / 'report.md'} ({time.perf_counter() - t0:.0f} s)")


@experiment.command("flywheel")
@common_options
@click.option("--rounds", type=int, default=3, show_default=True,
              help="Rounds of collect-in-the-loop, export, retrain.")
@click.option("--episodes", type=int, default=10, show_default=True,
              help="Closed-loop episodes per target and round (they become training data).")
@click.option("--initial-trials", type=int, default=150, show_default=True,
              help="Random trials of model 0.")
@click.option("--reference-trials", type=int, default=400, show_default=True,
              help="Random trials of the reference model.")
@click.option("--eval-episodes", type=int, default=10, show_default=True,
              help="Evaluation episodes per target and model (the same worlds for all).")
@click.option("--fill-points", type=int, default=250, show_default=True)
@click.option("--soil-points", type=int, default=500, show_default=True)
@click.option("--targets", default=",".join(f"{t:.2f}" for t in TARGETS), show_default=True,
              help="Target fill factors (fractions), comma-separated.")
@click.option("--samples", type=int, default=None,
              help="Decide by importance sampling with this many samples per drag option "
              "(default: the controller's quadrature).")
@boundary_share_option
@focus_share_option
@click.option("--explore-sd", type=float, default=0.0, show_default=True,
              help="Collection rounds: the executed scoop is the optimum plus a Gaussian step of "
              "this many scoop-box widths per coordinate (0: the optimum).")
@click.option("--explore-drag", type=float, default=0.0, show_default=True,
              help="Collection rounds: the chance of one more drag where the controller would "
              "scoop (0: never).")
@replays_option
@click.option("--holdout", type=float, default=0.0, show_default=True,
              help="Share of each data set's trials its training holds out for the bundle's "
                   "metrics (0: every model trains on everything it has).")
def flywheel(out: str, seed: int, threads: int, progress: bool, rounds: int, episodes: int,
             initial_trials: int, reference_trials: int, eval_episodes: int, fill_points: int,
             soil_points: int, targets: str, samples: int | None,
             boundary_share: float, focus_share: float, explore_sd: float,
             explore_drag: float, replays: int, holdout: float) -> None:
    """The data flywheel: start from random trials, then collect with the model, retrain."""
    from bucketfill.experiments.flywheel import FlywheelSettings, run_flywheel

    _threads(threads)
    s = FlywheelSettings(rounds=rounds, episodes=episodes, initial_trials=initial_trials,
                         reference_trials=reference_trials, eval_episodes=eval_episodes,
                         fill_points=fill_points, soil_points=soil_points,
                         targets=_floats(targets, "targets"), samples=samples,
                         boundary_share=boundary_share, focus_share=focus_share,
                         explore_sd=explore_sd, explore_drag=explore_drag, replays=replays,
                         holdout=holdout, seed=seed)
    res = run_flywheel(_out(out), s, progress=progress, echo=_say)
    for key, ev in res["evaluation"].items():
        click.echo(f"{key:<10} {ev['n_trials']:4d} trials  " + "  ".join(
            f"{k} %: RMSE {v['rmse']:.1f}"
            + (f" (world {v['world']['rmse']:.1f})" if v.get("world") else "")
            + f" bias {v['pred_bias']:+.1f} cov {v['coverage_90']}"
            for k, v in ev["scores"].items()))
    click.echo(f"report: {Path(out) / 'report.md'} ({res['seconds']:.0f} s)")


@experiment.command("designs")
@common_options
@click.option("--focus-shares", default="0,0.1", show_default=True,
              help="The collection designs: focus shares, comma-separated (the first is the "
              "reference of the paired differences).")
@click.option("--seeds", "seeds_text", default="0,1,2,3", show_default=True,
              help="Data seeds every design is run at, comma-separated.")
@click.option("--trials", type=int, default=400, show_default=True)
@click.option("--fill-points", type=int, default=250, show_default=True)
@click.option("--soil-points", type=int, default=1000, show_default=True)
@click.option("--episodes", type=int, default=30, show_default=True,
              help="Closed-loop episodes per target (VHGPR).")
@click.option("--targets", default=",".join(f"{t:.2f}" for t in TARGETS), show_default=True)
@click.option("--fresh-trials", type=int, default=250, show_default=True,
              help="Fresh random trials the fill models are scored on.")
@click.option("--focus-trials", type=int, default=150, show_default=True,
              help="Fresh trials in the focus region the fill models are scored on.")
def designs(out: str, seed: int, threads: int, progress: bool, focus_shares: str,
            seeds_text: str, trials: int, fill_points: int, soil_points: int, episodes: int,
            targets: str, fresh_trials: int, focus_trials: int) -> None:
    """Collection designs compared over several data seeds (closed loop and fixed states)."""
    from bucketfill.experiments.designs import DesignSettings, designs_table, run_designs

    _threads(threads)
    s = DesignSettings(focus_shares=_floats(focus_shares, "focus-shares"),
                       seeds=_ints(seeds_text, "seeds"), trials=trials, fill_points=fill_points,
                       soil_points=soil_points, episodes=episodes,
                       targets=_floats(targets, "targets"), fresh_trials=fresh_trials,
                       focus_trials=focus_trials)
    res = run_designs(_out(out), s, progress=progress, echo=_say)
    click.echo(designs_table(res))
    click.echo(f"report: {Path(out) / 'report.md'} ({res['seconds']:.0f} s)")


@experiment.command("learning-curves")
@common_options
@data_options
@click.option("--fill-sizes", default=",".join(map(str, LearningCurveSettings.fill_sizes)),
              show_default=True, help="Training sizes of the fill model.")
@click.option("--soil-sizes", default=",".join(map(str, LearningCurveSettings.soil_sizes)),
              show_default=True, help="Training sizes of each soil model.")
@click.option("--repeats", type=int, default=LearningCurveSettings.repeats, show_default=True,
              help="Random subsets per size (averaged).")
@click.option("--fresh-trials", type=int, default=LearningCurveSettings.fresh_trials,
              show_default=True,
              help="Also score every fit on this many fresh trials of the data's world (0: none).")
@click.option("--fresh-seed", type=int, default=LearningCurveSettings.fresh_seed,
              show_default=True, help="Seed of the fresh trials (not the data's).")
def learning_curves(out: str, seed: int, threads: int, progress: bool, data: str | None,
                    trials: int, fill_points: int, soil_points: int, fill_sizes: str,
                    soil_sizes: str, repeats: int, fresh_trials: int, fresh_seed: int) -> None:
    """Held-out NMSE and NLPD against training-set size, VHGPR and homoscedastic GP (seed
    Fig 4-3, 4-4). --fill-points/--soil-points are not used here (see --*-sizes)."""
    from bucketfill.experiments.learning_curves import (
        curves_table,
        gains_table,
        run_learning_curves,
    )

    _threads(threads)
    t0 = time.perf_counter()
    s = LearningCurveSettings(
        fill_sizes=_ints(fill_sizes, "fill-sizes"), soil_sizes=_ints(soil_sizes, "soil-sizes"),
        repeats=repeats, fresh_trials=fresh_trials, fresh_seed=fresh_seed, seed=seed,
        data=DataSettings(trials=trials, fill_points=fill_points, soil_points=soil_points,
                          seed=seed))
    res = run_learning_curves(_out(out), s, data=data, progress=progress, echo=_say)
    click.echo(curves_table(res))
    click.echo("NLPD gain of VHGPR over the homoscedastic GP (nats ± se):")
    click.echo(gains_table(res))
    click.echo(f"report: {Path(out) / 'report.md'} ({time.perf_counter() - t0:.0f} s)")


@experiment.command("noise-ceiling")
@common_options
@data_options
@click.option("--replays", type=int, default=16, show_default=True,
              help="Replays of each held-out trial's scoop in copies of its rebuilt world.")
@click.option("--max-trials", type=int, default=200, show_default=True,
              help="Held-out trials replayed at most.")
def noise_ceiling(out: str, seed: int, threads: int, progress: bool, data: str | None,
                  trials: int, fill_points: int, soil_points: int, replays: int,
                  max_trials: int) -> None:
    """How much a heteroscedastic fill model can gain on the data: the held-out trials' true
    fill sd from replays, the expected NLPD gain of knowing it, and VHGPR's realised gain over
    the homoscedastic GP (the learning curves' split). --soil-points is not used here."""
    from bucketfill.experiments.noise_ceiling import (
        NoiseCeilingSettings,
        ceiling_table,
        run_noise_ceiling,
    )

    _threads(threads)
    s = NoiseCeilingSettings(replays=replays, max_trials=max_trials, fill_points=fill_points,
                             seed=seed, data=DataSettings(trials=trials, fill_points=fill_points,
                                                          soil_points=soil_points, seed=seed))
    res = run_noise_ceiling(_out(out), s, data=data, progress=progress, echo=_say)
    click.echo(ceiling_table(res))
    click.echo(f"report: {Path(out) / 'report.md'} ({res['run_s']:.0f} s)")


@experiment.command("cost-trace")
@common_options
@data_options
@click.option("--bundles", type=click.Path(file_okay=False), default=None,
              help="Use the trained bundle set ROOT/vhgpr instead of training.")
@click.option("--target", type=float, default=CostTraceSettings.target, show_default=True,
              help="Target fill factor (fraction).")
@click.option("--depth", type=float, default=CostTraceSettings.depth, show_default=True,
              help="Penetration depth (m).")
@click.option("--replays", type=int, default=CostTraceSettings.replays, show_default=True,
              help="Replays of the optimal scoop per step.")
@click.option("--samples", type=int, default=None,
              help="Decide by importance sampling with this many samples per drag option "
              "(default: the controller's quadrature).")
def cost_trace(out: str, seed: int, threads: int, progress: bool, data: str | None,
               trials: int, fill_points: int, soil_points: int, bundles: str | None,
               target: float, depth: float, replays: int, samples: int | None) -> None:
    """Predicted against actual cost of scooping along one drag (seed Fig 4-5)."""
    from bucketfill.experiments.cost_trace import run_cost_trace, trace_table

    _threads(threads)
    t0 = time.perf_counter()
    s = CostTraceSettings(
        target=target, depth=depth, replays=replays, samples=samples, seed=seed,
        data=DataSettings(trials=trials, fill_points=fill_points, soil_points=soil_points,
                          seed=seed))
    res = run_cost_trace(_out(out), s, data=data, bundles=bundles, progress=progress, echo=_say)
    click.echo(trace_table(res))
    click.echo(f"report: {Path(out) / 'report.md'} ({time.perf_counter() - t0:.0f} s)")


@experiment.command("heteroscedasticity")
@common_options
@click.option("--repeats", type=int, default=HeteroExperimentSettings.repeats,
              show_default=True, help="Trials per group.")
@click.option("--bundles", type=click.Path(file_okay=False), default=None,
              help="Also compare the fill models of the bundle sets under ROOT (vhgpr, "
                   "homoscedastic, those present) with each group's spread.")
@click.option("--replays", type=click.IntRange(min=0), default=0, show_default=True,
              help="With --bundles: replays of each scoop in copies of its world (the within-"
                   "and between-bed split of each group's spread).")
def heteroscedasticity(out: str, seed: int, threads: int, progress: bool, repeats: int,
                       bundles: str | None, replays: int) -> None:
    """F-tests of the fill-factor variance between the seed's four groups (seed Table 4.1)."""
    from bucketfill.experiments.data import load_controllers
    from bucketfill.experiments.heteroscedasticity import hetero_table, run_heteroscedasticity
    from bucketfill.models.bundleset import find_bundle_sets
    from bucketfill.sim.params import WorldParams

    _threads(threads)
    t0 = time.perf_counter()
    loaded, params = None, None
    if bundles is not None:
        kinds = [k for k in ("vhgpr", "homoscedastic") if k in find_bundle_sets(bundles)]
        if not kinds:
            raise InputError(f"--bundles {bundles}: no vhgpr or homoscedastic bundle set",
                             field="bundles")
        loaded = load_controllers(bundles, kinds)
        params = WorldParams.from_rig(loaded[kinds[0]].rig)
    elif replays:
        raise InputError("--replays needs --bundles", field="replays")
    res = run_heteroscedasticity(_out(out), HeteroExperimentSettings(repeats=repeats, seed=seed),
                                 params=params, progress=progress, echo=_say, bundles=loaded,
                                 replays=replays)
    click.echo(hetero_table(res))
    if loaded:
        for kind, per in res["fill_models"]["models"].items():
            click.echo(f"{kind}: " + "  ".join(
                f"{g} noise sd {v['noise_sd']:.2f} / measured {v['measured_sd']:.2f} "
                f"(x{v['ratio']:.2f})" for g, v in per.items()))
    click.echo(f"report: {Path(out) / 'report.md'} ({time.perf_counter() - t0:.0f} s)")


@experiment.command("all")
@common_options
@data_options
@click.option("--episodes", type=int, default=ClosedLoopSettings.episodes, show_default=True,
              help="Closed-loop episodes per target and controller.")
@click.option("--samples", type=int, default=None,
              help="Decide by importance sampling with this many samples per drag option "
              "(default: the controller's quadrature).")
@click.option("--fill-sizes", default=",".join(map(str, LearningCurveSettings.fill_sizes)),
              show_default=True)
@click.option("--soil-sizes", default=",".join(map(str, LearningCurveSettings.soil_sizes)),
              show_default=True)
@click.option("--hetero-repeats", type=int, default=HeteroExperimentSettings.repeats,
              show_default=True)
@click.option("--replays", type=int, default=CostTraceSettings.replays, show_default=True)
@click.option("--bootstrap", type=int, default=StatsSettings.resamples, show_default=True)
def all_experiments(out: str, seed: int, threads: int, progress: bool, data: str | None,
                    trials: int, fill_points: int, soil_points: int, episodes: int,
                    samples: int | None, fill_sizes: str, soil_sizes: str, hetero_repeats: int,
                    replays: int, bootstrap: int) -> None:
    """Every experiment from one seed (report folders under --out); prints the run time."""
    from bucketfill.experiments.suite import SuiteSettings, run_all

    _threads(threads)
    t0 = time.perf_counter()
    d = DataSettings(trials=trials, fill_points=fill_points, soil_points=soil_points, seed=seed)
    s = SuiteSettings(
        data=d,
        hetero=HeteroExperimentSettings(repeats=hetero_repeats),
        learning=LearningCurveSettings(fill_sizes=_ints(fill_sizes, "fill-sizes"),
                                       soil_sizes=_ints(soil_sizes, "soil-sizes")),
        closed_loop=ClosedLoopSettings(episodes=episodes, samples=samples,
                                       stats=StatsSettings(resamples=bootstrap)),
        cost_trace=CostTraceSettings(replays=replays, samples=samples),
    ).seeded(seed)
    res = run_all(_out(out), s, data=data, progress=progress, echo=_say)
    click.echo(res["closed_loop_table"])
    for k, v in res["headline"]["closed_loop"]["goals"].items():
        click.echo(f"{k}: {v}")
    click.echo(f"report: {Path(out) / 'report.md'}")
    click.echo(f"run time: {time.perf_counter() - t0:.0f} s "
               + " ".join(f"{k}={v:.0f}s" for k, v in res["times_s"].items()))
