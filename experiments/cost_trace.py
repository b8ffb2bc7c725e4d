"""Predicted against actual cost of scooping along one drag (seed Fig 4-5).

One simulated world is penetrated to ``depth`` and dragged one step at a time to the end of the
stroke. At every step (the soil state s from the depth map) the VHGPR controller gives its
optimal scoop u_opt(s), the predicted scooping cost C_s(s, u_opt(s)) and the predicted cost of
dragging one more step C_d (its transition decision). The *actual* cost of that scoop,
E[(y − y_d)²], is estimated afterwards by running u_opt in ``replays`` copies of the world
(:meth:`bucketfill.sim.World.copy`), each with a fresh random stream for the scoop (the heap,
retention and collapse draws), measuring the true fill in the bucket. Costs are in fill
fraction² (multiply by 10⁴ for percent points²).

Outputs: ``cost_trace.json`` (per step: dragged length, soil state, u_opt, predicted cost, mean
and variance, predicted C_d of one step, the decision, actual cost with its standard error, the
replay fills), ``cost_trace.png`` and ``report.md``.
"""

from __future__ import annotations

import math
import time
from collections.abc import Callable
from dataclasses import asdict
from pathlib import Path
from typing import Any

import numpy as np

from bucketfill.core.errors import InputError
from bucketfill.core.trials import TrialDataset
from bucketfill.experiments.data import ensure_data, load_controllers, train_controllers
from bucketfill.experiments.report import Report, fmt, new_figure, text_table
from bucketfill.experiments.settings import CostTraceSettings
from bucketfill.models.bundleset import ControllerBundle
from bucketfill.sim.params import WorldParams
from bucketfill.sim.world import World

Echo = Callable[[str], None]


def _quiet(_msg: str) -> None:
    return None


def replay_costs(world: World, u: np.ndarray, target: float, replays: int,
                 seed: int) -> np.ndarray:
    """Fills (fractions, (replays,)) of scoop ``u`` run in copies of ``world``, each copy's
    physics random stream reseeded from ``(seed, r)``; ``world`` itself is left unchanged."""
    fills = np.empty(replays)
    for r in range(replays):
        w = world.copy()
        w.rng = np.random.default_rng(np.random.SeedSequence([seed, r, 0xC057]))
        w.scoop(np.asarray(u, dtype=float), settle=False)
        fills[r] = w.fill_factor()
    return fills


def run_cost_trace(out: str | Path, settings: CostTraceSettings, *,
                   data: str | Path | None = None, bundles: str | Path | None = None,
                   trained: ControllerBundle | None = None, progress: bool = True,
                   echo: Echo = _quiet) -> dict[str, Any]:
    """Run the cost trace into the report folder ``out``; returns the JSON written.

    The VHGPR bundle set comes from ``trained``, else ``bundles`` (``ROOT/vhgpr/``), else it is
    trained on ``data`` (or on trials collected into ``out/trials``).
    """
    from bucketfill.sim.collector import observe

    s = settings
    out = Path(out)
    t_all = time.perf_counter()
    if trained is not None:
        bundle = trained
    elif bundles is not None:
        bundle = load_controllers(bundles, ["vhgpr"])["vhgpr"]
    else:
        path = ensure_data(out, data, s.data, progress=progress, echo=echo)
        bundle = train_controllers(path, out / "models", s.data, ["vhgpr"], echo=echo)["vhgpr"]
    params, spec = WorldParams.from_rig(bundle.rig), bundle.rig.spec
    if data is not None and trained is None and bundles is None:
        params = WorldParams.from_dict(TrialDataset(data).manifest["world"])
    if not params.depth_min <= s.depth <= params.depth_max:
        raise InputError(f"depth {s.depth} m outside the world's [{params.depth_min}, "
                         f"{params.depth_max}] m", field="depth")
    world = World(seed=s.seed, params=params)
    world.tare()
    world.penetrate(s.depth)
    n_steps = math.floor(params.stroke / params.drag_step + 1e-9)
    bar = None
    if progress:
        from tqdm import tqdm

        bar = tqdm(total=n_steps + 1, unit="step", desc="cost trace")
    steps: list[dict[str, Any]] = []
    dragged = 0.0
    try:
        for i in range(n_steps + 1):
            dm = observe(world, spec)
            state = bundle.encode(dm[None])
            remaining = max(0.0, params.stroke - dragged)
            dec = bundle.decide_transition(state, s.target, remaining, k=s.samples,
                                           depth=s.depth, dragged=dragged)
            u = np.clip(dec.scoop.action, params.scoop_box_array[:, 0],
                        params.scoop_box_array[:, 1])
            fills = replay_costs(world, u, s.target, s.replays, s.seed * 1000 + i)
            sq = (fills - s.target) ** 2
            steps.append({
                "step": i, "dragged": dragged, "soil_state": state[0].tolist(),
                "action": u.tolist(), "predicted_cost": dec.scoop_cost,
                "predicted_fill": dec.scoop.mean, "predicted_var": dec.scoop.var,
                "predicted_drag_cost": dec.drag_options[0].cost if dec.drag_options else None,
                "predicted_drag_stderr": dec.drag_options[0].stderr if dec.drag_options
                else None,
                "decision": dec.decision,
                "actual_cost": float(sq.mean()),
                "actual_cost_stderr": float(sq.std(ddof=1) / math.sqrt(sq.size)),
                "actual_fill_mean": float(fills.mean()),
                "actual_fill_sd": float(fills.std(ddof=1)),
                "replay_fills": fills.tolist(),
            })
            if bar is not None:
                bar.update(1)
            if i == n_steps or world.remaining_stroke() < params.drag_step - 1e-9:
                break
            world.drag(params.drag_step)
            dragged += params.drag_step
    finally:
        if bar is not None:
            bar.close()
    pred = np.array([st["predicted_cost"] for st in steps])
    act = np.array([st["actual_cost"] for st in steps])
    first_scoop = next((st["step"] for st in steps if st["decision"] == "scoop"), None)
    i_act = int(np.argmin(act))
    summary = {
        "predicted_best_step": int(np.argmin(pred)), "actual_best_step": i_act,
        "controller_scoop_step": first_scoop,
        "actual_best_cost": float(act[i_act]),
        "actual_cost_at_controller_step": float(act[first_scoop]) if first_scoop is not None
        else None,
        "correlation": float(np.corrcoef(pred, act)[0, 1]) if len(steps) > 2
        and pred.std() > 0 and act.std() > 0 else None,
    }
    result = {"settings": asdict(s), "bundle": {"name": bundle.name, "version": bundle.version},
              "units": "costs in fill fraction squared; fills as fractions",
              "steps": steps, "summary": summary, "run_s": time.perf_counter() - t_all}
    _write(out, s, result)
    echo(f"[cost-trace] {len(steps)} steps in {result['run_s']:.0f} s; actual best step "
         f"{i_act}, controller scoops at step {first_scoop}")
    return result


def trace_table(result: dict[str, Any]) -> str:
    """Per step: dragged length, predicted and actual cost (percent points²), fills."""
    rows = []
    for st in result["steps"]:
        rows.append([st["step"], fmt(100 * st["dragged"], 0), fmt(1e4 * st["predicted_cost"]),
                     fmt(1e4 * st["actual_cost"]), fmt(1e4 * st["actual_cost_stderr"]),
                     fmt(1e4 * st["predicted_drag_cost"]) if st["predicted_drag_cost"]
                     is not None else "-",
                     fmt(100 * st["predicted_fill"]), fmt(100 * st["actual_fill_mean"]),
                     fmt(100 * st["actual_fill_sd"]), st["decision"]])
    return text_table(["step", "dragged cm", "C_s pred", "C_s actual", "± se", "C_d pred",
                       "fill pred %", "fill actual %", "sd", "decision"], rows)


def _write(out: Path, s: CostTraceSettings, result: dict[str, Any]) -> None:
    report = Report(out, "Predicted against actual cost of scooping along one drag")
    sm = result["summary"]
    report.section("Set-up", f"""
One world (seed {s.seed}) penetrated to {s.depth:g} m and dragged step by step; target fill
{100 * s.target:.0f} %. At each step the VHGPR controller's optimal scoop u_opt(s) and its
predicted cost C_s(s, u_opt) (and C_d, the predicted cost of one more drag step) are recorded; the
actual cost E[(y − y_d)²] is the mean over {s.replays} replays of u_opt in copies of the world with
fresh random streams (± its standard error). Costs in percent points² (fill fraction² × 10⁴).""")
    report.section("Results")
    report.text("```\n" + trace_table(result) + "\n```")
    corr = sm["correlation"]
    at_ctrl = sm["actual_cost_at_controller_step"]
    report.text(
        f"Predicted best step {sm['predicted_best_step']}, actual best step "
        f"{sm['actual_best_step']} (actual cost {fmt(1e4 * sm['actual_best_cost'])} points²); "
        f"the controller's decision scoops at step {sm['controller_scoop_step']} (actual cost "
        f"{fmt(1e4 * at_ctrl) if at_ctrl is not None else '-'} points²). Correlation of "
        f"predicted and actual cost along the drag: {fmt(corr, 2) if corr is not None else '-'}.")
    fig, axes = new_figure(ncols=2, size=(4.8, 3.4))
    steps = result["steps"]
    x = np.array([100 * st["dragged"] for st in steps])
    ax = axes[0][0]
    ax.plot(x, [1e4 * st["predicted_cost"] for st in steps], "o-", label="predicted C_s")
    ax.errorbar(x, [1e4 * st["actual_cost"] for st in steps],
                yerr=[2e4 * st["actual_cost_stderr"] for st in steps], fmt="s--", capsize=3,
                label="actual (± 2 se)")
    dc = [(100 * st["dragged"], 1e4 * st["predicted_drag_cost"]) for st in steps
          if st["predicted_drag_cost"] is not None]
    if dc:
        ax.plot(*zip(*dc, strict=True), "^:", label="predicted C_d (one more step)")
    if sm["controller_scoop_step"] is not None:
        ax.axvline(x[sm["controller_scoop_step"]], color="k", lw=1, label="controller scoops")
    ax.set_xlabel("dragged (cm)")
    ax.set_ylabel("cost (percent points²)")
    ax.set_yscale("log")
    ax.legend(fontsize=7)
    ax = axes[0][1]
    pm = np.array([100 * st["predicted_fill"] for st in steps])
    psd = np.array([100 * math.sqrt(max(st["predicted_var"], 0.0)) for st in steps])
    ax.fill_between(x, pm - 2 * psd, pm + 2 * psd, alpha=0.25, label="predicted ± 2 sd")
    ax.plot(x, pm, "-", label="predicted mean")
    for st in steps:
        ax.scatter(np.full(len(st["replay_fills"]), 100 * st["dragged"]),
                   100 * np.array(st["replay_fills"]), s=6, color="tab:red", alpha=0.5)
    ax.axhline(100 * s.target, color="k", lw=1, label="target")
    ax.set_xlabel("dragged (cm)")
    ax.set_ylabel("fill factor of u_opt (%)")
    ax.legend(fontsize=7)
    fig.tight_layout()
    report.figure("cost_trace.png", fig,
                  "Left: predicted and actual cost of scooping with u_opt along one drag (cf. "
                  "seed Fig 4-5). Right: predicted fill of u_opt and the replays' fills (dots).")
    report.json("cost_trace.json", result)
    report.write()
