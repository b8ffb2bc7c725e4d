"""The demo's result table from hand-built trials: RMSE, the prediction scores and the trials
the model saw coming (its 90 % interval of the executed scoop excluding the target)."""

import math

import numpy as np
import pytest

from bucketfill.experiments.demo import DemoResult


def _result():
    fills = {("vhgpr", 0.95): [0.94, 0.78, 0.97], ("heuristic", 0.95): [0.90, 0.99]}
    statuses = {("vhgpr", 0.95): ["ok", "ok", "ok", "aborted"],
                ("heuristic", 0.95): ["ok", "degraded"]}
    # sd 0.02: the 90 % interval is mean ± 0.0329
    predictions = {("vhgpr", 0.95): [(0.95, 0.02**2), (0.82, 0.02**2), (0.94, 0.02**2)],
                   ("heuristic", 0.95): [(0.93, None), (0.95, None)]}
    return DemoResult(fills, statuses, {}, "v1", predictions)


def test_rows_count_the_foreseen_misses_and_score_the_others():
    rows = {r["controller"]: r for r in _result().rows()}
    v = rows["vhgpr"]
    assert v["n"] == 3 and v["aborted"] == 1
    assert v["rmse"] == pytest.approx(math.sqrt((0.01**2 + 0.17**2 + 0.02**2) / 3))
    # 0.82 ± 0.033 excludes 0.95: the one trial the model saw coming
    assert v["foreseen_miss"] == 1
    assert v["rmse_unforeseen"] == pytest.approx(math.sqrt((0.01**2 + 0.02**2) / 2))
    assert v["coverage_90"] == pytest.approx(2 / 3)  # 0.78 lies below 0.82 − 0.033
    h = rows["heuristic"]
    assert h["foreseen_miss"] is None and h["rmse_unforeseen"] is None
    assert h["coverage_90"] is None and h["fallback"] == 1


def test_the_table_prints_the_new_columns():
    table = _result().table()
    head, _, *lines = table.splitlines()
    assert "foreseen" in head and "RMSE oth" in head
    vhgpr = next(line for line in lines if "vhgpr" in line).split()
    assert vhgpr[10] == "1" and vhgpr[11] == "0.016"
    assert "world RMSE" in head and vhgpr[6] == vhgpr[7] == "-"  # no reruns


def test_rows_carry_the_world_expected_rmse_of_the_reruns():
    from bucketfill.experiments.replays import replay_record

    res = _result()
    reruns = [replay_record(np.array(f), 0.95, None) for f in
              ([0.93, 0.97], [0.78, 0.80], [0.95, 0.97])]
    res = DemoResult(res.fills, res.statuses, {}, "v1", res.predictions,
                     world={("vhgpr", 0.95): reruns,
                            ("heuristic", 0.95): reruns[:1]})  # one of two: not scored
    rows = {r["controller"]: r for r in res.rows()}
    v = rows["vhgpr"]
    sq = [(0.02**2 + 0.02**2) / 2, (0.17**2 + 0.15**2) / 2, (0.0 + 0.02**2) / 2]
    assert v["world_rmse"] == pytest.approx(math.sqrt(sum(sq) / 3))
    assert v["world_mean"] == pytest.approx((0.95 + 0.79 + 0.96) / 3)
    assert rows["heuristic"]["world_rmse"] is None
    line = next(ln for ln in res.table().splitlines() if "vhgpr" in ln).split()
    assert line[6] == f"{v['world_mean']:.3f}" and line[7] == f"{v['world_rmse']:.3f}"
