"""Benchmark: the full-stroke decision, today's path against the fast path, on recorded states.

The soil states are the ones the dig loop meets: closed-loop episodes on the simulated rig,
driven by the bundle set's own controller, record every decide-transition request (soil state,
target, remaining stroke, the arm's depth and dragged length). Each recorded request is then
decided by every path in ``PATHS`` and compared with the reference path:

- agreement: how often the decision (scoop or drag) is the same; for a disagreement, the
  margin of the reference decision in units of its Monte Carlo standard error (a near-tie
  cannot be told apart by either estimator);
- the cost of each drag option against the reference's, in units of the reference's standard
  error; the cost of scooping now (deterministic: relative difference);
- time: the full-stroke decision (remaining stroke 0.36 m, default samples) at a recorded state,
  interleaved, median and p99 of the wall time, the median of the thread's CPU time (less
  inflated than the wall time where other jobs share the cores), and the ratio of each to the
  reference in the same run; the load average before and after.

The reference is the method's estimator as shipped before the fast path (importance sampling,
k = 64 per option, forward-difference Hessians, samples warm-started at their option's optimum);
the fast paths add closed-form derivatives (``hessian="analytic"``: the fill model's fused jet
and its Newton loop, compiled (``engine="compiled"``, the default; "defaults, numpy loop" is the
same iteration as numpy operations), the noise variance's curvature term reused while below
``curvature_reuse_rtol``), first-order predicted warm starts (``warm_start="predicted"``) and
the quadrature of the look-ahead (``sampler="quadrature"``: the 12-node degree-7 rule,
``quadrature_rule="degree7"``, the default; "defaults, 5 x 5 product rule" the Gauss–Hermite
product rule), and the defaults
add the amortised starts of the scoop optimiser (``starts="amortised"``: each problem starts
from the optimum of its nearest training state solved once per grid target, see
:mod:`bucketfill.models.starts`; the other paths start from training samples, the method's
multi-start). The warm-up decision of each path solves the start table of the timed request's
target (its one-time cost is printed), so the timed decisions do not include it. Torch runs on
``--threads`` threads.

Usage: ``python benchmarks/bench_decision.py [--bundle DIR] [--episodes N] [--threads T]``;
without ``--bundle`` a bundle set is trained at ``bucketfill train``'s defaults from 400
simulated trials once and cached under ``~/.cache/bucketfill/bench`` (tens of minutes on 2
cores the first time).
"""

from __future__ import annotations

import argparse
import json
import math
import os
import statistics
import subprocess
import sys
import tempfile
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
import torch

from bucketfill.models.bundleset import ControllerBundle, find_bundle_sets
from bucketfill.models.control import ControlSettings, TransitionDecision
from bucketfill.models.starts import drop_tables

FULL_STROKE = 0.36
CACHE = Path.home() / ".cache" / "bucketfill" / "bench"

PATHS: dict[str, ControlSettings] = {
    "reference (importance, fd)": ControlSettings(sampler="importance", hessian="fd",
                                                  warm_start="option", starts="training",
                                                  sample_gtol=None),
    "importance, analytic": ControlSettings(sampler="importance", hessian="analytic",
                                            warm_start="option", starts="training"),
    "importance, analytic, predicted": ControlSettings(sampler="importance", hessian="analytic",
                                                       warm_start="predicted",
                                                       starts="training"),
    "quadrature, analytic, predicted": ControlSettings(starts="training"),
    "defaults, numpy loop": ControlSettings(engine="numpy"),
    "defaults, 5 x 5 product rule": ControlSettings(quadrature_rule="product"),
    "defaults, samples at the scoop's gtol": ControlSettings(sample_gtol=None),
    "defaults (quadrature, amortised starts)": ControlSettings(),
}
DEFAULT = "defaults (quadrature, amortised starts)"
IMPORTANCE = "importance, analytic, predicted"
"""The fast path with the method's importance sampling (the default before the quadrature)."""
REFERENCE = "reference (importance, fd)"


@dataclass(frozen=True)
class Request:
    soil_state: list[float]
    target: float
    remaining_stroke: float
    depth: float | None
    dragged: float | None


def default_bundle() -> Path:
    """A bundle set trained at ``bucketfill train``'s defaults (cached)."""
    root = CACHE / "bundles"
    sets = find_bundle_sets(root) if root.is_dir() else {}
    if sets:
        return sorted(next(iter(sets.values())))[-1]
    data = CACHE / "data"
    print(f"bench_decision: collecting 400 trials and training at the defaults into {CACHE} "
          "(once) ...", flush=True)
    exe = [sys.executable, "-m", "bucketfill.cli"]
    subprocess.run([*exe, "sim", "collect", "--trials", "400", "--seed", "0", "--out",
                    str(data), "--no-progress"], check=True)
    subprocess.run([*exe, "train", "--data", str(data), "--out", str(root)], check=True)
    return sorted(next(iter(find_bundle_sets(root).values())))[-1]


def record_requests(bundle: ControllerBundle, episodes: int, seed: int = 0) -> list[Request]:
    """Every decide-transition request of ``episodes`` closed-loop episodes per target."""
    from bucketfill.client.loop import ArmState, DigLoop, make_plans
    from bucketfill.client.store import TrialStore
    from bucketfill.core.rig import RigSpec
    from bucketfill.experiments.controllers import BundleController
    from bucketfill.sim import WorldParams
    from bucketfill.sim.devices import SimDepthCamera, SimRig, SimRobot

    requests: list[Request] = []

    class Recorder(BundleController):
        def decide(self, depth_map: np.ndarray, target: float, remaining_stroke: float, *,
                   arm: ArmState | None = None) -> Any:
            s = self._state(depth_map)[0]
            requests.append(Request([float(v) for v in s], float(target), float(remaining_stroke),
                                    None if arm is None else float(arm.depth),
                                    None if arm is None else float(arm.dragged)))
            return super().decide(depth_map, target, remaining_stroke, arm=arm)

    params = WorldParams.from_rig(bundle.rig)
    rig = RigSpec.from_world_params(params, spec=bundle.rig.spec)
    sim = SimRig(seed=seed, params=params)
    robot, camera = SimRobot(rig=sim), SimDepthCamera(rig=sim)
    with tempfile.TemporaryDirectory() as tmp, TrialStore(Path(tmp) / "log.sqlite") as store, \
            robot, camera:
        loop = DigLoop(robot, camera, store, Recorder(bundle), rig, fallback="stop",
                       prepare_trial=lambda plan: sim.reset(plan.seed), run_seed=seed)
        for i, target in enumerate((0.40, 0.65, 0.95)):
            for plan in make_plans(rig, target, episodes, depth_range=rig.depth_range,
                                   seed=seed + i):
                loop.run_trial(plan)
    return requests


def _decide(bundle: ControllerBundle, settings: ControlSettings, r: Request,
            remaining: float | None = None) -> TransitionDecision:
    bundle.settings = settings
    return bundle.decide_transition(np.asarray(r.soil_state), r.target,
                                    r.remaining_stroke if remaining is None else remaining,
                                    depth=r.depth, dragged=r.dragged)


def agreement(bundle: ControllerBundle, requests: list[Request]) -> dict[str, Any]:
    """Each path against the reference on every recorded request."""
    ref = [_decide(bundle, PATHS[REFERENCE], r) for r in requests]
    out: dict[str, Any] = {}
    for name, settings in PATHS.items():
        if name == REFERENCE:
            continue
        same, margins, z, scoop_rel = 0, [], [], []
        lower = higher = 0  # options whose cost is below / above the reference's by > 3 SE
        for r, d_ref in zip(requests, ref, strict=True):
            d = _decide(bundle, settings, r)
            if d.decision == d_ref.decision:
                same += 1
            elif d_ref.drag_options:
                best = min(d_ref.drag_options, key=lambda o: o.cost)
                se = best.stderr if best.stderr > 0 else math.inf
                margins.append(abs(best.cost - d_ref.scoop_cost) / se)
            scoop_rel.append(abs(d.scoop_cost - d_ref.scoop_cost)
                             / max(abs(d_ref.scoop_cost), 1e-12))
            for o, o_ref in zip(d.drag_options, d_ref.drag_options, strict=True):
                if math.isfinite(o.cost) and math.isfinite(o_ref.cost) and o_ref.stderr > 0:
                    dz = (o.cost - o_ref.cost) / o_ref.stderr
                    z.append(abs(dz))
                    lower += dz < -3
                    higher += dz > 3
        out[name] = {
            "requests": len(requests), "same_decision": same,
            "disagreement_margins_se": sorted(round(m, 2) for m in margins),
            "option_cost_diff_se": {"median": statistics.median(z) if z else None,
                                    "p95": float(np.percentile(z, 95)) if z else None,
                                    "max": max(z) if z else None, "n": len(z),
                                    "lower_by_3se": lower, "higher_by_3se": higher},
            "scoop_cost_rel_diff_max": max(scoop_rel) if scoop_rel else None,
        }
    return out


def timing(bundle: ControllerBundle, r: Request, repeats: int) -> dict[str, dict[str, float]]:
    """Full-stroke decision times per path at the recorded request ``r``, interleaved: wall
    time and the thread's CPU time."""
    times: dict[str, list[float]] = {name: [] for name in PATHS}
    cpu: dict[str, list[float]] = {name: [] for name in PATHS}
    first: dict[str, float] = {}
    # warm-up (the jet's cached inverses, the start tables): each amortised path's first
    # decision solves its own table (a table is per optimiser settings); dropped once, so no
    # path's table is dropped after its warm-up and solved again inside the timed rows
    drop_tables(bundle.fill_model)
    for name, st in PATHS.items():
        t = time.perf_counter()
        _decide(bundle, st, r, FULL_STROKE)
        first[name] = time.perf_counter() - t
    for _ in range(repeats):
        for name, st in PATHS.items():
            t, c = time.perf_counter(), time.thread_time()
            _decide(bundle, st, r, FULL_STROKE)
            cpu[name].append(time.thread_time() - c)
            times[name].append(time.perf_counter() - t)
    ref = statistics.median(times[REFERENCE])
    ref_cpu = statistics.median(cpu[REFERENCE])
    return {name: {"median_ms": 1e3 * statistics.median(ts),
                   "p99_ms": 1e3 * float(np.percentile(ts, 99)),
                   "cpu_median_ms": 1e3 * statistics.median(cpu[name]),
                   "first_ms": 1e3 * first[name],
                   "speedup": ref / statistics.median(ts),
                   "cpu_speedup": ref_cpu / statistics.median(cpu[name])}
            for name, ts in times.items()}


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--bundle", type=Path, help="bundle-set directory (default: trained, cached)")
    ap.add_argument("--episodes", type=int, default=22,
                    help="closed-loop episodes per target that record states")
    ap.add_argument("--repeats", type=int, default=30, help="timed full-stroke decisions per path")
    ap.add_argument("--threads", type=int, default=1)
    ap.add_argument("--json", type=Path, help="write the results here")
    a = ap.parse_args(argv)
    torch.set_num_threads(a.threads)
    load_before = os.getloadavg()
    path = a.bundle or default_bundle()
    bundle = ControllerBundle.load(path)
    print(f"bench_decision: bundle {path} (fill n={len(bundle.fill_model.train_y)}, soil "
          f"n={len(bundle.soil_models[0].train_y)}), torch threads {a.threads}", flush=True)
    requests = record_requests(bundle, a.episodes)
    print(f"  {len(requests)} decide-transition requests recorded in {3 * a.episodes} "
          f"closed-loop episodes", flush=True)
    first_drag = next((r for r in requests if r.dragged == 0.0), requests[0])
    t = timing(bundle, first_drag, a.repeats)
    print(f"  full-stroke decision ({FULL_STROKE} m, "
          f"{len(_decide(bundle, PATHS[REFERENCE], first_drag, FULL_STROKE).drag_options)} "
          f"options, default samples), interleaved, {a.repeats} each:")
    for name, row in t.items():
        print(f"    {name:<32} median {row['median_ms']:7.1f} ms  p99 {row['p99_ms']:7.1f} ms  "
              f"{row['speedup']:5.1f}x;  CPU median {row['cpu_median_ms']:7.1f} ms  "
              f"{row['cpu_speedup']:5.1f}x;  first {row['first_ms']:7.1f} ms")
    agree = agreement(bundle, requests)
    for name, row in agree.items():
        zs = row["option_cost_diff_se"]
        print(f"  {name} vs {REFERENCE}: same decision {row['same_decision']}/{row['requests']}; "
              f"disagreements at reference margins {row['disagreement_margins_se']} SE; "
              f"|option cost − reference| median {zs['median']:.2f} / p95 {zs['p95']:.2f} / "
              f"max {zs['max']:.2f} SE over {zs['n']} options ({zs['lower_by_3se']} lower, "
              f"{zs['higher_by_3se']} higher by > 3 SE); scoop-now cost rel. diff max "
              f"{row['scoop_cost_rel_diff_max']:.1e}")
    for name in (IMPORTANCE, DEFAULT):
        row = t[name]
        print(f"  goal in process >= 8x the reference, {name}: {row['speedup']:.1f}x wall, "
              f"{row['cpu_speedup']:.1f}x CPU ({'met' if row['speedup'] >= 8 else 'NOT met'})")
    load_after = os.getloadavg()
    print(f"  load average (1, 5, 15 min) before {load_before}, after {load_after}")
    if a.json:
        a.json.write_text(json.dumps({"bundle": str(path), "threads": a.threads,
                                      "timing": t, "agreement": agree,
                                      "load_before": load_before, "load_after": load_after},
                                     indent=2))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
