"""The one decision record of every controller."""

import math

import pytest

from bucketfill.core.decision import KEYS, decision_log, drag_option


def test_a_record_has_every_key_and_none_where_a_controller_has_no_value():
    log = decision_log(controller="heuristic", decision="drag", action=[0.01, 0.02, 0.0],
                       predicted_fill=0.4, predicted_var=None, scoop_cost=0.01,
                       drag_options=[drag_option(0.03, 0.002)], latency_s=0.5)
    assert set(KEYS) <= set(log) and log["latency_s"] == 0.5
    assert log["predicted_var"] is None and log["model_version"] is None
    assert log["drag_options"] == [{"length": 0.03, "cost": 0.002, "stderr": None,
                                    "ess": None}]


def test_non_finite_numbers_are_logged_as_none():
    log = decision_log(controller="vhgpr", decision="scoop", action=[0, 0, 0],
                       predicted_fill=math.nan, predicted_var=math.inf, scoop_cost=None,
                       drag_options=[drag_option(0.03, math.inf, math.nan, 3.0)])
    assert log["predicted_fill"] is None and log["predicted_var"] is None
    assert log["drag_options"][0]["cost"] is None and log["drag_options"][0]["ess"] == 3.0


def test_a_record_refuses_an_unknown_decision_and_a_malformed_drag_option():
    with pytest.raises(ValueError, match="decision"):
        decision_log(controller="x", decision="wait", action=[0, 0, 0], predicted_fill=None,
                     predicted_var=None, scoop_cost=None)
    with pytest.raises(ValueError, match="drag option"):
        decision_log(controller="x", decision="drag", action=[0, 0, 0], predicted_fill=None,
                     predicted_var=None, scoop_cost=None, drag_options=[{"length": 0.03}])


def test_the_target_limit_is_defined_once_and_every_part_applies_it():
    from bucketfill.client.loop import TrialPlan
    from bucketfill.core.errors import InputError
    from bucketfill.core.limits import MAX_TARGET_FILL, check_target

    assert check_target(MAX_TARGET_FILL) == MAX_TARGET_FILL
    for bad in (0.0, MAX_TARGET_FILL + 1e-9, math.nan, True, "high"):
        with pytest.raises(InputError):
            check_target(bad)
    with pytest.raises(InputError, match=f"{MAX_TARGET_FILL:g}"):
        TrialPlan(target=MAX_TARGET_FILL + 0.1, depth=0.03)
