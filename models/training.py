"""Training the controller's models from collected trials: ``bucketfill train``.

From a trial data set (:mod:`bucketfill.core.trials`, written by ``bucketfill sim collect`` or by
``bucketfill-edge export``), or a fleet's central trial store (a ``postgresql://`` URL,
:mod:`bucketfill.core.trialstore_pg`; its trials in store order):

1. fit the PCA soil-state encoder on every depth map of the data set;
2. the fill model (VHGPR on ``x = [s, u]`` → ``y``) on ``fill_points`` trials;
3. one soil model per encoder component (VHGPR on ``ξ = [s′, v]`` → ``s_j``) on ``soil_points``
   drag pairs;
4. evaluate each on a held-out share (NMSE, NLPD) and write one bundle set.

Train and held-out sets are split by *trial*, so drag pairs of one trial never straddle them.
"""

from __future__ import annotations

import hashlib
import json
import sys
import time
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from datetime import UTC, datetime
from pathlib import Path
from typing import Any, TypeAlias

import click
import numpy as np

from bucketfill.core.errors import InputError
from bucketfill.core.trials import TrialRecord
from bucketfill.core.trialstore_pg import is_store_url, open_trials
from bucketfill.models.bundleset import (
    ACTION_NAMES,
    FILL_INPUTS,
    PROPRIO_NAMES,
    write_bundle_set,
)
from bucketfill.models.encoder import PCAEncoder
from bucketfill.models.gp import VHGPR, HomoscedasticGP
from bucketfill.models.metrics import nlpd, nmse
from bucketfill.models.sparse import SparseSettings, SparseVHGPR


@dataclass(frozen=True)
class TrainConfig:
    fill_points: int = 250
    soil_points: int = 1000
    holdout: float = 0.2
    """Share of the trials held out for evaluation."""
    n_components: int = 2
    model_kind: str = "vhgpr"
    fill_inputs: str = "proprio"
    """``"proprio"`` (x = [s, depth, dragged, u]) or the seed's ``"seed"`` (x = [s, u]); see
    :data:`bucketfill.models.bundleset.FILL_INPUTS`."""
    seed: int = 0
    restarts: int = 0
    max_eval_points: int = 500
    inducing_points: int = 100
    """Inducing inputs per latent function of each ``"sparse-vhgpr"`` model."""
    sparse_steps: int = SparseSettings.max_steps
    """Adam steps of each ``"sparse-vhgpr"`` fit."""


MODEL_KINDS = ("vhgpr", "homoscedastic", "sparse-vhgpr")
GPModel: TypeAlias = VHGPR | HomoscedasticGP | SparseVHGPR


def _make_model(cfg: TrainConfig, seed: int, names: list[str]) -> GPModel:
    if cfg.model_kind == "sparse-vhgpr":
        return SparseVHGPR(num_inducing=cfg.inducing_points, seed=seed, input_names=names,
                           training=SparseSettings(max_steps=cfg.sparse_steps))
    model_cls = VHGPR if cfg.model_kind == "vhgpr" else HomoscedasticGP
    return model_cls(seed=seed, restarts=cfg.restarts, input_names=names)


def _hash_arrays(*arrays: np.ndarray) -> str:
    h = hashlib.sha256()
    for a in arrays:
        h.update(np.ascontiguousarray(a, dtype=np.float64).tobytes())
    return h.hexdigest()


def _metrics(
    model: GPModel, X: np.ndarray, y: np.ndarray, y_train: np.ndarray
) -> dict[str, Any]:
    """Held-out NMSE and NLPD of ``model`` on (X, y); both ``None`` (JSON null) without
    held-out points (``holdout`` 0: the model trained on every trial)."""
    if X.shape[0] == 0:
        return {"nmse": None, "nlpd": None, "n_test": 0}
    mean, _ = model.predict(X)
    lpd = model.log_predictive_density(X, y)
    return {
        "nmse": float(nmse(y, mean, float(np.mean(y_train)))),
        "nlpd": float(nlpd(lpd)),
        "n_test": int(X.shape[0]),
    }


def fill_xy(recs: Sequence[TrialRecord], encoder: PCAEncoder, fill_inputs: str = "proprio"
            ) -> tuple[np.ndarray, np.ndarray]:
    """Fill-model data of trials: x = [s (of the last map), u] for ``fill_inputs`` "seed", or
    [s, depth, dragged, u] for "proprio" (metres), (n, d); y the measured fill (n,)."""
    n_p = len(PROPRIO_NAMES) if fill_inputs == "proprio" else 0
    if not recs:
        return np.empty((0, encoder.k + n_p + 3)), np.empty(0)
    S = encoder.transform(np.stack([r.maps[-1] for r in recs]))
    P = np.array([[r.drag_depth, float(np.sum(r.drag_lengths))] for r in recs],
                 dtype=np.float64)[:, :n_p]
    U = np.stack([np.asarray(r.u, dtype=np.float64) for r in recs])
    y = np.array([r.fill_factor for r in recs], dtype=np.float64)
    return np.hstack([S, P, U]), y


def drag_xy(recs: Sequence[TrialRecord], encoder: PCAEncoder) -> tuple[np.ndarray, np.ndarray]:
    """Soil-model data from every step pair i < j of each trial: ξ = [s_i, v_ij] (m, n_s + 1)
    and s_j (m, n_s)."""
    rows_x, rows_y = [], []
    for r in recs:
        S = encoder.transform(r.maps)
        cum = np.concatenate([[0.0], np.cumsum(np.asarray(r.drag_lengths, dtype=np.float64))])
        for i in range(len(S)):
            for j in range(i + 1, len(S)):
                rows_x.append(np.concatenate([S[i], [cum[j] - cum[i]]]))
                rows_y.append(S[j])
    if not rows_x:
        return np.empty((0, encoder.k + 1)), np.empty((0, encoder.k))
    return np.asarray(rows_x), np.asarray(rows_y)


def _fit_line(model: GPModel) -> str:
    """One line on how a fit ended: status, iterations, and for VHGPR the λ residual."""
    rep = model.fit_report
    text = f"{'converged' if rep.get('converged') else 'NOT converged'}, " \
        f"{rep.get('iterations', 0)} iterations"
    if "lambda_residual_max" in rep:
        text += f", max |λ−λ*| {rep['lambda_residual_max']:.2g}, noise sd ratio " \
            f"{rep['noise_sd_ratio']:.2f}"
    return text


def new_version() -> str:
    """A sortable version string: UTC time to the microsecond."""
    return datetime.now(UTC).strftime("%Y%m%dT%H%M%S%fZ")


def _check_config(cfg: TrainConfig) -> None:
    """``InputError`` naming the first bad field of ``cfg``."""
    if cfg.model_kind not in MODEL_KINDS:
        raise InputError(
            f"model kind must be one of {', '.join(MODEL_KINDS)}, got {cfg.model_kind!r}",
            field="model"
        )
    if isinstance(cfg.inducing_points, bool) or not isinstance(cfg.inducing_points, int) \
            or cfg.inducing_points < 1:
        raise InputError(f"inducing points must be a positive integer, got "
                         f"{cfg.inducing_points!r}", field="inducing_points")
    if cfg.fill_inputs not in FILL_INPUTS:
        raise InputError(f"fill inputs must be one of {FILL_INPUTS}, got {cfg.fill_inputs!r}",
                         field="fill_inputs")
    if not 0.0 <= cfg.holdout < 1.0:
        raise InputError(f"holdout must be in [0, 1), got {cfg.holdout}", field="holdout")
    if cfg.fill_points < 2 or cfg.soil_points < 2:
        raise InputError("fill_points and soil_points must be >= 2", field="fill_points")


def _split_trials(records: list[Any], holdout: float, rng: np.random.Generator
                  ) -> tuple[list[Any], list[Any]]:
    """(training trials, held-out trials): a seeded share ``holdout`` of the trials held out."""
    ids = np.array([r.trial_id for r in records])
    perm = rng.permutation(len(records))
    hold_ids = set(ids[perm[:round(holdout * len(records))]].tolist())
    return ([r for r in records if r.trial_id not in hold_ids],
            [r for r in records if r.trial_id in hold_ids])


def _subsample(X: np.ndarray, Y: np.ndarray, n: int, rng: np.random.Generator
               ) -> tuple[np.ndarray, np.ndarray]:
    """At most ``n`` rows of (X, Y), drawn without replacement in their order."""
    if X.shape[0] <= n:
        return X, Y
    idx = np.sort(rng.choice(X.shape[0], size=n, replace=False))
    return X[idx], Y[idx]


def _score(value: float | None) -> str:
    """A held-out score for the log and the table: 3 decimals, ``-`` without held-out trials."""
    return "-" if value is None else f"{value:.3f}"


def _fit_and_score(label: str, model: GPModel, X: np.ndarray, y: np.ndarray, X_e: np.ndarray,
                   y_e: np.ndarray, say: Callable[[str], None]
                   ) -> tuple[dict[str, Any], list[str]]:
    """Fit ``model`` to (X, y), score it on the held-out (X_e, y_e); its metrics (with the
    fit report) and its fit warnings, prefixed with ``label``."""
    t = time.perf_counter()
    model.fit(X, y)
    m = _metrics(model, X_e, y_e, y)
    m.update(n_train=int(X.shape[0]), fit_seconds=time.perf_counter() - t, fit=model.fit_report)
    say(f"{label}: n={X.shape[0]} NMSE={_score(m['nmse'])} NLPD={_score(m['nlpd'])} "
        f"({m['fit_seconds']:.1f} s; {_fit_line(model)})")
    return m, [f"{label}: {w}" for w in model.fit_warnings()]


def train_bundle_set(
    data_dir: str | Path,
    out_root: str | Path,
    *,
    name: str = "bucketfill",
    version: str | None = None,
    config: TrainConfig | None = None,
    log: Callable[[str], None] | None = None,
) -> Path:
    """Train encoder, fill and soil models from ``data_dir``; write ``out_root/name/version``.

    Steps: check the configuration; read the trials and hold a seeded share out; fit the
    encoder on the training trials' depth maps; build the fill and drag pairs
    (:func:`fill_xy`, :func:`drag_xy`) and subsample them; fit and score the fill model and one
    soil model per component; write the bundle set with its metrics and provenance.
    """
    cfg = config or TrainConfig()
    say = log or (lambda _msg: None)
    _check_config(cfg)
    ds = open_trials(str(data_dir))
    records = list(ds)
    if len(records) < 4:
        raise InputError(
            f"{data_dir}: {len(records)} trials; training needs at least 4", field="data"
        )
    manifest_in = ds.manifest
    rng = np.random.default_rng(cfg.seed)
    train_recs, hold_recs = _split_trials(records, cfg.holdout, rng)
    t0 = time.perf_counter()

    # the encoder on every depth map of the training trials
    all_maps = np.concatenate([r.maps for r in train_recs], axis=0)
    encoder = PCAEncoder(n_components=cfg.n_components).fit(all_maps)
    evr = [float(v) for v in encoder.explained_variance_ratio_]
    say(
        f"encoder: {cfg.n_components} components explain {100 * sum(evr):.1f} % of depth-map "
        f"variance ({len(all_maps)} maps)"
    )

    proprio_names = list(PROPRIO_NAMES) if cfg.fill_inputs == "proprio" else []
    Xf, yf = fill_xy(train_recs, encoder, cfg.fill_inputs)
    Xf_h, yf_h = fill_xy(hold_recs, encoder, cfg.fill_inputs)
    Xd, Yd = drag_xy(train_recs, encoder)
    Xd_h, Yd_h = drag_xy(hold_recs, encoder)
    Xf_t, yf_t = _subsample(Xf, yf, cfg.fill_points, rng)
    Xd_t, Yd_t = _subsample(Xd, Yd, cfg.soil_points, rng)
    Xf_e, yf_e = _subsample(Xf_h, yf_h, cfg.max_eval_points, rng)
    Xd_e, Yd_e = _subsample(Xd_h, Yd_h, cfg.max_eval_points, rng)
    soil_names = [f"pc{j + 1}" for j in range(cfg.n_components)]

    fill = _make_model(cfg, cfg.seed, soil_names + proprio_names + ACTION_NAMES)
    m_fill, warnings = _fit_and_score("fill model", fill, Xf_t, yf_t, Xf_e, yf_e, say)
    soil_models: list[GPModel] = []
    m_soil: list[dict[str, Any]] = []
    for j in range(cfg.n_components):
        mdl = _make_model(cfg, cfg.seed + 1 + j, [*soil_names, "v"])
        mj, w_j = _fit_and_score(f"soil model {soil_names[j]}", mdl, Xd_t, Yd_t[:, j], Xd_e,
                                 Yd_e[:, j] if Yd_e.size else np.empty(0), say)
        warnings += w_j
        soil_models.append(mdl)
        m_soil.append(mj)

    metrics = {
        "encoder": {"explained_variance_ratio": evr, "n_maps": len(all_maps)},
        "fill": m_fill,
        "soil": dict(zip(soil_names, m_soil, strict=True)),
        "train_seconds": time.perf_counter() - t0,
        "warnings": warnings,
    }
    for w in warnings:
        say(f"WARNING: {w}")
    manifest = {
        "created_at": datetime.now(UTC).isoformat(),
        "model_kind": cfg.model_kind,
        "fill_inputs": cfg.fill_inputs,
        "soil_names": soil_names,
        "action_names": ACTION_NAMES,
        "action_bounds": ds.scoop_box.tolist(),
        "drag_step": ds.drag_step,
        "depth_map_shape": list(all_maps.shape[1:]),
        "world": {k: manifest_in[k] for k in manifest_in if k not in ("trials",)},
        "metrics": metrics,
        "training": {
            "data_dir": ds.source if is_store_url(str(data_dir)) else
            str(Path(data_dir).resolve()),
            "n_trials": len(records),
            "n_train_trials": len(train_recs),
            "n_holdout_trials": len(hold_recs),
            "data_hash": _hash_arrays(Xf, yf, Xd, Yd),
            "config": cfg.__dict__,
        },
    }
    path = write_bundle_set(
        out_root,
        name=name,
        version=version or new_version(),
        manifest=manifest,
        encoder=encoder,
        fill_model=fill,
        soil_models=soil_models,
    )
    say(f"wrote {path} in {metrics['train_seconds']:.1f} s")
    return path


def metrics_table(metrics: dict[str, Any]) -> str:
    rows = [("fill", metrics["fill"]), *metrics["soil"].items()]
    lines = [f"{'model':<8} {'n_train':>8} {'n_test':>7} {'NMSE':>8} {'NLPD':>8} "
             f"{'fit':>13} {'iter':>5} {'noise sd ratio':>14}"]
    for name, m in rows:
        fit = m.get("fit") or {}
        status = "converged" if fit.get("converged") else ("NOT converged" if fit else "-")
        ratio = fit.get("noise_sd_ratio")
        lines.append(
            f"{name:<8} {m['n_train']:>8d} {m['n_test']:>7d} {_score(m['nmse']):>8} "
            f"{_score(m['nlpd']):>8} "
            f"{status:>13} {fit.get('iterations', 0):>5d} "
            f"{'-' if ratio is None else f'{ratio:.2f}':>14}"
        )
    lines += [f"WARNING: {w}" for w in metrics.get("warnings", [])]
    return "\n".join(lines)


@click.command("train")
@click.option(
    "--data",
    "data_dir",
    required=True,
    type=click.Path(file_okay=False),
    help="Trial data set folder (bucketfill sim collect / bucketfill-edge export), or the "
    "PostgreSQL URL of a central trial store (postgresql://...; needs the fleet extra).",
)
@click.option(
    "--out",
    "out_root",
    required=True,
    type=click.Path(file_okay=False),
    help="Bundle root: the set is written to OUT/NAME/VERSION/.",
)
@click.option("--name", default="bucketfill", show_default=True)
@click.option("--fill-points", default=250, show_default=True, type=click.IntRange(min=2))
@click.option("--soil-points", default=1000, show_default=True, type=click.IntRange(min=2))
@click.option(
    "--holdout", default=0.2, show_default=True, type=click.FloatRange(0, 1, max_open=True)
)
@click.option("--components", default=2, show_default=True, type=click.IntRange(min=1))
@click.option(
    "--model",
    "model_kind",
    default="vhgpr",
    show_default=True,
    type=click.Choice(list(MODEL_KINDS)),
    help="vhgpr: exact (fits to a few thousand points); sparse-vhgpr: inducing-point VHGPR "
    "for large data (raise --fill-points / --soil-points to use it).",
)
@click.option(
    "--fill-inputs",
    default="proprio",
    show_default=True,
    type=click.Choice(list(FILL_INPUTS)),
    help="What the fill model reads besides the scoop: 'seed' the soil state only (x = [s, u]); "
    "'proprio' also the arm's penetration depth and dragged length (x = [s, depth, dragged, u]).",
)
@click.option("--seed", default=0, show_default=True, type=int)
@click.option("--restarts", default=0, show_default=True, type=click.IntRange(min=0))
@click.option("--inducing", "inducing_points", default=100, show_default=True,
              type=click.IntRange(min=1),
              help="sparse-vhgpr: inducing inputs per latent function of each model")
@click.option("--sparse-steps", default=SparseSettings.max_steps, show_default=True,
              type=click.IntRange(min=1), help="sparse-vhgpr: Adam steps of each fit")
def train(
    data_dir: str,
    out_root: str,
    name: str,
    fill_points: int,
    soil_points: int,
    holdout: float,
    components: int,
    model_kind: str,
    fill_inputs: str,
    seed: int,
    restarts: int,
    inducing_points: int,
    sparse_steps: int,
) -> None:
    """Fit the encoder, fill model and soil models from collected trials; write a bundle set."""
    cfg = TrainConfig(
        fill_points=fill_points,
        soil_points=soil_points,
        holdout=holdout,
        n_components=components,
        model_kind=model_kind,
        fill_inputs=fill_inputs,
        seed=seed,
        restarts=restarts,
        inducing_points=inducing_points,
        sparse_steps=sparse_steps,
    )
    path = train_bundle_set(
        data_dir, out_root, name=name, config=cfg, log=lambda m: click.echo(m, err=True)
    )
    manifest = json.loads((path / "manifest.json").read_text())
    click.echo(metrics_table(manifest["metrics"]))
    click.echo(json.dumps({"bundle": str(path), "metrics": manifest["metrics"]}))
    sys.stdout.flush()
