"""SparseVHGPR at scale: mcycle against exact VHGPR, and a synthetic problem up to n = 10⁵.

1. **mcycle** (the ten seeded 80/20 splits of ``bench_mcycle``): SparseVHGPR with 40 inducing
   inputs against exact VHGPR, mean test NLPD (goal: within 0.05 nats of exact's).
2. **Synthetic heteroscedastic problem** in 4 dimensions with known f and noise
   (:func:`true_f`, :func:`true_sd`; x uniform on [−2, 2]⁴, noise sd 0.1–0.6): for each n
   (default 10³, 10⁴, 10⁵) the fit time, the test NLPD on 10⁴ fresh points against the oracle's
   (the true f and noise; goal within 0.05 nats at 10⁵, fit ≤ 10 min on 2 cores), and the
   learned noise sd against the truth over the domain (|sd̂ / sd − 1| on the test points: mean,
   99th percentile and max; goal within 15 %). Exact VHGPR is fitted beside it where it fits
   (n ≤ ``--exact-max``, default 10³).
3. **Prediction time**: ``predict`` of 10⁴ points from each fitted model with 1 and 2 torch
   threads (goal ≤ 20 ms whatever n); exact VHGPR's beside it. For a sparse model three paths
   are timed interleaved in the same run, min and median of ``--reps``: ``predict`` (the fused
   plan of :meth:`SparseVHGPR._build_fast`), the per-function formulas it replaced (each
   kernel on its own, k α and σ0² + kᵀWk from the cached α and W) and GPyTorch's model path
   (``model.gp(x)``, a per-query solve against K_zz), beside the two (10⁴, M) × (M, M + 1)
   products alone (the floor of any evaluation of the two quadratic forms on this machine at
   this load); the ratios and the largest differences of the mean and variance from the
   per-function values are printed. ``--predict-only``
   times fits of ``--steps`` steps only (prediction costs the same whatever the fit reached)
   and skips mcycle.

Writes ``sparse_scaling.json`` and ``sparse_scaling.png`` (fit time and NLPD gap against n)
into ``--out`` (default ``benchmarks/results``) and prints a table. The machine is shared:
timings carry the load average read at the start and the end of each fit.

Run: ``python benchmarks/run.py sparse`` or ``python benchmarks/bench_sparse.py [--sizes
1000,10000] [--no-mcycle] [--inducing 100]``.
"""

from __future__ import annotations

import argparse
import json
import os
import sys
import time
from pathlib import Path
from typing import Any

import numpy as np
import torch

from bucketfill.models import VHGPR, SparseSettings, SparseVHGPR
from bucketfill.models.likelihood import se_kernel_matrix
from bucketfill.models.metrics import evaluate

HERE = Path(__file__).resolve().parent
D = 4
GOALS = {"mcycle_nlpd_gap": 0.05, "nlpd_gap_1e5": 0.05, "fit_seconds_1e5": 600.0,
         "noise_sd_rel_err": 0.15, "predict_1e4_seconds": 0.020}


def true_f(x: np.ndarray) -> np.ndarray:
    """The synthetic signal f(x), x (n, 4)."""
    return np.sin(1.5 * x[:, 0]) + 0.5 * np.cos(x[:, 1]) + 0.25 * x[:, 2] * x[:, 3]


def true_sd(x: np.ndarray) -> np.ndarray:
    """The synthetic noise standard deviation (0.1 to 0.6), x (n, 4)."""
    return 0.25 * np.exp(0.6 * np.sin(x[:, 0] + 0.5) + 0.15 * x[:, 1])


def synthetic(n: int, seed: int) -> tuple[np.ndarray, np.ndarray]:
    rng = np.random.default_rng(seed)
    x = rng.uniform(-2.0, 2.0, (n, D))
    return x, true_f(x) + true_sd(x) * rng.standard_normal(n)


def _load() -> float:
    return os.getloadavg()[0]


def _predict_seconds(model: Any, x: np.ndarray, threads: int, reps: int = 5) -> float:
    before = torch.get_num_threads()
    torch.set_num_threads(threads)
    try:
        model.predict(x[:100])
        times = []
        for _ in range(reps):
            t = time.perf_counter()
            model.predict(x)
            times.append(time.perf_counter() - t)
    finally:
        torch.set_num_threads(before)
    return float(np.median(times))


def per_function_predict(model: SparseVHGPR, x: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """``predict`` as it was before the fused plan: each latent function's kernel on its own,
    then k α and σ0² + kᵀ W k from the cached α and W (the reference of the timing)."""
    xt = torch.from_numpy(x)
    with torch.no_grad():
        xn = (xt - model._x_mean_t) / model._x_std_t
        out = []
        for c in model._cache:
            k = se_kernel_matrix(xn, c["z"], c["ls"], c["os"])
            out += [k @ c["alpha"], (c["prior_var"] + ((k @ c["w"]) * k).sum(1)).clamp_min(0.0)]
        s = model._y_std
        mean = out[0] * s + model._y_mean
        var = out[1] * s**2 + torch.exp(out[2] + model._mu0 + model._log_y_var + 0.5 * out[3])
    return mean.numpy(), var.numpy()


def gpytorch_predict(model: SparseVHGPR, x: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """``predict`` through GPyTorch's model: q(f, g) = ``model.gp(x)`` (its variational strategy
    solves against K_zz per call), then the same raw-unit mean and variance."""
    xt = torch.from_numpy(x)
    with torch.no_grad():
        q = model.gp((xt - model._x_mean_t) / model._x_std_t)
        mean, var = q.mean, q.variance
        s = model._y_std
        noise = torch.exp(mean[:, 1] + model._log_y_var + 0.5 * var[:, 1])
        return (mean[:, 0] * s + model._y_mean).numpy(), (var[:, 0] * s**2 + noise).numpy()


def predict_timing(model: SparseVHGPR, x: np.ndarray, threads: int, reps: int
                   ) -> dict[str, Any]:
    """The three prediction paths of a sparse model at ``threads`` torch threads, interleaved
    (each repetition runs all three), min and median seconds, and the fused path's largest
    differences from the per-function one (mean: y units; variance: relative)."""
    wa = model._fast.wa
    k_rand = torch.rand(x.shape[0], wa.shape[1], dtype=torch.float64)

    def floor(_v: np.ndarray) -> None:
        """The two (r, M) × (M, M + 1) products alone: what any exact-arithmetic-equivalent
        evaluation of the two quadratic forms costs (the BLAS floor of this machine now)."""
        for i in range(wa.shape[0]):
            k_rand @ wa[i]

    paths = {"fused": model.predict, "per_function": lambda v: per_function_predict(model, v),
             "gpytorch": lambda v: gpytorch_predict(model, v), "products_only": floor}
    before = torch.get_num_threads()
    torch.set_num_threads(threads)
    times: dict[str, list[float]] = {k: [] for k in paths}
    cpu: dict[str, list[float]] = {k: [] for k in paths}
    try:
        for fn in paths.values():
            fn(x[:100])
        for _ in range(reps):
            for name, fn in paths.items():
                c, t = time.process_time(), time.perf_counter()
                fn(x)
                times[name].append(time.perf_counter() - t)
                cpu[name].append(time.process_time() - c)
        fused, ref, gpt = (paths[k](x) for k in ("fused", "per_function", "gpytorch"))
    finally:
        torch.set_num_threads(before)
    out: dict[str, Any] = {"threads": threads, "reps": reps, "load": _load()}
    for name, ts in times.items():
        out[f"{name}_min_s"] = float(min(ts))
        out[f"{name}_median_s"] = float(np.median(ts))
        # the CPU seconds of all the process's threads: what the call cost where it ran,
        # whatever else had the cores meanwhile (at one thread, a quiet core's wall time)
        out[f"{name}_cpu_min_s"] = float(min(cpu[name]))
    out["speedup_vs_per_function"] = out["per_function_min_s"] / out["fused_min_s"]
    out["speedup_vs_gpytorch"] = out["gpytorch_min_s"] / out["fused_min_s"]
    out["fused_over_products"] = out["fused_min_s"] / out["products_only_min_s"]
    out["mean_max_abs_diff"] = float(np.abs(fused[0] - ref[0]).max())
    out["var_max_rel_diff"] = float((np.abs(fused[1] - ref[1]) / ref[1]).max())
    out["gpytorch_var_max_rel_diff"] = float((np.abs(gpt[1] - ref[1]) / ref[1]).max())
    return out


def run_mcycle(inducing: int = 40, training: SparseSettings | None = None) -> dict[str, Any]:
    sys.path.insert(0, str(HERE))
    from bench_mcycle import N_SPLITS, N_TRAIN, mcycle

    x, y = mcycle()
    print(f"mcycle: {len(y)} points, {N_SPLITS} splits {N_TRAIN}/{len(y) - N_TRAIN}, "
          f"SparseVHGPR with {inducing} inducing inputs against exact VHGPR")
    print(f"{'split':>5} | {'sparse NLPD':>11} {'NMSE':>6} {'s':>6} | {'exact NLPD':>10} "
          f"{'NMSE':>6} {'s':>5}")
    rows = []
    for split in range(N_SPLITS):
        order = np.random.default_rng(split).permutation(len(y))
        tr, te = order[:N_TRAIN], order[N_TRAIN:]
        t = time.perf_counter()
        sp = SparseVHGPR(num_inducing=inducing, training=training).fit(x[tr], y[tr])
        t_sp = time.perf_counter() - t
        t = time.perf_counter()
        ex = VHGPR().fit(x[tr], y[tr])
        t_ex = time.perf_counter() - t
        a, b = evaluate(sp, x[te], y[te]), evaluate(ex, x[te], y[te])
        rows.append((a["nlpd"], a["nmse"], b["nlpd"], b["nmse"], t_sp, t_ex))
        print(f"{split:5d} | {a['nlpd']:11.3f} {a['nmse']:6.3f} {t_sp:6.1f} | {b['nlpd']:10.3f} "
              f"{b['nmse']:6.3f} {t_ex:5.1f}", flush=True)
    m = np.array(rows).mean(axis=0)
    gap = float(m[0] - m[2])
    print(f" mean | {m[0]:11.3f} {m[1]:6.3f} {m[4]:6.1f} | {m[2]:10.3f} {m[3]:6.3f} {m[5]:5.1f}")
    met = "met" if abs(gap) <= GOALS["mcycle_nlpd_gap"] else "NOT met"
    print(f"sparse − exact mean NLPD: {gap:+.4f} nats (goal |gap| ≤ "
          f"{GOALS['mcycle_nlpd_gap']}): {met}")
    return {"sparse_nlpd": float(m[0]), "sparse_nmse": float(m[1]), "exact_nlpd": float(m[2]),
            "exact_nmse": float(m[3]), "nlpd_gap": gap, "sparse_fit_seconds": float(m[4]),
            "exact_fit_seconds": float(m[5]), "inducing": inducing,
            "per_split": [list(map(float, r)) for r in rows]}


def _score(model: Any, xt: np.ndarray, yt: np.ndarray, oracle: float) -> dict[str, float]:
    lpd = model.log_predictive_density(xt, yt)
    with torch.no_grad():
        lat = model.latent(torch.from_numpy(xt))
    rel = np.abs(np.sqrt(lat.noise_variance.numpy()) / true_sd(xt) - 1.0)
    return {"nlpd": float(-lpd.mean()), "nlpd_gap": float(-lpd.mean() - oracle),
            "f_rmse": float(np.sqrt(np.mean((lat.a.numpy() - true_f(xt)) ** 2))),
            "sd_rel_err_mean": float(rel.mean()),
            "sd_rel_err_p99": float(np.percentile(rel, 99)), "sd_rel_err_max": float(rel.max())}


def run_synthetic(sizes: list[int], inducing: int, exact_max: int,
                  training: SparseSettings | None = None, reps: int = 5) -> dict[str, Any]:
    xt, yt = synthetic(10_000, seed=12345)
    sd = true_sd(xt)
    oracle = float(np.mean(0.5 * np.log(2 * np.pi * sd**2) + 0.5 * ((yt - true_f(xt)) / sd) ** 2))
    print(f"synthetic: d = {D}, test n = {len(yt)}, oracle NLPD {oracle:.4f}; SparseVHGPR with "
          f"{inducing} inducing inputs; exact VHGPR for n ≤ {exact_max}")
    results: list[dict[str, Any]] = []
    for n in sizes:
        x, y = synthetic(n, seed=n)
        runs = [("sparse", lambda x=x, y=y: SparseVHGPR(num_inducing=inducing,
                                                         training=training).fit(x, y))]
        if n <= exact_max:
            runs.append(("exact", lambda x=x, y=y: VHGPR().fit(x, y)))
        for kind, fit in runs:
            load0 = _load()
            t = time.perf_counter()
            model = fit()
            seconds = time.perf_counter() - t
            row: dict[str, Any] = {"model": kind, "n": n, "fit_seconds": seconds,
                                   "load_start": load0, "load_end": _load(),
                                   **_score(model, xt, yt, oracle)}
            if kind == "sparse":
                for th in (1, 2):
                    pt = predict_timing(model, xt, th, reps)
                    row[f"predict_timing_{th}"] = pt
                    row[f"predict_1e4_s_{th}thread" + ("s" if th > 1 else "")] = pt["fused_min_s"]
            else:
                row["predict_1e4_s_1thread"] = _predict_seconds(model, xt, 1)
                row["predict_1e4_s_2threads"] = _predict_seconds(model, xt, 2)
            if kind == "sparse":
                info = model.fit_info_
                row.update(init_seconds=info["init_seconds"], train_seconds=info["train_seconds"],
                           status=info["adam"]["status"], elbo=info["elbo_per_point"])
            results.append(row)
            print(f"{kind:>6} n={n:>6}: fit {seconds:7.1f} s (load {load0:.1f}→"
                  f"{row['load_end']:.1f})  NLPD {row['nlpd']:.4f} (oracle + "
                  f"{row['nlpd_gap']:.4f})  f RMSE {row['f_rmse']:.4f}  |sd/sd_true − 1| mean "
                  f"{row['sd_rel_err_mean']:.3f}"
                  f" p99 {row['sd_rel_err_p99']:.3f} max {row['sd_rel_err_max']:.3f}"
                  f"  predict 10⁴: {1e3 * row['predict_1e4_s_1thread']:.1f} ms (1 thread), "
                  f"{1e3 * row['predict_1e4_s_2threads']:.1f} ms (2)", flush=True)
            for th in (1, 2):
                timing = row.get(f"predict_timing_{th}")
                if timing is not None:
                    pt = timing
                    print(f"        10⁴ predictions, {th} thread(s), min/median of {pt['reps']} "
                          f"(load {pt['load']:.1f}): fused {1e3 * pt['fused_min_s']:.1f}/"
                          f"{1e3 * pt['fused_median_s']:.1f} ms, per-function "
                          f"{1e3 * pt['per_function_min_s']:.1f}/"
                          f"{1e3 * pt['per_function_median_s']:.1f} ms "
                          f"({pt['speedup_vs_per_function']:.2f}x), GPyTorch "
                          f"{1e3 * pt['gpytorch_min_s']:.1f}/{1e3 * pt['gpytorch_median_s']:.1f}"
                          f" ms ({pt['speedup_vs_gpytorch']:.2f}x), the two M × M products "
                          f"alone {1e3 * pt['products_only_min_s']:.1f} ms (fused "
                          f"{pt['fused_over_products']:.2f}x that); fused − per-function: mean "
                          f"{pt['mean_max_abs_diff']:.1e}, variance {pt['var_max_rel_diff']:.1e}"
                          f" relative (GPyTorch's {pt['gpytorch_var_max_rel_diff']:.1e}); CPU "
                          f"time (min): fused {1e3 * pt['fused_cpu_min_s']:.1f} ms, "
                          f"per-function {1e3 * pt['per_function_cpu_min_s']:.1f} ms, products "
                          f"{1e3 * pt['products_only_cpu_min_s']:.1f} ms", flush=True)
    return {"oracle_nlpd": oracle, "d": D, "inducing": inducing, "rows": results}


def plot(synth: dict[str, Any], path: Path) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, (ax1, ax2) = plt.subplots(1, 2, figsize=(10, 4))
    for kind, style in (("sparse", "o-"), ("exact", "s--")):
        rows = [r for r in synth["rows"] if r["model"] == kind]
        if not rows:
            continue
        n = [r["n"] for r in rows]
        label = f"SparseVHGPR (M = {synth['inducing']})" if kind == "sparse" else "exact VHGPR"
        ax1.plot(n, [r["fit_seconds"] for r in rows], style, label=label)
        ax2.plot(n, [r["nlpd_gap"] for r in rows], style, label=label)
    ax1.axhline(GOALS["fit_seconds_1e5"], color="grey", lw=0.8, ls=":", label="10 min")
    ax2.axhline(GOALS["nlpd_gap_1e5"], color="grey", lw=0.8, ls=":", label="goal 0.05")
    for ax, title in ((ax1, "fit time (s), shared 2 cores"),
                      (ax2, "test NLPD − oracle NLPD (nats)")):
        ax.set_xscale("log")
        ax.set_xlabel("training points n")
        ax.set_title(title)
        ax.grid(alpha=0.3)
        ax.legend()
    ax1.set_yscale("log")
    fig.suptitle(f"synthetic heteroscedastic problem, d = {synth['d']}")
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)


def main(argv: list[str] | None = None) -> dict[str, Any]:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--sizes", default="1000,10000,100000",
                    help="training-set sizes of the synthetic problem, comma-separated")
    ap.add_argument("--inducing", type=int, default=100,
                    help="inducing inputs of the synthetic fits")
    ap.add_argument("--exact-max", type=int, default=1000,
                    help="fit exact VHGPR beside the sparse one up to this n")
    ap.add_argument("--steps", type=int, default=SparseSettings.max_steps)
    ap.add_argument("--no-mcycle", action="store_true")
    ap.add_argument("--reps", type=int, default=15,
                    help="repetitions of each timed sparse prediction path (min and median)")
    ap.add_argument("--predict-only", action="store_true",
                    help="the prediction timings only: no mcycle, fits of --steps steps")
    ap.add_argument("--out", type=Path, default=HERE / "results")
    args = ap.parse_args(sys.argv[1:] if argv is None else argv)
    training = SparseSettings(max_steps=args.steps)
    print(f"torch threads {torch.get_num_threads()}, load average {_load():.1f}")
    out: dict[str, Any] = {"goals": GOALS, "steps": args.steps}
    if args.predict_only:
        training = SparseSettings(max_steps=args.steps, init_points=200)
        out["predict_only"] = True
    if not args.no_mcycle and not args.predict_only:
        out["mcycle"] = run_mcycle(training=training)
    sizes = [int(s) for s in args.sizes.split(",") if s.strip()]
    if sizes:
        synth = run_synthetic(sizes, args.inducing, args.exact_max, training, args.reps)
        out["synthetic"] = synth
        args.out.mkdir(parents=True, exist_ok=True)
        if not args.predict_only:  # fits of a few steps say nothing about fit time or NLPD
            plot(synth, args.out / "sparse_scaling.png")
            largest = max(r["n"] for r in synth["rows"])
            for r in synth["rows"]:
                if r["model"] == "sparse" and r["n"] == largest:
                    print(f"at n = {largest}: NLPD gap {r['nlpd_gap']:.4f} (goal ≤ "
                          f"{GOALS['nlpd_gap_1e5']}), fit {r['fit_seconds']:.0f} s (goal ≤ "
                          f"{GOALS['fit_seconds_1e5']:.0f}), noise sd max rel err "
                          f"{r['sd_rel_err_max']:.3f} (goal ≤ {GOALS['noise_sd_rel_err']})")
        sparse_rows = [r for r in synth["rows"] if r["model"] == "sparse"]
        for th, key in ((1, "predict_1e4_s_1thread"), (2, "predict_1e4_s_2threads")):
            worst = max(r[key] for r in sparse_rows)
            worst_cpu = max(r[f"predict_timing_{th}"]["fused_cpu_min_s"] for r in sparse_rows)
            print(f"slowest 10⁴ predictions of a sparse model ({th} thread(s), min of "
                  f"{args.reps}): {1e3 * worst:.1f} ms wall (goal ≤ "
                  f"{1e3 * GOALS['predict_1e4_seconds']:.0f} ms): "
                  f"{'met' if worst <= GOALS['predict_1e4_seconds'] else 'NOT met'}; "
                  f"{1e3 * worst_cpu:.1f} ms CPU")
        name = "sparse_predict.json" if args.predict_only else "sparse_scaling.json"
        (args.out / name).write_text(json.dumps(out, indent=2))
        print(f"wrote {args.out / name}" + ("" if args.predict_only else
                                            f" and {args.out / 'sparse_scaling.png'}"))
    return out


if __name__ == "__main__":
    main()
