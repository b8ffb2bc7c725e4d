"""World-expected scores of closed-loop episodes: every executed scoop replayed in its own world.

An episode's realised fill is one draw of the scoop's own scatter (2–3 points at high fills),
so a score over 30 episodes mixes what the controller and its model did with which draws the
episodes happened to get. The simulated rig can do what a real one cannot: keep the world as it
was the instant before the scoop and run the same scoop in it again. :class:`ReplayingSimRobot`
keeps that copy; :meth:`ReplayingSimRobot.replay` reruns the executed action ``replays`` times,
each rerun with its own physics stream seeded by the episode's world seed and the rerun's index
(so the reruns of one world draw the same streams whichever controller ran it), weighed as the
robot weighs (the weighing noise, ~0.1 point, is the realised weighing's).

Per episode (:func:`replay_record`): the world mean and sd of the fill, the expected squared
error to the target and the share of reruns inside the model's 90 % interval. Per controller
and target (:func:`world_scores`): the world-expected RMSE and mean, the model's bias against the
world mean (free of the scoop's own scatter: a bias at a state, not a draw), the expected sd of
predicted − realised, the expected 90 % coverage and the scoop scatter itself.
"""

from __future__ import annotations

import math
import time
from typing import Any

import numpy as np

from bucketfill.core.exploration import fill_factor_of
from bucketfill.experiments.stats import mean_interval
from bucketfill.sim.devices import SimRobot
from bucketfill.sim.world import World


class ReplayingSimRobot(SimRobot):
    """A :class:`SimRobot` that keeps a copy of the world from just before each scoop it runs,
    and the action it ran, so that the scoop can be replayed (:meth:`replay`)."""

    def __init__(self, **kwargs: Any) -> None:
        super().__init__(**kwargs)
        self.before_scoop: World | None = None
        self.action_run: np.ndarray | None = None

    def forget(self) -> None:
        """Drop the kept scoop (call at the start of a trial)."""
        self.before_scoop = None
        self.action_run = None

    def scoop(self, trajectory: Any, duration: float) -> Any:
        before = self.world.copy()
        report = super().scoop(trajectory, duration)
        self.before_scoop = before
        self.action_run = np.asarray(self.motions[-1][1], dtype=float)
        return report

    def replay(self, replays: int, key: int, own_streams: bool = False) -> np.ndarray | None:
        """Fill factors (fractions, clipped at 0 as the dig loop clips them) of ``replays``
        reruns of the last scoop in copies of its world, the physics stream of rerun ``r``
        seeded from ``(key, r)``; ``own_streams``: keep the world's own stream instead (each
        rerun then reproduces the realised fill exactly). ``None`` when no scoop ran since
        :meth:`forget`."""
        if self.before_scoop is None or self.action_run is None:
            return None
        rig = self.rig.rig_spec()
        fills = np.empty(replays)
        for r in range(replays):
            w = self.before_scoop.copy()
            if not own_streams:
                w.rng = np.random.default_rng(np.random.SeedSequence([int(key), r, 0x5C0]))
            w.scoop(self.action_run, settle=False)
            fills[r] = max(0.0, fill_factor_of(self.weighed_mass(w), rig))
        return fills


def attach_replays(record: dict[str, Any], robot: ReplayingSimRobot, replays: int,
                   key: int) -> float:
    """Put the :func:`replay_record` of ``replays`` reruns of the episode's scoop under
    ``record["replays"]`` (``None`` when the episode ran no scoop or got no fill), if
    ``replays`` > 0; returns the seconds it took."""
    if replays <= 0:
        return 0.0
    t = time.perf_counter()
    fills = robot.replay(replays, key)
    record["replays"] = None if fills is None or record.get("fill") is None \
        else replay_record(fills, record["target"], record.get("interval_90"))
    return time.perf_counter() - t


def replay_record(fills: np.ndarray, target: float,
                  interval: list[float] | None) -> dict[str, Any]:
    """An episode's reruns summarised (fractions): ``n``, ``mean``, ``sd`` (n − 1), ``mse``
    (mean squared error to ``target``) and ``inside_90`` (share of reruns inside the logged
    90 % interval; ``None`` without one)."""
    f = np.asarray(fills, dtype=float)
    return {
        "n": int(f.size), "mean": float(f.mean()),
        "sd": float(f.std(ddof=1)) if f.size > 1 else None,
        "mse": float(np.mean((f - target) ** 2)),
        "inside_90": float(np.mean((f >= interval[0]) & (f <= interval[1])))
        if interval is not None else None,
    }


WORLD_KEYS = ("n", "replays", "mean", "rmse", "scatter_sd", "bias", "bias_ci", "err_sd",
              "coverage_90", "coverage_90_ci")


def world_scores(episodes: list[dict[str, Any]]) -> dict[str, Any] | None:
    """World-expected scores (points; shares in [0, 1]) over the ``episodes`` that carry a
    :func:`replay_record` under ``"replays"``, ``None`` when none does:

    - ``mean``: mean of the world means; ``rmse``: sqrt of the mean expected squared error to
      the target (what the RMSE over these episodes' states would be without the draw noise);
    - ``scatter_sd``: sqrt of the mean rerun variance (the scoops' own scatter);
    - ``bias`` (with ``bias_ci``, Student t): mean of predicted − world mean;
    - ``err_sd``: the expected sd of predicted − realised, sqrt(var(predicted − world mean) +
      mean rerun variance);
    - ``coverage_90`` (with ``coverage_90_ci``, Student t over episodes, clipped to [0, 1]):
      the mean share of reruns inside the model's 90 % interval (``None`` without intervals).
    """
    eps = [e for e in episodes if e.get("replays") and e.get("fill") is not None]
    if not eps:
        return None
    reps = [e["replays"] for e in eps]
    mean = 100.0 * np.array([r["mean"] for r in reps])
    var = np.array([(100.0 * r["sd"]) ** 2 if r["sd"] is not None else 0.0 for r in reps])
    mse = 1e4 * np.array([r["mse"] for r in reps])
    out: dict[str, Any] = dict.fromkeys(WORLD_KEYS)
    out.update(n=len(eps), replays=min(r["n"] for r in reps), mean=float(mean.mean()),
               rmse=float(math.sqrt(mse.mean())), scatter_sd=float(math.sqrt(var.mean())))
    scored = [i for i, e in enumerate(eps) if e.get("predicted_fill") is not None]
    if scored:
        d = np.array([100.0 * eps[i]["predicted_fill"] - mean[i] for i in scored])
        out["bias"] = float(d.mean())
        if d.size > 1:
            out["bias_ci"] = mean_interval(d)
            out["err_sd"] = float(math.sqrt(d.var(ddof=1) + var[scored].mean()))
        inside = [reps[i]["inside_90"] for i in scored]
        if all(v is not None for v in inside):
            cov = np.array(inside, dtype=float)
            out["coverage_90"] = float(cov.mean())
            if cov.size > 1:
                lo, hi = mean_interval(cov) if cov.std() > 0 else (cov.mean(), cov.mean())
                out["coverage_90_ci"] = [max(0.0, float(lo)), min(1.0, float(hi))]
    return out


RATIO_BAND = 1.5
"""A predicted noise sd within this factor of the reruns' sd counts as right (the issue's ×1.5)."""


def noise_tracking(episodes: list[dict[str, Any]]) -> dict[str, Any] | None:
    """How the model's sd at the executed scoops follows the world's scatter there, over the
    ``episodes`` with a predicted sd > 0 and reruns with a spread (``None`` with fewer than 3):

    - ``n``; ``corr`` the correlation of log predicted sd with log rerun sd (a heteroscedastic
      model that knows which scoops scatter: clearly above 0; a homoscedastic one: about 0,
      its sd varying only with its epistemic part), ``predicted_sd`` and ``scatter_sd`` their
      means (points);
    - from the episodes that log the model's noise sd (its expected noise variance, without the
      epistemic part): ``n_noise``, ``noise_corr`` the same correlation for the noise sd,
      ``noise_sd`` its mean, ``ratio_median`` the median of noise sd / rerun sd and
      ``within_1_5`` the share of episodes with that ratio within ×1.5 (both ``None`` without
      noise sds).
    """
    pairs = [(e["predicted_sd"], e["replays"]["sd"], e.get("noise_sd")) for e in episodes
             if e.get("predicted_sd") and e.get("replays") and e["replays"].get("sd")]
    if len(pairs) < 3:
        return None
    p = 100.0 * np.array([a for a, _, _ in pairs])
    w = 100.0 * np.array([b for _, b, _ in pairs])
    out: dict[str, Any] = {"n": len(pairs), "corr": _log_corr(p, w),
                           "predicted_sd": float(p.mean()), "scatter_sd": float(w.mean()),
                           "n_noise": 0, "noise_corr": None, "noise_sd": None,
                           "ratio_median": None, "within_1_5": None}
    noisy = [(100.0 * c, 100.0 * b) for _, b, c in pairs if c]
    if noisy:
        nz = np.array([c for c, _ in noisy])
        wz = np.array([b for _, b in noisy])
        ratio = nz / wz
        out.update(n_noise=len(noisy), noise_corr=_log_corr(nz, wz) if len(noisy) > 2 else None,
                   noise_sd=float(nz.mean()), ratio_median=float(np.median(ratio)),
                   within_1_5=float(np.mean((ratio >= 1 / RATIO_BAND) & (ratio <= RATIO_BAND))))
    return out


def _log_corr(a: np.ndarray, b: np.ndarray) -> float | None:
    """The correlation of log a with log b; ``None`` where either is constant."""
    la, lb = np.log(a), np.log(b)
    if la.std() == 0 or lb.std() == 0:
        return None
    return float(np.corrcoef(la, lb)[0, 1])
