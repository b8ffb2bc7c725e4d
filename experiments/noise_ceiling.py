"""How much a heteroscedastic fill model can gain at all on the world's data: the noise ceiling.

The learning curves compare VHGPR's held-out fill NLPD with the homoscedastic GP's. How large
that gain can be is a property of the data, not of the model: it is bounded by how much the
fill's scatter varies over the held-out states. This experiment measures that bound on the
simulator. Each held-out trial's world is rebuilt up to the moment before its scoop
(:func:`bucketfill.sim.collector.world_before_scoop`, checked to give the recorded true fill),
and the recorded scoop is replayed ``replays`` times in copies of it with fresh random streams:
the replays' mean ``m_i`` and variance ``σ_i²`` are the trial's true expected fill and its
aleatoric variance; the weighing's own noise ``w²`` (recorded against true fill, over every
held-out trial) adds to every ``σ_i²`` (the models are trained on weighed fills).

For a Gaussian predictive with a per-point variance ``v_i`` against one constant variance (the
best constant is the mean of ``v_i``), the expected NLPD gain is
``G(v) = ½ (log mean v − mean log v)``, ≥ 0, zero exactly when the variance is constant. Reported:

- ``oracle``: ``v_i = σ_i² + w²`` (the true mean and the true noise known): the most any noise
  model can gain on these states. ``log σ_i²`` from ``R`` replays is corrected for its
  chi-square bias (``ψ((R−1)/2) − log((R−1)/2)``), which would otherwise inflate ``G``.
- ``with the model's mean``: the fill model does not know ``m_i``; its mean error
  ``e_i = μ_i − m_i`` adds ``e_i²`` to the squared error it must explain. With the noise known
  and the mean error as a constant it cannot predict (``v_i = σ_i² + w² + mean e²``) the
  ceiling is lower; with the error known per point (``v_i = σ_i² + w² + e_i²``) it is an upper
  bound no model reaches.
- the realised NLPD of VHGPR and of the homoscedastic GP fitted on the same pool points
  (``fill_points``) on the held-out trials' weighed fills, their difference, the models' RMSE
  against the true mean, and how VHGPR's predicted noise sd follows the measured one
  (correlation of the logs, ratio quantiles).

The split by trial is the learning curves' (:func:`learning_curves.split_trials`, same seed and
hold-out share), so the figures refer to the same held-out trials. Intervals: bootstrap
percentile over held-out trials. Outputs ``noise_ceiling.json``, ``noise_ceiling.png``,
``report.md``.
"""

from __future__ import annotations

import math
import time
from collections.abc import Callable
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
from scipy import special

from bucketfill.core.errors import InputError
from bucketfill.core.trials import TrialDataset, TrialRecord
from bucketfill.experiments.data import ensure_data, world_params
from bucketfill.experiments.learning_curves import scoop_xy, split_trials
from bucketfill.experiments.report import Report, fmt, new_figure, text_table
from bucketfill.experiments.settings import DataSettings, _pos_int
from bucketfill.models.encoder import PCAEncoder
from bucketfill.models.gp import VHGPR, HomoscedasticGP

Echo = Callable[[str], None]


def _quiet(_msg: str) -> None:
    return None


@dataclass(frozen=True)
class NoiseCeilingSettings:
    """The noise ceiling: ``replays`` replays of each held-out trial's scoop (at most
    ``max_trials`` held-out trials), fill models on ``fill_points`` pool points, the learning
    curves' split (``holdout``, ``seed``), ``components`` encoder components, ``resamples``
    bootstrap resamples of the intervals (level 0.95)."""

    replays: int = 16
    max_trials: int = 200
    fill_points: int = 250
    holdout: float = 0.2
    components: int = 2
    resamples: int = 2000
    seed: int = 0
    data: DataSettings = field(default_factory=DataSettings)

    def __post_init__(self) -> None:
        _pos_int(self, "replays", 3)
        _pos_int(self, "max_trials", 4)
        _pos_int(self, "fill_points", 4)
        _pos_int(self, "components", 1)
        _pos_int(self, "resamples", 10)
        if not 0.05 <= float(self.holdout) <= 0.5:
            raise InputError(f"holdout must be in [0.05, 0.5], got {self.holdout!r}",
                             field="holdout")


def gain(v: np.ndarray) -> float:
    """Expected NLPD gain (nats) of the per-point Gaussian variances ``v`` over their best
    constant: ``½ (log mean v − mean log v)``."""
    v = np.asarray(v, dtype=float)
    return float(0.5 * (math.log(v.mean()) - np.log(v).mean()))


def gain_from_logs(log_v: np.ndarray, mean_v: float) -> float:
    """:func:`gain` from (bias-corrected) log variances and an unbiased mean variance."""
    return float(0.5 * (math.log(mean_v) - np.mean(log_v)))


def log_var_bias(replays: int) -> float:
    """E[log s²] − log σ² of the sample variance of ``replays`` Gaussian draws."""
    k = (replays - 1) / 2
    return float(special.digamma(k) - math.log(k))


def gaussian_nlpd(y: np.ndarray, mean: np.ndarray, var: np.ndarray) -> float:
    """Mean negative log density of ``y`` under N(mean, var) (nats)."""
    return float(np.mean(0.5 * np.log(2 * math.pi * var) + 0.5 * (y - mean) ** 2 / var))


def replay_fills(record: TrialRecord, params: Any, replays: int, seed: int) -> np.ndarray:
    """True fills (replays,) of ``record``'s scoop in copies of its rebuilt world, each copy's
    physics stream reseeded from ``(seed, trial id, r)``; checks the rebuild first."""
    from bucketfill.sim.collector import check_replay, world_before_scoop

    world = world_before_scoop(record, params)
    check_replay(record, world)
    fills = np.empty(replays)
    for r in range(replays):
        w = world.copy()
        w.rng = np.random.default_rng(np.random.SeedSequence([seed, record.trial_id, r, 0x9E]))
        w.scoop(np.asarray(record.u, dtype=float), settle=False)
        fills[r] = w.fill_factor()
    return fills


def _bootstrap(per_trial: Callable[[np.ndarray], float], n: int, resamples: int,
               rng: np.random.Generator) -> list[float]:
    vals = [per_trial(rng.integers(0, n, n)) for _ in range(resamples)]
    return [float(np.percentile(vals, 2.5)), float(np.percentile(vals, 97.5))]


def run_noise_ceiling(out: str | Path, settings: NoiseCeilingSettings, *,
                      data: str | Path | None = None, progress: bool = True,
                      echo: Echo = _quiet) -> dict[str, Any]:
    """Run the noise ceiling into the report folder ``out``; returns the JSON written."""
    s = settings
    out = Path(out)
    t_all = time.perf_counter()
    data_path = ensure_data(out, data, s.data, progress=progress, echo=echo)
    records = list(TrialDataset(data_path))
    params = world_params(data_path)
    _, pool, hold = split_trials(records, s.seed, s.holdout)
    hold = hold[:s.max_trials]
    if len(hold) < 4 or len(pool) < 4:
        raise InputError(f"{data_path}: {len(pool)} pool and {len(hold)} held-out trials, "
                         "need at least 4 each", field="data")
    weighed = np.array([r.fill_factor for r in hold])
    true_fill = np.array([float(r.meta.get("true_fill_factor", math.nan)) for r in hold])
    if not np.all(np.isfinite(true_fill)):
        raise InputError(f"{data_path}: held-out trials without a true fill in their meta: "
                         "the noise ceiling needs simulator trials", field="data")
    bar = None
    if progress:
        from tqdm import tqdm

        bar = tqdm(total=len(hold), unit="trial", desc="replays")
    fills = np.empty((len(hold), s.replays))
    try:
        for i, rec in enumerate(hold):
            fills[i] = replay_fills(rec, params, s.replays, s.seed)
            if bar is not None:
                bar.update(1)
    finally:
        if bar is not None:
            bar.close()
    t_replay = time.perf_counter() - t_all
    m = fills.mean(axis=1)
    s2 = fills.var(axis=1, ddof=1)
    w2 = float(np.mean((weighed - true_fill) ** 2))
    bias = log_var_bias(s.replays)

    enc = PCAEncoder(n_components=s.components).fit(np.concatenate([r.maps for r in pool]))
    Xf, yf = scoop_xy(pool, enc)
    Xe, ye = scoop_xy(hold, enc)
    pick = np.random.default_rng(np.random.SeedSequence([s.seed, 0x9C])).permutation(
        Xf.shape[0])[:s.fill_points]
    models: dict[str, Any] = {}
    fit_s: dict[str, float] = {}
    for kind, cls in (("vhgpr", VHGPR), ("homoscedastic", HomoscedasticGP)):
        t = time.perf_counter()
        models[kind] = cls(seed=s.seed).fit(Xf[pick], yf[pick])
        fit_s[kind] = time.perf_counter() - t
    import torch

    pred: dict[str, dict[str, np.ndarray]] = {}
    for kind, mdl in models.items():
        mean, var = mdl.predict(Xe)
        with torch.no_grad():
            lat = mdl.latent(torch.as_tensor(Xe, dtype=torch.float64))
            noise = torch.exp(lat.mu + 0.5 * lat.s2).numpy()
        pred[kind] = {"mean": np.asarray(mean), "var": np.asarray(var), "noise": noise,
                      "lpd": np.asarray(mdl.log_predictive_density(Xe, ye))}
    e2 = (pred["vhgpr"]["mean"] - m) ** 2
    rng = np.random.default_rng(np.random.SeedSequence([s.seed, 0xB0]))
    n = len(hold)

    def oracle(idx: np.ndarray) -> float:
        return gain_from_logs(np.log(s2[idx] + w2) - bias, float(np.mean(s2[idx] + w2)))

    def with_mean(idx: np.ndarray) -> float:
        return gain(s2[idx] + w2 + e2[idx].mean())

    def known_error(idx: np.ndarray) -> float:
        return gain(s2[idx] + w2 + e2[idx])

    def realised(idx: np.ndarray) -> float:
        return float(np.mean(pred["vhgpr"]["lpd"][idx] - pred["homoscedastic"]["lpd"][idx]))

    def oracle_realised(idx: np.ndarray) -> float:
        v = s2[idx] + w2
        return (gaussian_nlpd(weighed[idx], m[idx], np.full(idx.size, v.mean()))
                - gaussian_nlpd(weighed[idx], m[idx], v))

    all_idx = np.arange(n)
    ceilings = {}
    for name, fn in (("oracle", oracle), ("with_model_mean", with_mean),
                     ("known_model_error", known_error), ("oracle_realised", oracle_realised),
                     ("vhgpr_over_homoscedastic", realised)):
        ceilings[name] = {"gain": fn(all_idx),
                          "ci95": _bootstrap(fn, n, s.resamples, rng)}
    sd_true = np.sqrt(s2 + w2)
    sd_pred = np.sqrt(pred["vhgpr"]["noise"])
    ratio = sd_pred / sd_true
    result = {
        "settings": asdict(s), "data": str(data_path), "n_pool_trials": len(pool),
        "n_holdout_trials": n, "weighing_sd": math.sqrt(w2),
        "lambda_solver": models["vhgpr"].settings.lambda_solver,
        "log_var_bias": bias,
        "true_sd": {"p10": float(np.percentile(sd_true, 10)),
                    "p50": float(np.percentile(sd_true, 50)),
                    "p90": float(np.percentile(sd_true, 90)),
                    "ratio_p90_p10": float(np.percentile(sd_true, 90)
                                           / np.percentile(sd_true, 10))},
        "ceilings": ceilings,
        "models": {kind: {"nlpd": float(-np.mean(p["lpd"])),
                          "rmse_vs_true_mean": float(np.sqrt(np.mean((p["mean"] - m) ** 2))),
                          "fit_s": fit_s[kind]} for kind, p in pred.items()},
        "vhgpr_noise": {"log_sd_correlation": float(np.corrcoef(np.log(sd_pred),
                                                                np.log(sd_true))[0, 1]),
                        "ratio_p10": float(np.percentile(ratio, 10)),
                        "ratio_p50": float(np.percentile(ratio, 50)),
                        "ratio_p90": float(np.percentile(ratio, 90))},
        "trials": [{"trial_id": int(r.trial_id), "depth": float(r.drag_depth),
                    "steps": len(r.drag_lengths), "weighed": float(weighed[i]),
                    "true_mean": float(m[i]), "true_sd": float(math.sqrt(s2[i])),
                    "vhgpr_mean": float(pred["vhgpr"]["mean"][i]),
                    "vhgpr_noise_sd": float(sd_pred[i])} for i, r in enumerate(hold)],
        "replay_s": t_replay, "run_s": time.perf_counter() - t_all,
    }
    _write(out, result)
    echo(f"[noise-ceiling] {n} held-out trials × {s.replays} replays in "
         f"{result['run_s']:.0f} s")
    return result


def ceiling_table(result: dict[str, Any]) -> str:
    """The gains (nats) with their intervals (plain text)."""
    labels = {
        "oracle": "oracle: true mean and noise known (expected)",
        "oracle_realised": "oracle on the weighed held-out fills",
        "with_model_mean": "noise known, VHGPR's mean error as a constant",
        "known_model_error": "noise and VHGPR's error known per point (upper bound)",
        "vhgpr_over_homoscedastic": "VHGPR over the homoscedastic GP (realised)",
    }
    rows = [[labels[k], fmt(v["gain"], 4), f"[{fmt(v['ci95'][0], 4)}, {fmt(v['ci95'][1], 4)}]"]
            for k, v in result["ceilings"].items()]
    return text_table(["NLPD gain over a constant variance", "nats", "95 % CI"], rows)


def _write(out: Path, result: dict[str, Any]) -> None:
    s = result["settings"]
    report = Report(out, "The noise ceiling of the fill model")
    ts = result["true_sd"]
    report.section("Set-up", f"""
{result['n_holdout_trials']} held-out trials (the learning curves' split, seed {s['seed']}),
each scoop replayed {s['replays']} times in copies of its rebuilt world; fill models on
{s['fill_points']} of the {result['n_pool_trials']} pool trials. The true fill sd per trial
(weighing noise {100 * result['weighing_sd']:.2f} points included) runs from
{100 * ts['p10']:.2f} (10th percentile) over {100 * ts['p50']:.2f} to {100 * ts['p90']:.2f}
points (90th), a ratio of {ts['ratio_p90_p10']:.2f}.""")
    report.section("Gains")
    report.text("```\n" + ceiling_table(result) + "\n```")
    mo, vn = result["models"], result["vhgpr_noise"]
    report.text(f"""
Held-out NLPD: VHGPR {fmt(mo['vhgpr']['nlpd'], 4)}, homoscedastic
{fmt(mo['homoscedastic']['nlpd'], 4)}; RMSE against the true mean
{100 * mo['vhgpr']['rmse_vs_true_mean']:.2f} / {100 * mo['homoscedastic']['rmse_vs_true_mean']:.2f}
points. VHGPR's predicted noise sd against the measured one: correlation of the logs
{fmt(vn['log_sd_correlation'], 3)}, ratio 10/50/90th percentiles {fmt(vn['ratio_p10'], 2)} /
{fmt(vn['ratio_p50'], 2)} / {fmt(vn['ratio_p90'], 2)}.""")
    fig, axes = new_figure(ncols=2, nrows=1, size=(4.2, 3.4))
    tr = result["trials"]
    true_sd = np.array([t["true_sd"] for t in tr]) * 100
    pred_sd = np.array([t["vhgpr_noise_sd"] for t in tr]) * 100
    ax = axes[0][0]
    ax.scatter(true_sd, pred_sd, s=10)
    hi = float(max(true_sd.max(), pred_sd.max())) * 1.05
    ax.plot([0, hi], [0, hi], color="grey", lw=0.8)
    ax.set_xlabel("measured fill sd (replays, points)")
    ax.set_ylabel("VHGPR noise sd (points)")
    ax = axes[0][1]
    ax.scatter([t["depth"] * 1000 for t in tr], true_sd, s=10)
    ax.set_xlabel("penetration depth (mm)")
    ax.set_ylabel("measured fill sd (points)")
    report.figure("noise_ceiling.png", fig, "Measured fill sd per held-out trial against "
                  "VHGPR's predicted noise sd (left) and against the penetration depth (right).")
    report.json("noise_ceiling.json", result)
    report.write()
