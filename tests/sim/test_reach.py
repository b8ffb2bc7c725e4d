"""The world's reach per penetration depth (``bucketfill sim reach``)."""

import json

import numpy as np
import pytest

from bucketfill.cli import main
from bucketfill.core.errors import InputError
from bucketfill.sim.params import WorldParams
from bucketfill.sim.reach import DepthReach, reach, reach_table, scoop_grid

QUICK = {"worlds": 1, "replays": 1, "grid": 2}


@pytest.fixture(scope="module")
def shallow_and_deep() -> list[DepthReach]:
    return reach([0.005, 0.03], **QUICK)


def test_a_shallow_stroke_cannot_reach_a_high_fill_and_a_deep_one_can(shallow_and_deep):
    shallow, deep = shallow_and_deep
    p = WorldParams()
    steps = round(p.stroke / p.drag_step)
    assert shallow.by_steps.shape == deep.by_steps.shape == (1, steps + 1)
    # at 5 mm the whole stroke gathers too little for 0.95; the best is after the last drag
    assert shallow.best[0] < 0.85 and not shallow.reaches(0.95)
    assert shallow.best_steps[0] == steps and shallow.first_steps(0.95) is None
    # the fill grows along a shallow drag (more soil in the bucket before the scoop)
    assert shallow.by_steps[0, -1] > shallow.by_steps[0, 0] + 0.1
    assert deep.reaches(0.95) and deep.best[0] > 1.0
    assert deep.first_steps(0.40) == 0
    assert shallow.best[0] == pytest.approx(shallow.by_steps[0].max())
    box = p.scoop_box_array
    assert np.all(shallow.best_action >= box[:, 0]) and np.all(shallow.best_action <= box[:, 1])


def test_reach_is_reproducible_for_a_seed(shallow_and_deep):
    again = reach([0.005], **QUICK)[0]
    np.testing.assert_array_equal(again.by_steps, shallow_and_deep[0].by_steps)


def test_first_steps_and_the_table_of_a_known_reach():
    r = DepthReach(depth=0.01, by_steps=np.array([[0.5, 0.7, 0.9], [0.6, 0.8, 1.0]]),
                   best=np.array([0.9, 1.0]), best_steps=np.array([2, 2]),
                   best_action=np.zeros((2, 3)))
    # world means per step 0.55, 0.75, 0.95
    assert r.first_steps(0.5) == 0 and r.first_steps(0.75) == 1
    assert r.first_steps(0.95) == 2 and r.first_steps(0.96) is None
    assert r.reaches(0.9) and not r.reaches(0.95)
    table = reach_table([r], targets=(0.75, 0.96))
    assert table.splitlines()[1].split() == ["10.0", "0.950", "[0.900,", "1.000]", "2/2", "1",
                                             "-"]
    assert r.to_dict()["mean_by_steps"] == pytest.approx([0.55, 0.75, 0.95])


def test_the_grid_holds_the_box_corners():
    g = scoop_grid(np.array([[0.0, 0.03], [0.0, 0.06], [0.0, 0.06]]), 3)
    assert g.shape == (27, 3)
    assert [0.03, 0.06, 0.06] in g.tolist() and [0.0, 0.0, 0.0] in g.tolist()


@pytest.mark.parametrize(("args", "kw", "field"), [
    ([0.001], {}, "depth"), ([float("nan")], {}, "depth"), ([], {}, "depth"),
    ("0.01", {}, "depths"), ([None], {}, "depths"),
    ([0.01], {"worlds": 0}, "worlds"), ([0.01], {"replays": 1.5}, "replays"),
    ([0.01], {"grid": 1}, "grid"), ([0.01], {"seed": -1}, "seed")])
def test_reach_refuses_bad_input(args, kw, field):
    with pytest.raises(InputError, match=field):
        reach(args, **kw)


def test_the_command_prints_the_table_and_writes_json(tmp_path, capsys):
    out = tmp_path / "reach.json"
    assert main(["sim", "reach", "--depths", "0.005", "--worlds", "1", "--replays", "1",
                 "--grid", "2", "--targets", "0.4,0.95", "--json", str(out)]) == 0
    printed = capsys.readouterr().out
    assert "0.95 at" in printed and printed.splitlines()[1].split()[-1] == "-"
    doc = json.loads(out.read_text())
    assert doc["worlds"] == 1 and doc["depths"][0]["depth"] == 0.005
    assert doc["depths"][0]["reach_max"] < 0.85
    assert main(["sim", "reach", "--depths", "0.5"]) != 0
