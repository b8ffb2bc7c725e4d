"""The heteroscedasticity study (seed §4.2, Table 4.1) as a report.

Repeated trials in four groups — long/short drag × deep/shallow scoop — in fresh seeded worlds
(:func:`bucketfill.sim.collector.hetero_study`), and two-sided F-tests of equal fill-factor
variance for every pair of groups. Outputs: ``heteroscedasticity.json`` (groups: n, mean and
standard deviation of the fill in percent; tests: F, p, significant), ``hetero_fills.png`` and
``report.md``.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import asdict
from pathlib import Path
from typing import Any

import numpy as np

from bucketfill.experiments.report import Report, fmt, new_figure
from bucketfill.experiments.settings import HeteroExperimentSettings
from bucketfill.sim.collector import HeteroSettings, hetero_study
from bucketfill.sim.params import WorldParams

Echo = Callable[[str], None]


def _quiet(_msg: str) -> None:
    return None


def run_heteroscedasticity(out: str | Path, settings: HeteroExperimentSettings, *,
                           params: WorldParams | None = None, progress: bool = True,
                           echo: Echo = _quiet) -> dict[str, Any]:
    """Run the study into the report folder ``out``; returns the JSON written."""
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
