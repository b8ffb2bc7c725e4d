"""``bucketfill experiment all``: every experiment from one seed into one report folder.

Layout of ``out``: ``trials/`` (the training data, collected once), ``models/`` (the VHGPR and
homoscedastic bundle sets, trained once and shared by closed-loop and cost-trace), and one
report folder per experiment — ``heteroscedasticity/``, ``learning-curves/``, ``closed-loop/``,
``cost-trace/`` — with an index ``report.md`` and ``all.json`` (each experiment's run time and
headline numbers).
"""

from __future__ import annotations

import time
from collections.abc import Callable
from dataclasses import dataclass, field, replace
from pathlib import Path
from typing import Any

from bucketfill.experiments.closed_loop import run_closed_loop
from bucketfill.experiments.cost_trace import run_cost_trace
from bucketfill.experiments.data import ensure_data, train_controllers, world_params
from bucketfill.experiments.heteroscedasticity import run_heteroscedasticity
from bucketfill.experiments.learning_curves import run_learning_curves
from bucketfill.experiments.report import Report, fmt
from bucketfill.experiments.settings import (
    ClosedLoopSettings,
    CostTraceSettings,
    DataSettings,
    HeteroExperimentSettings,
    LearningCurveSettings,
)

Echo = Callable[[str], None]


def _quiet(_msg: str) -> None:
    return None


@dataclass(frozen=True)
class SuiteSettings:
    """The settings of every experiment; :meth:`seeded` gives them all one seed."""

    data: DataSettings = field(default_factory=DataSettings)
    hetero: HeteroExperimentSettings = field(default_factory=HeteroExperimentSettings)
    learning: LearningCurveSettings = field(default_factory=LearningCurveSettings)
    closed_loop: ClosedLoopSettings = field(default_factory=ClosedLoopSettings)
    cost_trace: CostTraceSettings = field(default_factory=CostTraceSettings)

    def seeded(self, seed: int) -> SuiteSettings:
        d = replace(self.data, seed=seed)
        return SuiteSettings(
            data=d, hetero=replace(self.hetero, seed=seed),
            learning=replace(self.learning, seed=seed, data=d),
            closed_loop=replace(self.closed_loop, seed=seed, data=d,
                                stats=replace(self.closed_loop.stats, seed=seed)),
            cost_trace=replace(self.cost_trace, seed=seed, data=d))


def run_all(out: str | Path, settings: SuiteSettings, *, data: str | Path | None = None,
            progress: bool = True, echo: Echo = _quiet) -> dict[str, Any]:
    """Run every experiment into ``out`` (see the module docstring); returns ``all.json``."""
    s = settings
    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    t_all = time.perf_counter()
    times: dict[str, float] = {}
    headline: dict[str, Any] = {}

    t = time.perf_counter()
    data_path = ensure_data(out, data, s.data, progress=progress, echo=echo)
    params = world_params(data_path)
    times["data"] = time.perf_counter() - t

    t = time.perf_counter()
    echo("[all] 1/4 heteroscedasticity")
    het = run_heteroscedasticity(out / "heteroscedasticity", s.hetero, params=params,
                                 progress=progress, echo=echo)
    times["heteroscedasticity"] = time.perf_counter() - t
    headline["heteroscedasticity"] = {"significant": het["significant"], "pairs": het["pairs"]}

    t = time.perf_counter()
    echo("[all] 2/4 learning curves")
    lc = run_learning_curves(out / "learning-curves", s.learning, data=data_path,
                             progress=progress, echo=echo)
    times["learning_curves"] = time.perf_counter() - t
    headline["learning_curves"] = {m: {k: {"n": c["n"][-1], "nmse": c["nmse"][-1],
                                           "nlpd": c["nlpd"][-1]} for k, c in per.items()}
                                   for m, per in lc["curves"].items()}

    t = time.perf_counter()
    echo("[all] training the controllers")
    kinds = [c for c in s.closed_loop.controllers if c != "heuristic"]
    if "vhgpr" not in kinds:
        kinds.append("vhgpr")
    models = train_controllers(data_path, out / "models", s.data, kinds, echo=echo)
    times["training"] = time.perf_counter() - t

    t = time.perf_counter()
    echo("[all] 3/4 closed loop")
    cl = run_closed_loop(out / "closed-loop", s.closed_loop, data=data_path, trained=models,
                         progress=progress, echo=echo)
    times["closed_loop"] = time.perf_counter() - t
    headline["closed_loop"] = {"summary": cl.summary, "goals": cl.goals}

    t = time.perf_counter()
    echo("[all] 4/4 cost trace")
    ct = run_cost_trace(out / "cost-trace", s.cost_trace, trained=models["vhgpr"],
                        progress=progress, echo=echo)
    times["cost_trace"] = time.perf_counter() - t
    headline["cost_trace"] = ct["summary"]
    times["total"] = time.perf_counter() - t_all

    result = {"seed": s.data.seed, "data": str(data_path), "times_s": times,
              "headline": headline, "closed_loop_table": cl.table()}
    report = Report(out, "bucketfill experiments (seed Chapter 4 on the simulator)")
    report.section("Reports", "\n".join([
        "- [Heteroscedasticity](heteroscedasticity/report.md): "
        f"{het['significant']} of {het['pairs']} pairs differ.",
        "- [Learning curves](learning-curves/report.md)",
        "- [Closed-loop fill control](closed-loop/report.md)",
        "- [Cost trace](cost-trace/report.md)"]))
    report.section("Closed loop")
    report.text("```\n" + cl.table() + "\n```")
    report.section("Run time", ", ".join(f"{k}: {fmt(v, 0)} s" for k, v in times.items()))
    report.json("all.json", result)
    report.write()
    return result
