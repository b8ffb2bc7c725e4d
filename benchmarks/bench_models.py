"""Benchmark of the GP models: VHGPR fit and prediction times against a GPyTorch ExactGP.

Measures, in one run on the same data:

- fit time for n = 250, d = 5 and n = 1000, d = 3 (goals on a 2-core machine: ≤ 2 s, ≤ 20 s);
- prediction time (mean and variance) for 10⁴ test points from the n = 250, d = 5 model
  (goal ≤ 50 ms), and from the n = 1000 model for information;

- ``latent()`` forward and forward+backward for m = 2000 test points from the n = 250, d = 5
  model (what the controller calls), for information;

each against a homoscedastic GPyTorch ``ExactGP`` (ARD SE kernel, Gaussian likelihood, exact
marginal likelihood, torch L-BFGS for the same number of iterations as our homoscedastic
initialisation) fitted on the same standardised data. Fits run on one torch thread whatever the
caller's setting (``NumericalSettings.single_thread_below``); prediction and ``latent`` are timed
with 1 and 2 torch threads. Prints times, ratios and the goals; the machine is shared, so the
numbers are noisy.

Then the two ways of fitting VHGPR side by side in the same run
(``NumericalSettings.lambda_solver``: ``"lbfgs"``, λ among L-BFGS-B's variables, the earlier
method; ``"newton"``, λ at its optimum by Newton's method for every value of the
hyperparameters, the default) on: the two soil components of a collected data set (n = 1000,
d = 3, built as ``bucketfill train`` builds them at its defaults: ``--data DIR``, or 400 trials
collected with seed 0 into a temporary directory), mcycle (the first five 80/20 splits of
``bench_mcycle``) and the synthetic heteroscedastic data above (n = 1000, d = 3 and n = 250,
d = 5). Per fit: time, iterations (λ stage + hyperparameter or joint stage), the bound F per
point and the held-out NLPD, the differences after − before and the load average; the goal
is a soil fit in ≤ 30 s. The ``"lbfgs"`` fits at n = 1000 take minutes each: the whole
benchmark runs ~15–30 minutes on the shared 2 cores (``--skip-compare`` leaves the comparison
out, ``--compare-only`` runs it alone).

Run: ``python benchmarks/run.py models`` or ``python benchmarks/bench_models.py [flags]``.
"""

from __future__ import annotations

import argparse
import os
import sys
import tempfile
import time
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import gpytorch
import numpy as np
import torch

from bucketfill.models import VHGPR, HomoscedasticGP, NumericalSettings
from bucketfill.models.metrics import evaluate

GOALS = {"fit_250_5": 2.0, "fit_1000_3": 20.0, "predict_1e4": 0.05, "fit_soil_1000": 30.0}


def _data(n: int, d: int, seed: int) -> tuple[np.ndarray, np.ndarray]:
    rng = np.random.default_rng(seed)
    x = rng.uniform(-2, 2, (n, d))
    noise_sd = 0.05 + 0.3 * np.exp(-((x[:, 0] - 1) ** 2))
    y = np.sin(2 * x[:, 0]) + 0.5 * np.cos(x[:, 1:]).sum(1) + noise_sd * rng.standard_normal(n)
    return x, y


class _ExactGP(gpytorch.models.ExactGP):
    def __init__(self, x: torch.Tensor, y: torch.Tensor,
                 likelihood: gpytorch.likelihoods.GaussianLikelihood) -> None:
        super().__init__(x, y, likelihood)
        self.mean_module = gpytorch.means.ConstantMean()
        self.covar_module = gpytorch.kernels.ScaleKernel(
            gpytorch.kernels.RBFKernel(ard_num_dims=x.shape[1]))

    def forward(self, x: torch.Tensor) -> Any:
        return gpytorch.distributions.MultivariateNormal(self.mean_module(x),
                                                         self.covar_module(x))


def _fit_exact_gp(x: np.ndarray, y: np.ndarray, iterations: int) -> tuple[float, Any]:
    xt = torch.from_numpy((x - x.mean(0)) / x.std(0))
    yt = torch.from_numpy((y - y.mean()) / y.std())
    started = time.perf_counter()
    likelihood = gpytorch.likelihoods.GaussianLikelihood().double()
    model = _ExactGP(xt, yt, likelihood).double()
    model.train()
    likelihood.train()
    mll = gpytorch.mlls.ExactMarginalLogLikelihood(likelihood, model)
    opt = torch.optim.LBFGS(model.parameters(), max_iter=iterations, line_search_fn="strong_wolfe")

    def closure() -> torch.Tensor:
        opt.zero_grad()
        loss = -mll(model(xt), yt)
        loss.backward()
        return loss

    with gpytorch.settings.max_cholesky_size(10_000):
        opt.step(closure)
    return time.perf_counter() - started, (model, likelihood, xt)


def _predict_exact_gp(handle: Any, xs: np.ndarray, x: np.ndarray) -> float:
    model, likelihood, _ = handle
    model.eval()
    likelihood.eval()
    xst = torch.from_numpy((xs - x.mean(0)) / x.std(0))
    with torch.no_grad(), gpytorch.settings.fast_pred_var(False), \
            gpytorch.settings.max_cholesky_size(10_000):
        likelihood(model(xst[:10])).variance  # noqa: B018 -- builds the prediction caches
        started = time.perf_counter()
        likelihood(model(xst)).variance  # noqa: B018
        return time.perf_counter() - started


def _time_predict(model: VHGPR | HomoscedasticGP, xs: np.ndarray, repeats: int = 5) -> float:
    model.predict(xs[:10])
    best = np.inf
    for _ in range(repeats):
        started = time.perf_counter()
        model.predict(xs)
        best = min(best, time.perf_counter() - started)
    return float(best)


def _time_latent(model: VHGPR, d: int, backward: bool, repeats: int = 7) -> float:
    xs = torch.from_numpy(np.random.default_rng(3).uniform(-2, 2, (2000, d)))
    best = np.inf
    for _ in range(repeats):
        x = xs.clone().requires_grad_(backward)
        started = time.perf_counter()
        if backward:
            lat = model.latent(x)
            (lat.a.sum() + lat.c2.sum() + lat.mu.sum() + lat.s2.sum()).backward()
        else:
            with torch.no_grad():
                model.latent(x)
        best = min(best, time.perf_counter() - started)
    return float(best)


def _soil_sets(data_dir: str | None) -> Iterator[tuple[str, np.ndarray, np.ndarray,
                                                     np.ndarray, np.ndarray, int]]:
    """(name, X, y, X_held, y_held, seed) of each soil component, as ``bucketfill train``
    builds them at its defaults (split, encoder, drag pairs, subsampling, model seeds)."""
    from bucketfill.core.trialstore_pg import open_trials
    from bucketfill.models.encoder import PCAEncoder
    from bucketfill.models.training import TrainConfig, _split_trials, _subsample, drag_xy

    with tempfile.TemporaryDirectory() as tmp:
        if data_dir is None:
            from bucketfill.sim.collector import collect

            data_dir = str(Path(tmp) / "trials")
            started = time.perf_counter()
            collect(data_dir, trials=400, seed=0, progress=False)
            print(f"collected 400 trials (seed 0) in {time.perf_counter() - started:.0f} s")
        cfg = TrainConfig()
        rng = np.random.default_rng(cfg.seed)
        train_recs, hold_recs = _split_trials(list(open_trials(data_dir)), cfg.holdout, rng)
        encoder = PCAEncoder(n_components=cfg.n_components).fit(
            np.concatenate([r.maps for r in train_recs], axis=0))
        # the same draws from rng as training (the fill sets are drawn first)
        from bucketfill.models.training import fill_xy

        xf, yf = fill_xy(train_recs, encoder, cfg.fill_inputs)
        xf_h, yf_h = fill_xy(hold_recs, encoder, cfg.fill_inputs)
        xd, yd = drag_xy(train_recs, encoder)
        xd_h, yd_h = drag_xy(hold_recs, encoder)
        _subsample(xf, yf, cfg.fill_points, rng)
        xd_t, yd_t = _subsample(xd, yd, cfg.soil_points, rng)
        _subsample(xf_h, yf_h, cfg.max_eval_points, rng)
        xd_e, yd_e = _subsample(xd_h, yd_h, cfg.max_eval_points, rng)
        for j in range(cfg.n_components):
            yield f"soil pc{j + 1}", xd_t, yd_t[:, j], xd_e, yd_e[:, j], cfg.seed + 1 + j


def _other_sets() -> Iterator[tuple[str, np.ndarray, np.ndarray, np.ndarray, np.ndarray, int]]:
    sys.path.insert(0, str(Path(__file__).resolve().parent))
    from bench_mcycle import N_TRAIN, mcycle

    x, y = mcycle()
    for split in range(5):
        order = np.random.default_rng(split).permutation(len(y))
        train, test = order[:N_TRAIN], order[N_TRAIN:]
        yield f"mcycle split {split}", x[train], y[train], x[test], y[test], 0
    for n, d in ((1000, 3), (250, 5)):
        x, y = _data(n, d, 0)
        xt, yt = _data(2000, d, 1)
        yield f"synthetic {n}x{d}", x, y, xt, yt, 0


def _fit_both(x: np.ndarray, y: np.ndarray, xt: np.ndarray, yt: np.ndarray, seed: int
              ) -> dict[str, dict[str, Any]]:
    out = {}
    for solver in ("lbfgs", "newton"):
        load = os.getloadavg()[0]
        started = time.perf_counter()
        model = VHGPR(seed=seed, settings=NumericalSettings(lambda_solver=solver)).fit(x, y)
        seconds = time.perf_counter() - started
        stages = model.fit_report["stages"]
        out[solver] = {
            "seconds": seconds, "load": 0.5 * (load + os.getloadavg()[0]),
            "iterations": f"{stages['lambda']['iterations']}+{stages['joint']['iterations']}",
            "bound_per_point": model.bound_ / len(y), "nlpd": evaluate(model, xt, yt)["nlpd"],
            "converged": model.fit_report["converged"],
        }
    return out


def compare_solvers(data_dir: str | None = None) -> dict[str, float]:
    """The table of the ``"lbfgs"`` and ``"newton"`` fits; returns the newton/lbfgs figures."""
    print("\nVHGPR fits, lambda_solver 'lbfgs' (before) against 'newton' (after), same run; "
          "iterations = λ stage + joint (lbfgs) / Newton steps of every λ solve + "
          "hyperparameter iterations (newton); F and NLPD per point (nats)")
    head = (f"{'data set':<17} {'n':>5} {'solver':<6} {'fit s':>7} {'load':>5} "
            f"{'iterations':>10} {'F/N':>10} {'NLPD':>9} {'conv':>4}")
    print(head)
    results: dict[str, float] = {}
    worst_f, worst_nlpd = np.inf, -np.inf
    sets = [*_soil_sets(data_dir), *_other_sets()]
    for name, x, y, xt, yt, seed in sets:
        fits = _fit_both(x, y, xt, yt, seed)
        for solver, f in fits.items():
            print(f"{name:<17} {len(y):5d} {solver:<6} {f['seconds']:7.1f} {f['load']:5.1f} "
                  f"{f['iterations']:>10} {f['bound_per_point']:10.5f} {f['nlpd']:9.5f} "
                  f"{'yes' if f['converged'] else 'NO':>4}", flush=True)
        before, after = fits["lbfgs"], fits["newton"]
        d_f = after["bound_per_point"] - before["bound_per_point"]
        d_nlpd = after["nlpd"] - before["nlpd"]
        worst_f, worst_nlpd = min(worst_f, d_f), max(worst_nlpd, d_nlpd)
        goal = ""
        if name.startswith("soil"):
            met = after["seconds"] <= GOALS["fit_soil_1000"]
            goal = f"; goal <= {GOALS['fit_soil_1000']:.0f} s: {'met' if met else 'MISSED'}"
        print(f"{'':<17} after - before: F/N {d_f:+.5f}, NLPD {d_nlpd:+.5f}, time "
              f"{after['seconds'] / before['seconds']:.3f}x{goal}", flush=True)
        key = name.replace(" ", "_")
        results[f"{key}_seconds"] = after["seconds"]
        results[f"{key}_speedup"] = before["seconds"] / after["seconds"]
    ok = worst_f >= -1e-3 and worst_nlpd <= 1e-3
    print(f"worst over the data sets: F/N {worst_f:+.5f}, NLPD {worst_nlpd:+.5f} "
          f"(no worse within 1e-3 nats per point: {'yes' if ok else 'NO'})")
    return results


def main(argv: list[str] | None = None) -> dict[str, float]:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0] if __doc__ else None)
    parser.add_argument("--data", help="a collected trial data set for the soil models "
                        "(default: collect 400 trials, seed 0, into a temporary directory)")
    parser.add_argument("--skip-compare", action="store_true",
                        help="leave out the lbfgs/newton comparison")
    parser.add_argument("--compare-only", action="store_true",
                        help="run the lbfgs/newton comparison alone")
    args = parser.parse_args(sys.argv[1:] if argv is None else argv)
    print(f"torch {torch.__version__}, gpytorch {gpytorch.__version__}, "
          f"{torch.get_num_threads()} torch threads")
    results: dict[str, float] = {}
    if not args.compare_only:
        results.update(_timings())
    if not args.skip_compare:
        results.update(compare_solvers(args.data))
    return results


def _timings() -> dict[str, float]:
    results: dict[str, float] = {}
    xs = None
    for n, d in ((250, 5), (1000, 3)):
        x, y = _data(n, d, 0)
        xt, yt = _data(2000, d, 1)
        started = time.perf_counter()
        vh = VHGPR(seed=0).fit(x, y)
        t_vh = time.perf_counter() - started
        started = time.perf_counter()
        homo = HomoscedasticGP(seed=0).fit(x, y)
        t_homo = time.perf_counter() - started
        t_ref, handle = _fit_exact_gp(x, y, vh.settings.homoscedastic_maxiter)
        key = f"fit_{n}_{d}"
        results[key] = t_vh
        m_vh, m_homo = evaluate(vh, xt, yt), evaluate(homo, xt, yt)
        # F evaluations: with the newton solver every one is inside a λ solve (the
        # hyperparameter stage's evaluations each run one)
        newton = vh.settings.lambda_solver == "newton"
        iters = sum((0 if newton else r.get("joint_stage", {}).get("evaluations", 0))
                    + r.get("lambda_stage", {}).get("evaluations", 0)
                    for r in vh.fit_info_["runs"])
        print(f"fit n={n:5d} d={d}: VHGPR {t_vh:7.2f} s ({iters} bound evaluations, "
              f"load {os.getloadavg()[0]:.1f}) | "
              f"our homoscedastic {t_homo:6.2f} s | GPyTorch ExactGP {t_ref:6.2f} s | "
              f"VHGPR/ExactGP {t_vh / t_ref:6.1f}x | goal <= {GOALS[key]:.0f} s: "
              f"{'met' if t_vh <= GOALS[key] else 'MISSED'}")
        print(f"    test NLPD VHGPR {m_vh['nlpd']:.3f} vs homoscedastic {m_homo['nlpd']:.3f}; "
              f"NMSE {m_vh['nmse']:.4f} vs {m_homo['nmse']:.4f}")
        xs = np.random.default_rng(2).uniform(-2, 2, (10_000, d))
        threads = torch.get_num_threads()
        for nt in (1, 2):
            torch.set_num_threads(nt)
            try:
                t_pred = _time_predict(vh, xs)
                t_pred_ref = _predict_exact_gp(handle, xs, x)
                latent = (_time_latent(vh, d, False), _time_latent(vh, d, True)) \
                    if n == 250 else None
            finally:
                torch.set_num_threads(threads)
            results[f"predict_1e4_n{n}_t{nt}"] = t_pred
            goal = f" | goal <= 50 ms: {'met' if t_pred <= GOALS['predict_1e4'] else 'MISSED'}" \
                if n == 250 else " (for information)"
            print(f"predict 1e4 points, n={n}, {nt} thread(s): VHGPR {t_pred * 1e3:7.1f} ms | "
                  f"GPyTorch ExactGP {t_pred_ref * 1e3:7.1f} ms | ratio "
                  f"{t_pred / t_pred_ref:5.2f}x{goal}")
            if latent is not None:
                results[f"latent_2000_t{nt}"] = latent[1]
                print(f"latent m=2000, n={n}, d={d}, {nt} thread(s): forward "
                      f"{latent[0] * 1e3:6.1f} ms, forward+backward {latent[1] * 1e3:6.1f} ms")
    return results


if __name__ == "__main__":
    main()
