"""The heteroscedasticity study (seed §4.2, Table 4.1) as a report.

Repeated trials in four groups — long/short drag × deep/shallow scoop — in fresh seeded worlds
(:func:`bucketfill.sim.collector.hetero_study`), and two-sided F-tests of equal fill-factor
variance for every pair of groups. Outputs: ``heteroscedasticity.json`` (groups: n, mean and
standard deviation of the fill in percent; tests: F, p, significant), ``hetero_fills.png`` and
``report.md``.

With trained fill models (``bundles``, e.g. ``--bundles ROOT``) each group trial's world is
rebuilt before its scoop (:func:`bucketfill.sim.collector.hetero_world`), observed and encoded
as the dig loop would, and the model's prediction of that scoop is set beside the measured
spread: its noise sd ``sqrt(E[exp g])`` and predictive sd, and its mean error. With ``replays``
each scoop is also replayed in copies of its world, which splits the group's variance into the
scoop's own scatter in one bed (``within_bed_sd``) and the spread of the true expected fill over
the group's beds (``between_bed_sd``): a model that reads the bed should predict the former plus
what of the latter its soil state cannot resolve. The rebuilt trials' fills are checked against
the study's (the same worlds).
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import asdict
from pathlib import Path
from typing import Any

import numpy as np

from bucketfill.core.errors import InputError
from bucketfill.experiments.report import Report, fmt, new_figure
from bucketfill.experiments.settings import HeteroExperimentSettings
from bucketfill.sim.collector import (
    HeteroSettings,
    hetero_groups,
    hetero_study,
    hetero_world,
    observe,
    weigh,
)
from bucketfill.sim.params import WorldParams

Echo = Callable[[str], None]


def _quiet(_msg: str) -> None:
    return None


def model_noise_by_group(bundles: dict[str, Any], fills: dict[str, np.ndarray], seed: int,
                         params: WorldParams, settings: HeteroSettings, replays: int = 0,
                         ) -> dict[str, Any]:
    """Each bundle's predicted noise sd, predictive sd and mean error per group (percent points)
    on the study's worlds (``fills`` the study's weighed fills, checked), with the within- and
    between-bed split of the group's spread from ``replays`` replays of each scoop."""
    groups = hetero_groups(settings)
    per_kind: dict[str, dict[str, Any]] = {k: {} for k in bundles}
    beds: dict[str, Any] = {}
    for g_i, (name, (depth, steps, u)) in enumerate(groups.items()):
        n = fills[name].size
        preds: dict[str, list[tuple[float, float, float]]] = {k: [] for k in bundles}
        true_means, within = [], []
        for r in range(n):
            w = hetero_world(g_i, r, seed, params, depth, steps)
            for kind, b in bundles.items():
                s_now = b.encode(observe(w, b.rig.spec)[None])
                pr = b.predict_fill(s_now, np.asarray(u, dtype=float)[None], depth=depth,
                                    dragged=steps * params.drag_step)
                preds[kind].append((float(pr.mean[0]), float(np.exp(pr.mu[0] + pr.s2[0] / 2)),
                                    float(pr.var[0])))
            if replays:
                rep = np.empty(replays)
                for k in range(replays):
                    c = w.copy()
                    c.rng = np.random.default_rng(np.random.SeedSequence([seed, g_i, r, k, 0x4E]))
                    c.scoop(np.asarray(u, dtype=float), settle=False)
                    rep[k] = c.fill_factor()
                true_means.append(rep.mean())
                within.append(rep.var(ddof=1))
            w.scoop(np.asarray(u, dtype=float), settle=False)
            if abs(weigh(w) - fills[name][r]) > 1e-12:
                raise InputError(f"group {name} trial {r} does not rebuild the study's world",
                                 field="params")
        y = fills[name]
        if replays:
            beds[name] = {"within_bed_sd": float(100 * np.sqrt(np.mean(within))),
                          "between_bed_sd": float(100 * np.std(true_means, ddof=1))}
        for kind, rows in preds.items():
            mean, noise, var = (np.array(c) for c in zip(*rows, strict=True))
            err = mean - (np.array(true_means) if replays else y)
            per_kind[kind][name] = {
                "noise_sd": float(100 * np.sqrt(noise.mean())),
                "predictive_sd": float(100 * np.sqrt(var.mean())),
                "measured_sd": float(100 * y.std(ddof=1)),
                "ratio": float(np.sqrt(noise.mean()) / y.std(ddof=1)),
                "mean_bias": float(100 * err.mean()),
                "mean_error_sd": float(100 * err.std(ddof=1)),
                "error_against": "true mean" if replays else "weighed fill",
            }
    out: dict[str, Any] = {"models": per_kind, "replays": replays}
    if beds:
        out["beds"] = beds
    out["ranks_as_measured"], out["within_1_5"] = {}, {}
    for kind, by_group in per_kind.items():
        order_pred = sorted(by_group, key=lambda g: by_group[g]["noise_sd"])
        order_meas = sorted(by_group, key=lambda g: by_group[g]["measured_sd"])
        out["ranks_as_measured"][kind] = order_pred == order_meas
        out["within_1_5"][kind] = sum(
            1 for g in by_group if 1 / 1.5 <= by_group[g]["ratio"] <= 1.5)
    return out


def run_heteroscedasticity(out: str | Path, settings: HeteroExperimentSettings, *,
                           params: WorldParams | None = None, progress: bool = True,
                           echo: Echo = _quiet, bundles: dict[str, Any] | None = None,
                           replays: int = 0) -> dict[str, Any]:
    """Run the study into the report folder ``out``; returns the JSON written. With
    ``bundles`` ({kind: ControllerBundle}) their fill models' predictions per group are added
    (:func:`model_noise_by_group`, ``replays`` replays of each scoop)."""
    s = settings
    groups_settings = HeteroSettings()
    res = hetero_study(repeats=s.repeats, seed=s.seed, params=params,
                       settings=groups_settings, progress=progress)
    groups = {g: {"n": int(y.size), "mean": float(100 * y.mean()),
                  "sd": float(100 * y.std(ddof=1))} for g, y in res.fills.items()}
    tests = [{"a": a, "b": b, "F": f, "p": p, "significant": bool(p < res.alpha)}
             for a, b, f, p in res.tests]
    result = {"settings": {**asdict(s), "groups": asdict(groups_settings)},
              "alpha": res.alpha, "groups": groups, "tests": tests,
              "significant": res.significant, "pairs": len(tests),
              "fills": {g: (100 * y).tolist() for g, y in res.fills.items()}}
    if bundles:
        result["fill_models"] = model_noise_by_group(
            bundles, res.fills, s.seed, params or WorldParams(), groups_settings, replays)
    report = Report(out, "Heteroscedasticity of the fill factor (F-tests)")
    g = groups_settings
    report.section("Set-up", f"""
Four groups of {s.repeats} trials each in fresh worlds (seed {s.seed}): LD = long drag
({g.long_steps} steps at {g.long_depth:g} m), SD = short drag ({g.short_steps} steps at
{g.short_depth:g} m); DS = deep scoop u = {list(g.deep_u)} m, SS = shallow scoop (pure rotation,
u = {list(g.shallow_u)}). Fill factors in percent of struck capacity. Two-sided F-test of equal
variances for every pair, significance level {res.alpha}.""")
    report.section("Groups")
    report.table(["group", "n", "mean fill (%)", "sd (points)"],
                 [[k, v["n"], fmt(v["mean"]), fmt(v["sd"], 2)] for k, v in groups.items()])
    report.section("F-tests (cf. seed Table 4.1)")
    report.table(["pair", "F = var a / var b", "p (two-sided)", f"p < {res.alpha}"],
                 [[f"{t['a']} vs {t['b']}", fmt(t["F"], 3), f"{t['p']:.3g}",
                   "yes" if t["significant"] else "no"] for t in tests])
    report.text(f"{res.significant} of {len(tests)} pairs have different variances at "
                f"p < {res.alpha}.")
    if bundles:
        fm = result["fill_models"]
        report.section("The fill models' noise per group")
        rows = []
        for kind, per in fm["models"].items():
            for gname, v in per.items():
                bed = fm.get("beds", {}).get(gname, {})
                rows.append([kind, gname, fmt(v["measured_sd"], 2),
                             fmt(bed.get("within_bed_sd"), 2), fmt(bed.get("between_bed_sd"), 2),
                             fmt(v["noise_sd"], 2), fmt(v["ratio"], 2),
                             fmt(v["mean_bias"], 2), fmt(v["mean_error_sd"], 2)])
        report.table(["model", "group", "measured sd", "within bed", "between beds",
                      "noise sd", "ratio", "mean bias", "mean error sd"], rows)
        report.text("Points of fill. Ranks as measured: " + ", ".join(
            f"{k} {'yes' if v else 'no'}" for k, v in fm["ranks_as_measured"].items())
            + "; groups within ×1.5: " + ", ".join(
            f"{k} {v} of 4" for k, v in fm["within_1_5"].items()) + ".")
    fig, axes = new_figure(size=(5.5, 3.6))
    ax = axes[0][0]
    names = list(res.fills)
    ax.boxplot([100 * res.fills[n] for n in names], tick_labels=names)
    for i, n in enumerate(names):
        y = 100 * res.fills[n]
        jitter = np.random.default_rng(i).uniform(-0.12, 0.12, y.size)
        ax.scatter(i + 1 + jitter, y, s=8, alpha=0.6)
    ax.set_ylabel("fill factor (% of struck capacity)")
    ax.set_title("fill factor per group")
    fig.tight_layout()
    report.figure("hetero_fills.png", fig, "Fill factors of the four groups (boxes and trials).")
    report.json("heteroscedasticity.json", result)
    report.write()
    echo(f"[hetero] {res.significant} of {len(tests)} pairs differ at p < {res.alpha}")
    return result


def hetero_table(result: dict[str, Any]) -> str:
    """The F-test table as plain text."""
    lines = [f"{'pair':<16} {'F':>9} {'p':>10}"]
    for t in result["tests"]:
        mark = " *" if t["significant"] else ""
        lines.append(f"{t['a'] + ' vs ' + t['b']:<16} {t['F']:9.3f} {t['p']:10.3g}{mark}")
    lines.append(f"{result['significant']} of {result['pairs']} pairs differ at "
                 f"p < {result['alpha']} (*)")
    return "\n".join(lines)
