"""Two controllers of ``bucketfill experiment closed-loop`` reports pooled over runs (seeds).

Each report folder's ``closed_loop_details.json`` holds every episode; the episodes of the two
controllers are paired by (run, episode) — the same world and penetration depth — and per
target the script prints, for each controller, n, mean fill, RMSE against the target, the
prediction bias (mean predicted − realised) and its sd, the share of fills inside the central
90 % predictive interval (normal, ±1.645 sd), the mean and median seconds per decision; then
the RMSE difference B − A with a paired bootstrap 95 % interval (episodes resampled jointly)
and the bootstrap share of resamples where B's RMSE is not above A's. Fill in percent points.

Run: ``python benchmarks/pool_closed_loop.py RUN1 RUN2 ... [--a vhgpr] [--b sparse-vhgpr]
[--b-runs OTHER1 OTHER2 ...]``; with ``--b-runs`` B's episodes come from those folders instead
(runs of B alone on the same seeds, in the same order: e.g. another bundle set of B's kind).
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path
from typing import Any

import numpy as np

Z90 = 1.6448536269514722


def load_episodes(runs: list[Path]) -> list[dict[str, Any]]:
    eps = []
    for r, path in enumerate(runs):
        details = json.loads((path / "closed_loop_details.json").read_text())
        for e in details["episodes"]:
            eps.append({**e, "run": r})
    return eps


def pooled(eps: list[dict[str, Any]], a: str, b: str, resamples: int = 4000,
           seed: int = 0) -> dict[str, Any]:
    rng = np.random.default_rng(seed)
    out: dict[str, Any] = {}
    for t in sorted({e["target"] for e in eps}):
        by = {c: {(e["run"], e["episode"]): e for e in eps if e["controller"] == c
                  and e["target"] == t and e["fill"] is not None} for c in (a, b)}
        keys = sorted(set(by[a]) & set(by[b]))
        if not keys:
            continue
        row: dict[str, Any] = {"n": len(keys)}
        fills = {}
        for c in (a, b):
            f = np.array([by[c][k]["fill"] for k in keys]) * 100
            pf = np.array([by[c][k]["predicted_fill"] for k in keys]) * 100
            sd = np.array([by[c][k]["predicted_sd"] for k in keys]) * 100
            lat = [x for k in keys for x in by[c][k]["decision_s"]]
            fills[c] = f
            row[c] = {"mean": float(f.mean()), "rmse": float(np.sqrt(np.mean((f - 100 * t) ** 2))),
                      "pred_bias": float(np.mean(pf - f)),
                      "pred_err_sd": float(np.std(pf - f, ddof=1)),
                      "coverage_90": float(np.mean(np.abs(f - pf) <= Z90 * sd)),
                      "decision_mean_s": float(np.mean(lat)) if lat else float("nan"),
                      "decision_median_s": float(np.median(lat)) if lat else float("nan")}
        fa, fb = fills[a], fills[b]
        diffs = np.empty(resamples)
        for i in range(resamples):
            idx = rng.integers(0, len(keys), len(keys))
            diffs[i] = (np.sqrt(np.mean((fb[idx] - 100 * t) ** 2))
                        - np.sqrt(np.mean((fa[idx] - 100 * t) ** 2)))
        row["rmse_diff"] = row[b]["rmse"] - row[a]["rmse"]
        row["rmse_diff_ci"] = [float(np.percentile(diffs, 2.5)),
                               float(np.percentile(diffs, 97.5))]
        row["p_b_not_worse"] = float(np.mean(diffs <= 0))
        out[str(round(100 * t))] = row
    return out


def main(argv: list[str] | None = None) -> dict[str, Any]:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("runs", nargs="+", type=Path, help="closed-loop report folders")
    ap.add_argument("--a", default="vhgpr", help="the reference controller")
    ap.add_argument("--b", default="sparse-vhgpr", help="the controller compared with it")
    ap.add_argument("--b-runs", nargs="+", type=Path, default=None,
                    help="take B's episodes from these report folders (same seeds, same order)")
    args = ap.parse_args(sys.argv[1:] if argv is None else argv)
    eps = load_episodes(args.runs)
    if args.b_runs is not None:
        if len(args.b_runs) != len(args.runs):
            ap.error("--b-runs needs one folder per run")
        eps = [e for e in eps if e["controller"] != args.b]
        eps += [e for e in load_episodes(args.b_runs) if e["controller"] == args.b]
    res = pooled(eps, args.a, args.b)
    for target, row in res.items():
        for c in (args.a, args.b):
            r = row[c]
            print(f"{target:>3} % {c:>13}  n {row['n']:3d}  mean {r['mean']:5.1f}  RMSE "
                  f"{r['rmse']:4.2f}  bias {r['pred_bias']:+5.2f}  err sd {r['pred_err_sd']:4.2f}"
                  f"  cov90 {r['coverage_90']:.2f}  s/decision mean {r['decision_mean_s']:.3f} "
                  f"median {r['decision_median_s']:.3f}")
        lo, hi = row["rmse_diff_ci"]
        print(f"      {args.b} − {args.a} RMSE {row['rmse_diff']:+.2f} [{lo:+.2f}, {hi:+.2f}], "
              f"P(not worse) {row['p_b_not_worse']:.2f}")
    return res


if __name__ == "__main__":
    main()
