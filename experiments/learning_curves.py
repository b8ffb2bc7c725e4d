"""Learning curves (seed Fig 4-3, 4-4): held-out NMSE and NLPD against training-set size.

The trials are split by trial into a training pool and a held-out share; the PCA encoder is fit
once on the pool's depth maps. For every size n (nested random subsets of the pool: the points
of a smaller size are among those of a larger one), the fill model (x = [s, u] → y) and each
soil model (ξ = [s′, v] → s_j) are fit as VHGPR and as HomoscedasticGP on the same points and
scored on the held-out points: NMSE (against the training mean) and NLPD (nats, in the units of
the output: fill fraction, encoder coordinates). With ``fresh_trials`` every fit is also scored
on that many fresh trials of the data set's world (uniform random design, their own world seeds:
a test set independent of the data and larger than the held-out share, whose NLPD differences
are resolvable). Outputs: ``learning_curves.json`` ({model: {kind: {"n", "nmse", "nlpd",
"fresh_nmse", "fresh_nlpd", "fit_s"}}} lists, averaged over repeats; ``gains``: {model: {"n",
"nlpd_gain", "nlpd_gain_se", "fresh_nlpd_gain", "fresh_nlpd_gain_se"}}, the homoscedastic GP's
NLPD minus VHGPR's on the same points with the standard error of the mean per-point difference;
plus every fit), ``learning_curves_fill.png``, ``learning_curves_soil.png`` and ``report.md``.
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


EvalSets = dict[str, tuple[np.ndarray, np.ndarray]]
"""Test sets by prefix of the score keys: ``""`` the held-out points, ``"fresh_"`` fresh trials."""


def _fit_score(kind: str, seed: int, X: np.ndarray, y: np.ndarray, sets: EvalSets
               ) -> tuple[dict[str, Any], dict[str, np.ndarray]]:
    """Fit ``kind`` on (X, y) and score it on every test set: the fit's record (``nmse``,
    ``nlpd`` per prefix, ``error``, ``fit_s``) and the per-point log densities by prefix
    (empty after a failed fit)."""
    t = time.perf_counter()
    lpds: dict[str, np.ndarray] = {}
    out: dict[str, Any] = {}
    try:
        model = KINDS[kind](seed=seed).fit(X, y)
        for prefix, (Xe, ye) in sets.items():
            mean, _ = model.predict(Xe)
            lpds[prefix] = np.asarray(model.log_predictive_density(Xe, ye), dtype=float)
            out[f"{prefix}nmse"] = nmse(ye, mean, float(np.mean(y)))
            out[f"{prefix}nlpd"] = nlpd(lpds[prefix])
        out["error"] = None
    except ModelFitError as exc:
        out = {f"{prefix}{k}": math.nan for prefix in sets for k in ("nmse", "nlpd")}
        out["error"] = exc.message
    out["fit_s"] = time.perf_counter() - t
    return out, lpds


def nlpd_gain(lpd_vhgpr: np.ndarray, lpd_homo: np.ndarray) -> tuple[float, float]:
    """The homoscedastic GP's NLPD minus VHGPR's on the same points (nats; positive: VHGPR
    better) and the standard error of that mean difference over the points."""
    d = np.asarray(lpd_vhgpr, dtype=float) - np.asarray(lpd_homo, dtype=float)
    if d.size < 2:
        raise InputError("an NLPD gain needs at least 2 points", field="points")
    return float(d.mean()), float(d.std(ddof=1) / math.sqrt(d.size))


def _fresh_trials(out: Path, data_path: Path, s: LearningCurveSettings, records: list[Any],
                  map_shape: tuple[int, ...], progress: bool) -> list[TrialRecord]:
    """``s.fresh_trials`` fresh trials of the data set's world in ``out/fresh`` (collected, or
    completed, there), refused where they share a world seed with the data or their depth maps
    differ from the data's."""
    from bucketfill.experiments.data import world_params
    from bucketfill.sim.collector import CollectSettings, collect

    path = out / "fresh"
    collect(path, s.fresh_trials, seed=s.fresh_seed, params=world_params(data_path),
            settings=CollectSettings(focus_share=0.0), progress=progress)
    fresh = list(TrialDataset(path))[: s.fresh_trials]
    shared = {r.seed for r in fresh} & {r.seed for r in records}
    if shared:
        raise InputError(f"the fresh trials (seed {s.fresh_seed}) share {len(shared)} world "
                         f"seed(s) with {data_path}: pass another fresh seed",
                         field="fresh_seed")
    if fresh and tuple(fresh[0].maps.shape[1:]) != tuple(map_shape):
        raise InputError(f"fresh trials have depth maps {tuple(fresh[0].maps.shape[1:])}, "
                         f"the data {tuple(map_shape)}: a data set of another rig",
                         field="data")
    return fresh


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

    def cap_eval(X: np.ndarray, Y: np.ndarray, gen: np.random.Generator = rng
                 ) -> tuple[np.ndarray, np.ndarray]:
        if X.shape[0] <= s.max_eval_points:
            return X, Y
        idx = np.sort(gen.choice(X.shape[0], s.max_eval_points, replace=False))
        return X[idx], Y[idx]

    Xfe, yfe = cap_eval(Xfe, yfe)
    Xde, Yde = cap_eval(Xde, Yde)
    fill_sets: EvalSets = {"": (Xfe, yfe)}
    soil_sets: list[EvalSets] = [{"": (Xde, Yde[:, j])} for j in range(enc.k)]
    n_fresh = {"fill": 0, "soil": 0}
    if s.fresh_trials:
        fresh = _fresh_trials(out, data_path, s, records, pool[0].maps.shape[1:], progress)
        # their own stream: the training subsets stay those of a run without fresh trials
        fresh_rng = np.random.default_rng(np.random.SeedSequence([s.seed, s.fresh_seed, 0xF5]))
        Xff, yff = scoop_xy(fresh, enc)
        Xff, yff = cap_eval(Xff, yff, fresh_rng)
        Xdf, Ydf = drag_xy(fresh, enc)
        Xdf, Ydf = cap_eval(Xdf, Ydf, fresh_rng)
        fill_sets["fresh_"] = (Xff, yff)
        for j in range(enc.k):
            soil_sets[j]["fresh_"] = (Xdf, Ydf[:, j])
        n_fresh = {"fill": int(Xff.shape[0]), "soil": int(Xdf.shape[0])}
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
    lpds: dict[tuple[str, int, int, str], dict[str, np.ndarray]] = {}
    try:
        for model, n, r, kind in jobs:
            pf, pd = perms[r]
            if model == "fill":
                idx = pf[:n]
                res, lpd = _fit_score(kind, s.seed + r, Xf[idx], yf[idx], fill_sets)
            else:
                j = soil_names.index(model)
                idx = pd[:n]
                res, lpd = _fit_score(kind, s.seed + r + 1 + j, Xd[idx], Yd[idx, j],
                                      soil_sets[j])
            lpds[(model, n, r, kind)] = lpd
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
            cur: dict[str, list[float]] = {"n": [], "nmse": [], "nlpd": [], "fresh_nmse": [],
                                           "fresh_nlpd": [], "fit_s": []}
            for n in sizes:
                rows = [f for f in fits if f["model"] == model and f["kind"] == kind
                        and f["n"] == n]
                cur["n"].append(n)
                for key in ("nmse", "nlpd", "fresh_nmse", "fresh_nlpd", "fit_s"):
                    vals = [f[key] for f in rows if math.isfinite(f.get(key, math.nan))]
                    cur[key].append(float(np.mean(vals)) if vals else math.nan)
            curves[model][kind] = cur
    gains = _gains(lpds, fill_sizes, soil_sizes, soil_names, s.repeats)
    result = {"settings": asdict(s), "data": str(data_path), "n_pool_trials": len(pool),
              "n_holdout_trials": len(hold), "n_eval": {"fill": int(Xfe.shape[0]),
                                                        "soil": int(Xde.shape[0])},
              "n_fresh": n_fresh, "gains": gains,
              "pool_points": {"fill": int(Xf.shape[0]), "soil": int(Xd.shape[0])},
              "skipped_sizes": skipped,
              "encoder_explained_variance": [float(v) for v in enc.explained_variance_ratio_],
              "curves": curves, "fits": fits, "run_s": time.perf_counter() - t_all}
    _write(out, s, result, soil_names)
    echo(f"[learning-curves] {len(fits)} fits in {result['run_s']:.0f} s")
    return result


def _gains(lpds: dict[tuple[str, int, int, str], dict[str, np.ndarray]], fill_sizes: list[int],
           soil_sizes: list[int], soil_names: list[str], repeats: int
           ) -> dict[str, dict[str, list[Any]]]:
    """Per model and size, :func:`nlpd_gain` on the held-out and the fresh points, the
    per-point differences of every repeat pooled (None where a fit failed)."""
    out: dict[str, dict[str, list[Any]]] = {}
    for model in ["fill", *soil_names]:
        sizes = fill_sizes if model == "fill" else soil_sizes
        g: dict[str, list[Any]] = {"n": list(sizes), "nlpd_gain": [], "nlpd_gain_se": [],
                                   "fresh_nlpd_gain": [], "fresh_nlpd_gain_se": []}
        for n in sizes:
            for prefix in ("", "fresh_"):
                v = [lpds.get((model, n, r, "vhgpr"), {}).get(prefix) for r in range(repeats)]
                h = [lpds.get((model, n, r, "homoscedastic"), {}).get(prefix)
                     for r in range(repeats)]
                vs = [x for x in v if x is not None]
                hs = [x for x in h if x is not None]
                if len(vs) < repeats or len(hs) < repeats:
                    g[f"{prefix}nlpd_gain"].append(None)
                    g[f"{prefix}nlpd_gain_se"].append(None)
                    continue
                mean, se = nlpd_gain(np.concatenate(vs), np.concatenate(hs))
                g[f"{prefix}nlpd_gain"].append(mean)
                g[f"{prefix}nlpd_gain_se"].append(se)
        out[model] = g
    return out


def gains_table(result: dict[str, Any]) -> str:
    """VHGPR's NLPD gain over the homoscedastic GP (nats, ± standard error) per model and size,
    held out and on the fresh trials (plain text)."""
    rows = []
    for model, g in result["gains"].items():
        for i, n in enumerate(g["n"]):
            rows.append([model, n] + [
                "-" if g[f"{p}nlpd_gain"][i] is None
                else f"{g[f'{p}nlpd_gain'][i]:+.3f} ± {g[f'{p}nlpd_gain_se'][i]:.3f}"
                for p in ("", "fresh_")])
    return text_table(["model", "n", "gain held out", "gain fresh"], rows)


def curves_table(result: dict[str, Any]) -> str:
    """NMSE and NLPD per model and size, VHGPR beside the homoscedastic GP (plain text)."""
    rows = []
    for model, per in result["curves"].items():
        v, h = per["vhgpr"], per["homoscedastic"]
        for i, n in enumerate(v["n"]):
            rows.append([model, n, fmt(v["nmse"][i], 3), fmt(h["nmse"][i], 3),
                         fmt(v["nlpd"][i], 3), fmt(h["nlpd"][i], 3),
                         fmt(v["fresh_nlpd"][i], 3), fmt(h["fresh_nlpd"][i], 3),
                         fmt(v["fit_s"][i]), fmt(h["fit_s"][i])])
    return text_table(["model", "n", "NMSE vhgpr", "NMSE homo", "NLPD vhgpr", "NLPD homo",
                       "fresh NLPD vhgpr", "fresh NLPD homo", "fit s vhgpr", "fit s homo"],
                      rows)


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
    report.section("Results", f"""Fresh trials: {s.fresh_trials} (seed {s.fresh_seed}; test
points {result['n_fresh']['fill']} fill, {result['n_fresh']['soil']} soil; `-` without).""")
    report.text("```\n" + curves_table(result) + "\n```")
    report.text("VHGPR's NLPD gain over the homoscedastic GP (homoscedastic NLPD − VHGPR NLPD on "
                "the same points, nats, ± the standard error of the mean per-point difference):")
    report.text("```\n" + gains_table(result) + "\n```")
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
