"""End to end on the simulator with the real service under uvicorn (``bucketfill serve``).

- closed-loop trials complete and hit their targets;
- the service killed mid-trial: the fallback takes over, the arm is stopped, the trial is logged
  degraded (heuristic) or aborted (stop);
- the client killed mid-trial (SIGKILL): the log holds every completed step and reopens cleanly;
- ``bucketfill-edge run`` against the service prints the summary; trials exported from the log
  train a new bundle set; the demo runs end to end at a small size.
"""

from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
from pathlib import Path
from typing import Any

import numpy as np
import pytest

from bucketfill.client.cli import main as edge_main
from bucketfill.client.loop import (
    DigLoop,
    LoopSettings,
    ServiceController,
    TrialPlan,
    make_plans,
)
from bucketfill.client.service_client import ServiceClient, ServiceClientSettings
from bucketfill.client.store import TrialStore
from bucketfill.experiments.demo import serve
from bucketfill.sim.devices import SimDepthCamera, SimRig, SimRobot

pytestmark = pytest.mark.slow

FAST_FAIL = ServiceClientSettings(connect_timeout_s=1.0, read_timeout_s=30.0, deadline_s=30.0,
                                  retries=2, backoff_s=0.05, probe_timeout_s=1.0)


class SimBench:
    """The simulated rig, connected, with a trial log."""

    def __init__(self, log: Path) -> None:
        self.sim = SimRig(seed=0)
        self.robot = SimRobot(rig=self.sim)
        self.camera = SimDepthCamera(rig=self.sim)
        self.robot.connect()
        self.camera.connect()
        self.spec = self.sim.rig_spec()
        self.store = TrialStore(log)

    def reset(self, plan: TrialPlan) -> None:
        self.sim.reset(plan.seed)

    def loop(self, url: str, **kw: Any) -> DigLoop:
        client = ServiceClient(url, settings=FAST_FAIL)
        return DigLoop(self.robot, self.camera, self.store, ServiceController(client), self.spec,
                       prepare_trial=self.reset, settings=LoopSettings(reprobe_s=0.5), **kw)


def test_closed_loop_trials_complete_and_hit_the_targets(service_url: str,
                                                         tmp_path: Path) -> None:
    bench = SimBench(tmp_path / "log.sqlite")
    loop = bench.loop(service_url)
    for target in (0.40, 0.95):
        outs = loop.run(make_plans(bench.spec, target, 3, depth=0.03, seed=1))
        assert [o.status for o in outs] == ["ok"] * 3
        fills = np.array([o.fill_factor for o in outs])
        rmse = float(np.sqrt(np.mean((fills - target) ** 2)))
        # 60 training trials: the control issue measured an RMSE of a few percent; allow 0.12
        assert rmse < 0.12, (target, fills)
        for o in outs:
            row = bench.store.trial(o.trial_id)
            assert row.faults == []
            # the trial row holds the version known at its start (from the previous decision)
            assert row.model_version == ("v0001" if o.trial_id > 1 else None)
            decide = [s for s in bench.store.steps(o.trial_id) if s.kind == "decide"]
            assert len(decide) == o.decisions >= 1
            assert all(s.decision and s.decision["controller"] == "vhgpr"
                       and s.decision["model_version"] == "v0001" for s in decide)
            assert decide[-1].decision["decision"] == "scoop" or decide[-1].decision["spent"]
    # a longer drag for the larger target: the controller uses the drag to fill the bucket
    trials = bench.store.trials()
    mean_drags = [np.mean([len([s for s in bench.store.steps(t.id) if s.kind == "drag"])
                           for t in trials if t.target == tg]) for tg in (0.40, 0.95)]
    assert mean_drags[1] > mean_drags[0]


def _kill_after_first_decision(proc: subprocess.Popen[bytes]) -> Any:
    state = {"killed": False}

    def hook(trial: int, index: int, kind: str) -> None:
        if kind == "decide" and not state["killed"]:
            proc.send_signal(signal.SIGKILL)
            proc.wait()
            state["killed"] = True

    return hook, state


def test_service_killed_mid_trial_heuristic_fallback_stops_arm_and_logs_degraded(
        e2e_model_dir: Path, tmp_path: Path) -> None:
    bench = SimBench(tmp_path / "log.sqlite")
    with serve(e2e_model_dir, timeout_s=120.0) as (url, proc):
        hook, state = _kill_after_first_decision(proc)
        loop = bench.loop(url, fallback="heuristic", on_step=hook)
        # a large target: the first decision is to drag, so the trial goes on after the kill
        out = loop.run_trial(TrialPlan(0.95, 0.03, seed=4))
    assert state["killed"]
    assert out.status == "degraded" and out.controller == "heuristic"
    assert bench.robot.stop_calls >= 1
    row = bench.store.trial(out.trial_id)
    assert row.status == "degraded" and row.fill_factor == pytest.approx(out.fill_factor)
    assert any("service failed" in f and "fallback heuristic" in f for f in row.faults)
    steps = bench.store.steps(out.trial_id)
    decide = [s.decision["controller"] for s in steps if s.kind == "decide" and s.decision]
    assert decide[0] == "vhgpr" and decide[-1] == "heuristic"
    assert [s.kind for s in steps][-2:] == ["scoop", "weigh"]


def test_service_killed_mid_trial_stop_fallback_stops_arm_and_aborts(
        e2e_model_dir: Path, tmp_path: Path) -> None:
    bench = SimBench(tmp_path / "log.sqlite")
    with serve(e2e_model_dir, timeout_s=120.0) as (url, proc):
        hook, state = _kill_after_first_decision(proc)
        loop = bench.loop(url, fallback="stop", on_step=hook)
        outs = loop.run([TrialPlan(0.95, 0.03, seed=4), TrialPlan(0.95, 0.03, seed=5)])
    assert state["killed"]
    assert [o.status for o in outs] == ["aborted"]
    assert bench.robot.stop_calls >= 1
    assert "scoop" not in [m[0] for m in bench.sim.motions]
    row = bench.store.trial(outs[0].trial_id)
    assert row.status == "aborted" and row.fill_factor is None
    assert any("fallback stop" in f for f in row.faults)


def test_client_killed_mid_trial_log_holds_every_completed_step_and_reopens(
        service_url: str, tmp_path: Path) -> None:
    log = tmp_path / "log.sqlite"
    cmd = [sys.executable, "-m", "bucketfill.client.cli", "run", "--service", service_url,
           "--target", "0.95", "--trials", "3", "--log", str(log), "--trace", "--no-progress"]
    proc = subprocess.Popen(cmd, stderr=subprocess.PIPE, stdout=subprocess.DEVNULL,
                            env={**os.environ, "PYTHONUNBUFFERED": "1"})
    traced: list[dict[str, Any]] = []
    assert proc.stderr is not None
    try:
        for line in proc.stderr:
            traced.append(json.loads(line))
            # kill in the middle of the second trial, right after its first drag
            if traced[-1]["trial"] == 2 and traced[-1]["kind"] == "drag":
                proc.send_signal(signal.SIGKILL)
                break
    finally:
        proc.wait(timeout=60)
    assert proc.returncode == -signal.SIGKILL
    assert traced[-1]["trial"] == 2
    with TrialStore(log) as store:
        assert store.integrity_ok()
        logged = {(s.trial_id, s.index, s.kind) for t in store.trials()
                  for s in store.steps(t.id)}
        committed = {(d["trial"], d["step"], d["kind"]) for d in traced}
        assert committed <= logged
        assert len(logged - committed) <= 1  # at most the step in flight
        assert [t.status for t in store.trials()] == ["ok", "running"]
        assert store.close_interrupted() == [2]
        assert store.trial(2).status == "aborted"
    # the log takes new trials after the crash
    with TrialStore(log) as store:
        tid = store.begin_trial(config={}, target=0.5)
        store.end_trial(tid, "aborted")
        assert [t.id for t in store.trials()] == [1, 2, 3]


def test_edge_run_command_against_the_service_prints_the_summary(
        service_url: str, tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    log = tmp_path / "log.sqlite"
    rc = edge_main(["run", "--service", service_url, "--target", "0.65", "--trials", "2",
                    "--log", str(log), "--random-depth", "--depth-range", "0.02", "0.04",
                    "--fallback", "heuristic", "--no-progress", "--model", "e2e"])
    out = capsys.readouterr().out
    assert rc == 0
    assert "target trials" in out and " 0.650      2    2" in out
    with TrialStore(log) as store:
        depths = [t.config["plan"]["depth"] for t in store.trials()]
        assert all(0.02 <= d <= 0.04 for d in depths) and depths[0] != depths[1]


def test_trials_exported_from_the_log_train_a_new_bundle_set(tmp_path: Path) -> None:
    from bucketfill.models.bundleset import ControllerBundle
    from bucketfill.models.training import TrainConfig, train_bundle_set

    log = tmp_path / "log.sqlite"
    assert edge_main(["collect", "--trials", "10", "--seed", "3", "--log", str(log),
                      "--no-progress"]) == 0
    assert edge_main(["export", "--log", str(log), "--out", str(tmp_path / "data")]) == 0
    path = train_bundle_set(tmp_path / "data", tmp_path / "models", name="from-rig",
                            version="v0001",
                            config=TrainConfig(fill_points=10, soil_points=30, seed=0))
    bundle = ControllerBundle.load(path)
    assert bundle.depth_map_shape == (24, 32)
    assert bundle.manifest["training"]["n_trials"] == 10


def test_demo_runs_end_to_end_at_a_small_size(tmp_path: Path) -> None:
    from click.testing import CliRunner

    from bucketfill.experiments.demo import demo

    res = CliRunner().invoke(demo, ["--train-trials", "24", "--fill-points", "24",
                                    "--soil-points", "60", "--episodes", "2", "--targets",
                                    "0.4,0.9", "--workdir", str(tmp_path / "demo"),
                                    "--no-progress"])
    assert res.exit_code == 0, res.output
    assert "vhgpr" in res.output and "heuristic" in res.output
    results = json.loads((tmp_path / "demo" / "demo-results.json").read_text())
    rows = {(r["controller"], r["target"]): r for r in results["rows"]}
    assert set(rows) == {(c, t) for c in ("vhgpr", "heuristic") for t in (0.4, 0.9)}
    assert all(r["n"] == 2 for r in rows.values())
    for r in rows.values():  # every finished trial's scoop rerun in its world (16, default)
        assert r["world_rmse"] is not None and abs(r["world_mean"] - r["mean"]) < 0.1
    assert "world RMSE" in res.output
    assert {"collect", "train", "serve_start", "run_vhgpr", "run_heuristic"} <= set(
        results["timings_s"])


def test_an_unreachable_ur10e_is_one_line_after_the_service_probe(
        service_url: str, tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    from bucketfill.client.backends.replay import save_recording
    from bucketfill.core.devices import CameraIntrinsics

    rec = save_recording(tmp_path / "frames.npz", np.full((4, 6), 0.8, dtype=np.float32),
                         CameraIntrinsics(6, 4, 5.0, 5.0, 2.5, 1.5), np.eye(4))
    rc = edge_main(["run", "--service", service_url, "--target", "0.65", "--log",
                    str(tmp_path / "log.sqlite"), "--robot", "ur10e", "--robot-host",
                    "127.0.0.2", "--camera", "replay", "--replay", str(rec), "--start-pose",
                    "0.1,0.2", "--no-progress"])
    err = [x for x in capsys.readouterr().err.splitlines() if x.strip()]
    assert rc == 2
    assert len(err) == 1 and "ur10e controller 127.0.0.2 not reachable" in err[0]
    with TrialStore(tmp_path / "log.sqlite") as store:
        assert store.trials() == []


def test_an_unknown_model_name_is_one_line_before_anything_moves(
        service_url: str, tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    rc = edge_main(["run", "--service", service_url, "--target", "0.65", "--log",
                    str(tmp_path / "log.sqlite"), "--model", "no-such-model", "--no-progress"])
    err = [x for x in capsys.readouterr().err.splitlines() if x.strip()]
    assert rc == 2
    assert len(err) == 1 and "404" in err[0] and "no-such-model" in err[0]
    assert not (tmp_path / "log.sqlite").exists()
