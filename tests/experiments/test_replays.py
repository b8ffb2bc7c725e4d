"""World-expected scores: reruns of an executed scoop in its own world, and their summaries."""

import math

import numpy as np
import pytest

from bucketfill.cli import main
from bucketfill.core.errors import InputError
from bucketfill.core.exploration import fill_factor_of
from bucketfill.core.geometry import scoop_trajectory
from bucketfill.experiments.closed_loop import depth_bins
from bucketfill.experiments.replays import (
    ReplayingSimRobot,
    noise_tracking,
    replay_record,
    world_scores,
)
from bucketfill.experiments.settings import ClosedLoopSettings
from bucketfill.experiments.stats import paired_difference, paired_rmse_difference
from bucketfill.sim.devices import SimRig


def _scooped_robot(seed: int = 3) -> tuple[ReplayingSimRobot, float]:
    rig = SimRig(seed=seed)
    robot = ReplayingSimRobot(rig=rig)
    robot.connect()
    robot.tare()
    robot.penetrate(0.03)
    for _ in range(3):
        robot.drag(0.03)
    pose = robot.bucket_pose()
    robot.scoop(scoop_trajectory(np.array([0.015, 0.045, 0.03]), (pose.x, pose.z), pose.theta,
                                 rig.params.theta_end), 3.0)
    return robot, fill_factor_of(robot.weigh(), rig.rig_spec())


def test_reruns_with_the_worlds_own_streams_reproduce_the_realised_fill_exactly() -> None:
    robot, realised = _scooped_robot()
    again = robot.replay(3, key=11, own_streams=True)
    assert again is not None
    assert again.tolist() == [realised] * 3  # the copy is the world just before the scoop


def test_reruns_draw_their_own_streams_reproducibly_around_the_realised_fill() -> None:
    robot, realised = _scooped_robot()
    a, b = robot.replay(12, key=11), robot.replay(12, key=11)
    other = robot.replay(12, key=12)
    assert a is not None and b is not None and other is not None
    assert a.tolist() == b.tolist()  # seeded by (key, rerun)
    assert a.tolist() != other.tolist()
    assert len(set(a.tolist())) == 12  # every rerun scatters on its own
    assert 0.3 < realised < 1.3
    assert abs(a.mean() - realised) < 0.08  # the same state: a few points of scatter
    assert 0.001 < a.std() < 0.08


def test_no_rerun_before_a_scoop_or_after_forget() -> None:
    robot, _ = _scooped_robot()
    robot.forget()
    assert robot.replay(4, key=1) is None
    assert ReplayingSimRobot(rig=SimRig(seed=1)).replay(4, key=1) is None


def test_replay_record_summarises_the_reruns_against_target_and_interval() -> None:
    r = replay_record(np.array([0.90, 0.94, 0.98]), 0.95, [0.92, 1.0])
    assert r["n"] == 3 and r["mean"] == pytest.approx(0.94)
    assert r["sd"] == pytest.approx(0.04)
    assert r["mse"] == pytest.approx((0.05**2 + 0.01**2 + 0.03**2) / 3)
    assert r["inside_90"] == pytest.approx(2 / 3)
    assert replay_record(np.array([0.5, 0.5]), 0.4, None)["inside_90"] is None


def _ep(pred, reruns, target=0.95, interval=None, depth=0.02, fill=0.9):
    rec = replay_record(np.asarray(reruns), target, interval) if reruns is not None else None
    return {"predicted_fill": pred, "fill": fill, "target": target, "depth": depth,
            "interval_90": interval, "replays": rec}


def test_world_scores_from_known_reruns() -> None:
    eps = [_ep(0.95, [0.93, 0.97], interval=[0.9, 1.0]),   # world mean 0.95, sd 2.83 points
           _ep(0.95, [0.90, 0.92], interval=[0.91, 1.0]),  # world mean 0.91: model +4 points
           _ep(0.95, None)]                                # not replayed: left out
    w = world_scores(eps)
    assert w is not None
    assert w["n"] == 2 and w["replays"] == 2
    assert w["mean"] == pytest.approx(93.0)
    sq = [(4 + 4) / 2, (25 + 9) / 2]  # points² to the target per episode
    assert w["rmse"] == pytest.approx(math.sqrt(sum(sq) / 2))
    var = [8.0, 2.0]  # rerun variances (n − 1), points²
    assert w["scatter_sd"] == pytest.approx(math.sqrt(5.0))
    assert w["bias"] == pytest.approx(2.0)  # predicted − world mean: 0 and +4
    assert w["err_sd"] == pytest.approx(math.sqrt(8.0 + sum(var) / 2))  # var(0, 4) = 8
    lo, hi = w["bias_ci"]
    assert lo < 2.0 < hi
    assert w["coverage_90"] == pytest.approx((1.0 + 0.5) / 2)
    assert 0.0 <= w["coverage_90_ci"][0] <= 0.75 <= w["coverage_90_ci"][1] <= 1.0


def test_world_scores_without_model_or_reruns() -> None:
    assert world_scores([_ep(0.95, None), _ep(0.95, None)]) is None
    w = world_scores([_ep(None, [0.40, 0.42], target=0.4)])  # a model that logs no prediction
    assert w is not None and w["rmse"] == pytest.approx(math.sqrt((0 + 4) / 2))
    assert w["bias"] is None and w["err_sd"] is None and w["coverage_90"] is None


def _sd_ep(pred_sd, scatter):
    return {"predicted_sd": pred_sd, "replays": {"sd": scatter}, "fill": 0.5}


def test_noise_tracking_correlates_predicted_sd_with_the_rerun_scatter() -> None:
    knows = [_sd_ep(0.01, 0.008), _sd_ep(0.02, 0.017), _sd_ep(0.04, 0.03),
             _sd_ep(0.03, 0.025)]
    nt = noise_tracking(knows)
    assert nt is not None and nt["n"] == 4 and nt["corr"] > 0.95
    assert nt["predicted_sd"] == pytest.approx(2.5) and nt["scatter_sd"] == pytest.approx(2.0)
    backwards = [_sd_ep(0.01, 0.03), _sd_ep(0.02, 0.02), _sd_ep(0.04, 0.01)]
    assert noise_tracking(backwards)["corr"] < -0.95
    flat = [_sd_ep(0.02, 0.01), _sd_ep(0.02, 0.03), _sd_ep(0.02, 0.02)]
    assert noise_tracking(flat)["corr"] is None  # a constant sd correlates with nothing
    # too few episodes with both numbers (no reruns, no sd, a zero sd): no figure
    assert noise_tracking([_sd_ep(0.02, 0.01), _sd_ep(None, 0.02), _sd_ep(0.0, 0.02),
                           {"predicted_sd": 0.02, "replays": None}]) is None


def test_noise_tracking_compares_the_noise_sd_with_the_rerun_scatter() -> None:
    eps = [_sd_ep(0.02, 0.010), _sd_ep(0.03, 0.020), _sd_ep(0.04, 0.030), _sd_ep(0.05, 0.020)]
    for e, noise in zip(eps, (0.012, 0.018, 0.050, 0.021), strict=True):
        e["noise_sd"] = noise  # ratios 1.2, 0.9, 1.67, 1.05
    nt = noise_tracking(eps)
    assert nt is not None and nt["n_noise"] == 4
    assert nt["noise_sd"] == pytest.approx(2.525)
    assert nt["ratio_median"] == pytest.approx((1.05 + 1.2) / 2)
    assert nt["within_1_5"] == pytest.approx(0.75)  # 1.67 lies outside ×1.5
    assert nt["noise_corr"] > 0.5
    plain = noise_tracking([_sd_ep(0.02, 0.01), _sd_ep(0.03, 0.02), _sd_ep(0.04, 0.03)])
    assert plain is not None and plain["n_noise"] == 0 and plain["within_1_5"] is None


def test_depth_bins_carry_the_bias_against_the_world_mean() -> None:
    eps = [_ep(0.95, [0.93, 0.97], depth=0.006, fill=0.90),  # realised +5, world 0
           _ep(0.95, [0.90, 0.92], depth=0.007, fill=0.99),  # realised −4, world +4
           _ep(0.95, None, depth=0.049, fill=0.95)]
    bins = depth_bins(eps, (0.005, 0.05))
    assert bins[0]["bias"] == pytest.approx(0.5) and bins[0]["world_bias"] == pytest.approx(2.0)
    assert bins[4]["bias"] == pytest.approx(0.0) and bins[4]["world_bias"] is None
    assert bins[2]["world_bias"] is None and bins[2]["n"] == 0


def test_paired_rmse_difference_of_squared_errors_matches_the_paired_fills() -> None:
    a, b = [0.41, 0.38, 0.40], [0.45, 0.40, 0.33]
    by_fills = paired_difference(a, b, 0.40)
    sq = paired_rmse_difference([(100 * (x - 0.40)) ** 2 for x in a],
                                [(100 * (x - 0.40)) ** 2 for x in b])
    assert sq["rmse_diff"] == pytest.approx(by_fills["rmse_diff"])
    assert sq["rmse_diff"] == pytest.approx(math.sqrt(5 / 3) - math.sqrt(74 / 3))
    assert sq["ci"] == pytest.approx(by_fills["ci"])
    with pytest.raises(InputError, match="squared errors must be >= 0"):
        paired_rmse_difference([1.0, -1.0], [1.0, 1.0])
    with pytest.raises(InputError, match="same non-zero length"):
        paired_rmse_difference([1.0], [1.0, 2.0])


@pytest.mark.parametrize("bad", [1, -1, True, 2.5])
def test_replays_setting_refuses_bad_values(bad) -> None:
    with pytest.raises(InputError) as err:
        ClosedLoopSettings(replays=bad)
    assert err.value.field == "replays"
    assert ClosedLoopSettings(replays=0).replays == 0
    assert ClosedLoopSettings().replays == 16


def test_closed_loop_cli_refuses_a_single_replay(tmp_path, capsys) -> None:
    code = main(["experiment", "closed-loop", "--out", str(tmp_path / "o"), "--replays", "1"])
    assert code != 0
    assert "replays must be 0 (none) or at least 2" in capsys.readouterr().err
    assert not (tmp_path / "o" / "closed_loop.json").exists()
