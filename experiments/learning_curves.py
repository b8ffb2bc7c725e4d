"""Learning curves (seed Fig 4-3, 4-4): held-out NMSE and NLPD against training-set size.

The trials are split by trial into a training pool and a held-out share; the PCA encoder is fit
once on the pool's depth maps. For every size n (nested random subsets of the pool: the points
of a smaller size are among those of a larger one), the fill model (x = [s, u] → y) and each
soil model (ξ = [s′, v] → s_j) are fit as VHGPR and as HomoscedasticGP on the same points and
scored on the held-out points: NMSE (against the training mean) and NLPD (nats, in the units of
the output: fill fraction, encoder coordinates). Outputs: ``learning_curves.json``
({model: {kind: {"n", "nmse", "nlpd", "fit_s"}}} lists, averaged over repeats; plus every fit),
``learning_curves_fill.png``, ``learning_curves_soil.png`` and ``report.md``.
"""

from __future__ import annotations

import math
import time
from collections.abc import Callable
from dataclasses import asdict
from pathlib import Path
from typing import Any

import numpy as np

from bucketfill.core.errors import InputError, ModelFitError
from bucketfill.core.trials import TrialDataset, TrialRecord
from bucketfill.experiments.data import ensure_data
from bucketfill.experiments.report import Report, fmt, new_figure, text_table
from bucketfill.experiments.settings import LearningCurveSettings
from bucketfill.models.encoder import PCAEncoder
from bucketfill.models.gp import VHGPR, HomoscedasticGP
from bucketfill.models.metrics import nlpd, nmse
from bucketfill.models.training import TrainConfig, drag_xy, fill_xy

Echo = Callable[[str], None]
KINDS: dict[str, type[VHGPR] | type[HomoscedasticGP]] = {
    "vhgpr": VHGPR, "homoscedastic": HomoscedasticGP}


def _quiet(_msg: str) -> None:
    return None


def scoop_xy(recs: list[TrialRecord], enc: PCAEncoder) -> tuple[np.ndarray, np.ndarray]:
    """Fill-model data as ``bucketfill train`` builds it at its default fill inputs
    (:func:`bucketfill.models.training.fill_xy`)."""
    return fill_xy(recs, enc, TrainConfig.fill_inputs)


def split_trials(records: list[TrialRecord], seed: int, holdout: float
                 ) -> tuple[np.random.Generator, list[TrialRecord], list[TrialRecord]]:
    """The learning curves' split by trial: (the seeded generator, drawn on for the subsets
    after the split; the training pool; the held-out share ``holdout``, at least one)."""
    rng = np.random.default_rng(np.random.SeedSequence([seed, 0x1C]))
    perm = rng.permutation(len(records))
    n_hold = max(1, round(holdout * len(records)))
    return rng, [records[i] for i in perm[n_hold:]], [records[i] for i in perm[:n_hold]]


def _fit_score(kind: str, seed: int, X: np.ndarray, y: np.ndarray, Xe: np.ndarray,
               ye: np.ndarray) -> dict[str, Any]:
    t = time.perf_counter()
    try:
        model = KINDS[kind](seed=seed).fit(X, y)
        mean, _ = model.predict(Xe)
        out: dict[str, Any] = {
            "nmse": nmse(ye, mean, float(np.mean(y))),
            "nlpd": nlpd(model.log_predictive_density(Xe, ye)),
            "error": None}
    except ModelFitError as exc:
        out = {"nmse": math.nan, "nlpd": math.nan, "error": exc.message}
    out["fit_s"] = time.perf_counter() - t
    return out


def run_learning_curves(out: str | Path, settings: LearningCurveSettings, *,
                        data: str | Path | None = None, progress: bool = True,
                        echo: Echo = _quiet) -> dict[str, Any]:
    """Run the learning curves into the report folder ``out``; returns the JSON written."""
    s = settings
    out = Path(out)
    t_all = time.perf_counter()
    data_path = ensure_data(out, data, s.data, progress=progress, echo=echo)
    records = list(TrialDataset(data_path))
    rng, pool, hold = split_trials(records, s.seed, s.holdout)
    enc = PCAEncoder(n_components=s.components).fit(np.concatenate([r.maps for r in pool]))
    Xf, yf = scoop_xy(pool, enc)
    Xfe, yfe = scoop_xy(hold, enc)
    Xd, Yd = drag_xy(pool, enc)
    Xde, Yde = drag_xy(hold, enc)
    if Xde.shape[0] < 2 or Xd.shape[0] < min(s.soil_sizes):
        raise InputError(f"{data_path}: too few drag pairs ({Xd.shape[0]} in the pool, "
                         f"{Xde.shape[0]} held out) for soil sizes {s.soil_sizes}",
                         field="soil_sizes")
    if Xf.shape[0] < min(s.fill_sizes) or Xfe.shape[0] < 2:
        raise InputError(f"{data_path}: {Xf.shape[0]} pool trials, {Xfe.shape[0]} held out: too "
                         f"few for fill sizes {s.fill_sizes}", field="fill_sizes")

    def cap_eval(X: np.ndarray, Y: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        if X.shape[0] <= s.max_eval_points:
            return X, Y
        idx = np.sort(rng.choice(X.shape[0], s.max_eval_points, replace=False))
        return X[idx], Y[idx]

    Xfe, yfe = cap_eval(Xfe, yfe)
    Xde, Yde = cap_eval(Xde, Yde)
    fill_sizes = [n for n in s.fill_sizes if n <= Xf.shape[0]]
    soil_sizes = [n for n in s.soil_sizes if n <= Xd.shape[0]]
    skipped = {"fill": [n for n in s.fill_sizes if n not in fill_sizes],
               "soil": [n for n in s.soil_sizes if n not in soil_sizes]}
    soil_names = [f"pc{j + 1}" for j in range(enc.k)]
    jobs: list[tuple[str, int, int, str]] = []
    for r in range(s.repeats):
        jobs += [("fill", n, r, k) for n in fill_sizes for k in KINDS]
        jobs += [(name, n, r, k) for n in soil_sizes for name in soil_names for k in KINDS]
    perms = {r: (rng.permutation(Xf.shape[0]), rng.permutation(Xd.shape[0]))
             for r in range(s.repeats)}
    bar = None
    if progress:
        from tqdm import tqdm

        bar = tqdm(total=len(jobs), unit="fit", desc="learning curves")
    fits: list[dict[str, Any]] = []
    try:
        for model, n, r, kind in jobs:
            pf, pd = perms[r]
            if model == "fill":
                idx = pf[:n]
                res = _fit_score(kind, s.seed + r, Xf[idx], yf[idx], Xfe, yfe)
            else:
                j = soil_names.index(model)
                idx = pd[:n]
                res = _fit_score(kind, s.seed + r + 1 + j, Xd[idx], Yd[idx, j], Xde, Yde[:, j])
            fits.append({"model": model, "kind": kind, "n": n, "repeat": r, **res})
            if bar is not None:
                bar.update(1)
                bar.set_postfix(model=model, kind=kind, n=n)
    finally:
        if bar is not None:
            bar.close()
    curves: dict[str, dict[str, dict[str, list[float]]]] = {}
    for model in ["fill", *soil_names]:
        sizes = fill_sizes if model == "fill" else soil_sizes
        curves[model] = {}
        for kind in KINDS:
            cur: dict[str, list[float]] = {"n": [], "nmse": [], "nlpd": [], "fit_s": []}
            for n in sizes:
                rows = [f for f in fits if f["model"] == model and f["kind"] == kind
                        and f["n"] == n]
                cur["n"].append(n)
                for key in ("nmse", "nlpd", "fit_s"):
                    vals = [f[key] for f in rows if math.isfinite(f[key])]
                    cur[key].append(float(np.mean(vals)) if vals else math.nan)
            curves[model][kind] = cur
    result = {"settings": asdict(s), "data": str(data_path), "n_pool_trials": len(pool),
              "n_holdout_trials": len(hold), "n_eval": {"fill": int(Xfe.shape[0]),
                                                        "soil": int(Xde.shape[0])},
              "pool_points": {"fill": int(Xf.shape[0]), "soil": int(Xd.shape[0])},
              "skipped_sizes": skipped,
              "encoder_explained_variance": [float(v) for v in enc.explained_variance_ratio_],
              "curves": curves, "fits": fits, "run_s": time.perf_counter() - t_all}
    _write(out, s, result, soil_names)
    echo(f"[learning-curves] {len(fits)} fits in {result['run_s']:.0f} s")
    return result


def curves_table(result: dict[str, Any]) -> str:
    """NMSE and NLPD per model and size, VHGPR beside the homoscedastic GP (plain text)."""
    rows = []
    for model, per in result["curves"].items():
        v, h = per["vhgpr"], per["homoscedastic"]
        for i, n in enumerate(v["n"]):
            rows.append([model, n, fmt(v["nmse"][i], 3), fmt(h["nmse"][i], 3),
                         fmt(v["nlpd"][i], 3), fmt(h["nlpd"][i], 3), fmt(v["fit_s"][i]),
                         fmt(h["fit_s"][i])])
    return text_table(["model", "n", "NMSE vhgpr", "NMSE homo", "NLPD vhgpr", "NLPD homo",
                       "fit s vhgpr", "fit s homo"], rows)


def _write(out: Path, s: LearningCurveSettings, result: dict[str, Any],
           soil_names: list[str]) -> None:
    report = Report(out, "Learning curves of the fill and soil-state models")
    report.section("Set-up", f"""
{result['n_pool_trials']} training-pool trials and {result['n_holdout_trials']} held-out trials
(split by trial, seed {s.seed}); encoder: {s.components} PCA components explaining
{100 * sum(result['encoder_explained_variance']):.1f} % of the depth-map variance. Held-out
points: {result['n_eval']['fill']} (fill), {result['n_eval']['soil']} (soil). Nested random
subsets per size, {s.repeats} repeat(s) averaged. NMSE against the training mean
(1 = no better than the mean); NLPD in nats in the output's units (fill fraction; encoder
coordinates).""")
    report.section("Results")
    report.text("```\n" + curves_table(result) + "\n```")
    if result["skipped_sizes"]["fill"] or result["skipped_sizes"]["soil"]:
        report.text(f"Sizes larger than the pool were skipped: {result['skipped_sizes']}.")
    errors = [f for f in result["fits"] if f["error"]]
    if errors:
        report.text("Failed fits: " + "; ".join(f"{f['model']} {f['kind']} n={f['n']}: "
                                                 f"{f['error']}" for f in errors))
    colours = {"vhgpr": "tab:blue", "homoscedastic": "tab:orange"}
    for name, models, caption in (
            ("learning_curves_fill.png", ["fill"],
             "Fill model: held-out NMSE and NLPD against training-set size (cf. seed Fig 4-3)."),
            ("learning_curves_soil.png", soil_names,
             "Soil-state models: held-out NMSE and NLPD per component against training-set "
             "size (cf. seed Fig 4-4).")):
        fig, axes = new_figure(ncols=2, nrows=len(models), size=(4.2, 3.0))
        for i, model in enumerate(models):
            for j, metric in enumerate(("nmse", "nlpd")):
                ax = axes[i][j]
                for kind, cur in result["curves"][model].items():
                    ax.plot(cur["n"], cur[metric], "o-", color=colours[kind], label=kind)
                ax.set_xlabel("training points")
                ax.set_ylabel(metric.upper())
                ax.set_title(f"{model}: {metric.upper()}", fontsize=9)
                ax.legend(fontsize=7)
        fig.tight_layout()
        report.figure(name, fig, caption)
    report.json("learning_curves.json", result)
    report.write()
