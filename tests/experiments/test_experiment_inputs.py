"""Bad settings and bad command lines of ``bucketfill experiment`` are refused clearly."""

from __future__ import annotations

import pytest

from bucketfill.cli import main
from bucketfill.core.errors import InputError
from bucketfill.experiments.settings import (
    ClosedLoopSettings,
    CostTraceSettings,
    LearningCurveSettings,
    StatsSettings,
    target_key,
)


def test_target_keys_are_rounded_percent() -> None:
    assert [target_key(t) for t in (0.40, 0.65, 0.95)] == ["40", "65", "95"]


@pytest.mark.parametrize(("kwargs", "field"), [
    ({"episodes": 0}, "episodes"),
    ({"targets": (0.4, 0.401)}, "targets"),
    ({"targets": (1.7,)}, "targets"),
    ({"depth_range": (0.05, 0.01)}, "depth_range"),
    ({"controllers": ("vhgpr", "oracle")}, "controllers"),
    ({"samples": 0}, "samples"),
])
def test_closed_loop_settings_refuse_bad_values(kwargs, field) -> None:
    with pytest.raises(InputError) as err:
        ClosedLoopSettings(**kwargs)
    assert err.value.field == field


def test_learning_curve_sizes_must_be_at_least_four() -> None:
    with pytest.raises(InputError, match="fill_sizes"):
        LearningCurveSettings(fill_sizes=(2, 10))


def test_learning_curve_sizes_are_sorted_and_unique() -> None:
    assert LearningCurveSettings(soil_sizes=(50, 20, 50)).soil_sizes == (20, 50)


def test_cost_trace_needs_two_replays() -> None:
    with pytest.raises(InputError, match="replays"):
        CostTraceSettings(replays=1)


def test_stats_level_must_be_a_probability() -> None:
    with pytest.raises(InputError, match="level"):
        StatsSettings(level=1.5)


def test_cli_refuses_unparsable_targets(tmp_path, capsys) -> None:
    out = tmp_path / "r"
    code = main(["experiment", "closed-loop", "--out", str(out), "--targets", "forty"])
    assert code == 2
    assert "--targets must be comma-separated numbers" in capsys.readouterr().err
    assert not out.exists()


def test_cli_refuses_an_inverted_depth_range(tmp_path, capsys) -> None:
    code = main(["experiment", "closed-loop", "--out", str(tmp_path / "r"),
                 "--depth-range", "0.05,0.01"])
    assert code == 2
    assert "depth_range" in capsys.readouterr().err


def test_cli_refuses_a_file_as_report_folder(tmp_path, capsys) -> None:
    f = tmp_path / "file"
    f.write_text("keep me")
    code = main(["experiment", "heteroscedasticity", "--out", str(f), "--repeats", "2"])
    assert code == 2
    assert "not a folder" in capsys.readouterr().err
    assert f.read_text() == "keep me"


def test_cli_refuses_a_data_folder_without_trials(tmp_path, capsys) -> None:
    empty = tmp_path / "empty"
    empty.mkdir()
    code = main(["experiment", "learning-curves", "--out", str(tmp_path / "r"),
                 "--data", str(empty)])
    assert code == 2
    assert "--data" in capsys.readouterr().err


def test_cli_refuses_a_bundle_root_without_bundles(tmp_path, capsys) -> None:
    root = tmp_path / "none"
    root.mkdir()
    code = main(["experiment", "cost-trace", "--out", str(tmp_path / "r"),
                 "--bundles", str(root)])
    assert code == 2
    assert "no bundle set named 'vhgpr'" in capsys.readouterr().err
