"""``bucketfill-edge``: bad configuration is one line and a non-zero exit with nothing moved;
collect and export write the trial data set."""

from __future__ import annotations

import http.server
import json
import socket
import sqlite3
import subprocess
import sys
import threading
from collections.abc import Iterator
from pathlib import Path

import numpy as np
import pytest

from bucketfill.client.cli import main
from bucketfill.client.store import TrialStore
from bucketfill.core.trials import TrialDataset
from bucketfill.sim import devices as sim_backend


def _closed_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return int(s.getsockname()[1])


@pytest.fixture()
def connects(monkeypatch: pytest.MonkeyPatch) -> list[str]:
    """Records every connect of a sim robot (the arm can only move once connected)."""
    calls: list[str] = []
    original = sim_backend.SimRobot.connect

    def connect(self: sim_backend.SimRobot) -> None:
        calls.append("connect")
        original(self)

    monkeypatch.setattr(sim_backend.SimRobot, "connect", connect)
    return calls


def _run(args: list[str], capsys: pytest.CaptureFixture[str]) -> tuple[int, list[str]]:
    rc = main(args)
    err = [line for line in capsys.readouterr().err.splitlines() if line.strip()]
    return rc, err


BAD = {
    "unknown robot": (["--robot", "ur5"], "unknown robot backend 'ur5'"),
    "unknown camera": (["--camera", "kinect"], "unknown camera backend 'kinect'"),
    "malformed url": (["--service", "htp:/localhost"], "malformed service URL"),
    "url without host": (["--service", "http://:8000"], "no host"),
    "url with credentials": (["--service", "http://edge:pw@127.0.0.1:8000"],
                             "must not carry credentials"),
    "unreachable host": (["--service", "CLOSED", "--wait-ready", "0"], "unreachable"),
    "target above range": (["--target", "1.7"], "target fill factor"),
    "target zero": (["--target", "0"], "target fill factor"),
    "percent target": (["--target", "65"], "target fill factor"),
    "mixed sim and real": (["--camera", "realsense"], "go together"),
    "bad fallback": (["--fallback", "pray"], "--fallback"),
    "ur10e without host": (["--robot", "ur10e", "--camera", "realsense"], "--robot-host"),
}


@pytest.mark.parametrize("case", sorted(BAD))
def test_bad_configuration_is_one_line_non_zero_exit_nothing_moved(
        case: str, tmp_path: Path, connects: list[str],
        capsys: pytest.CaptureFixture[str]) -> None:
    extra, expected = BAD[case]
    args = {"--service": f"http://127.0.0.1:{_closed_port()}", "--target": "0.65",
            "--log": str(tmp_path / "log.sqlite"), "--trials": "2"}
    flags: list[str] = []
    for k, v in zip(extra[::2], extra[1::2], strict=True):
        if k in args:
            args[k] = v if v != "CLOSED" else args[k]
        else:
            flags += [k, v]
    argv = ["run", *[x for kv in args.items() for x in kv], *flags, "--no-progress"]
    rc, err = _run(argv, capsys)
    assert rc == 2
    assert len(err) == 1 and err[0].startswith("error") and expected in err[0]
    assert connects == []
    assert not (tmp_path / "log.sqlite").exists()


def test_a_missing_option_is_one_usage_line(tmp_path: Path,
                                            capsys: pytest.CaptureFixture[str]) -> None:
    rc, err = _run(["run", "--service", "http://127.0.0.1:1", "--log",
                    str(tmp_path / "l.sqlite")], capsys)
    assert rc == 2 and len(err) == 1 and "--target" in err[0]


def test_the_installed_entry_point_reports_an_unreachable_service_in_one_line(
        tmp_path: Path) -> None:
    log = tmp_path / "log.sqlite"
    proc = subprocess.run(
        [sys.executable, "-m", "bucketfill.client.cli", "run", "--service",
         f"http://127.0.0.1:{_closed_port()}", "--target", "0.65", "--log", str(log),
         "--wait-ready", "0"],
        capture_output=True, text=True, timeout=120)
    assert proc.returncode == 2
    lines = [x for x in proc.stderr.splitlines() if x.strip()]
    assert len(lines) == 1 and "unreachable" in lines[0]
    assert not log.exists() and proc.stdout == ""


def test_collect_writes_the_log_and_the_data_set(tmp_path: Path,
                                                 capsys: pytest.CaptureFixture[str]) -> None:
    log, out = tmp_path / "log.sqlite", tmp_path / "data"
    rc = main(["collect", "--trials", "3", "--seed", "4", "--log", str(log), "--out", str(out),
               "--max-steps", "3", "--no-progress"])
    assert rc == 0
    assert "3 trials collected, 3 written" in capsys.readouterr().out
    ds = TrialDataset(out)
    assert len(ds) == 3 and all(r.n_steps <= 3 for r in ds)
    with TrialStore(log) as store:
        assert [t.status for t in store.trials()] == ["ok"] * 3
        assert [t.id for t in store.trials()] == [r.trial_id for r in ds]


def test_edge_collect_on_the_sim_rig_runs_the_trials_of_sim_collect(
        tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    # one exploration procedure: the same seeds, depths, drag steps and actions; the fills differ
    # only by the weighing (the sim arm of the dig loop averages 20 readings, sim collect one)
    from bucketfill.sim.collector import CollectSettings, collect

    out = tmp_path / "edge"
    rc = main(["collect", "--trials", "4", "--seed", "6", "--out", str(out), "--max-steps", "3",
               "--no-progress"])
    assert rc == 0, capsys.readouterr().err
    collect(tmp_path / "sim", 4, seed=6, settings=CollectSettings(max_steps=3), progress=False)
    edge, sim = list(TrialDataset(out)), list(TrialDataset(tmp_path / "sim"))
    assert TrialDataset(out).manifest == TrialDataset(tmp_path / "sim").manifest
    assert [r.seed for r in edge] == [r.seed for r in sim]
    assert [r.drag_depth for r in edge] == [r.drag_depth for r in sim]
    assert [r.n_steps for r in edge] == [r.n_steps for r in sim]
    for a, b in zip(edge, sim, strict=True):
        assert a.u.tolist() == b.u.tolist()
        assert a.fill_factor == pytest.approx(b.fill_factor, abs=0.02)
        np.testing.assert_allclose(a.maps, b.maps, atol=1e-6)  # the log keeps float32 maps


def test_edge_collect_refuses_a_depth_range_outside_the_rig_before_anything_moves(
        tmp_path: Path, connects: list[str], capsys: pytest.CaptureFixture[str]) -> None:
    rc = main(["collect", "--trials", "2", "--out", str(tmp_path / "d"), "--depth-range",
               "0.01", "0.2", "--no-progress"])
    err = capsys.readouterr().err
    assert rc == 2 and "depth_range" in err and "allowed penetration depths" in err
    assert len(err.strip().splitlines()) == 1
    assert connects == [] and not (tmp_path / "d").exists()


def test_export_command_writes_a_data_set_from_a_log(tmp_path: Path,
                                                     capsys: pytest.CaptureFixture[str]) -> None:
    log = tmp_path / "log.sqlite"
    assert main(["collect", "--trials", "2", "--log", str(log), "--max-steps", "2",
                 "--no-progress"]) == 0
    capsys.readouterr()
    assert main(["export", "--log", str(log), "--out", str(tmp_path / "ds")]) == 0
    assert "2 trials written" in capsys.readouterr().out
    assert len(TrialDataset(tmp_path / "ds")) == 2


def test_export_of_a_missing_log_is_one_line_and_creates_nothing(
        tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    rc, err = _run(["export", "--log", str(tmp_path / "none.sqlite"), "--out",
                    str(tmp_path / "ds")], capsys)
    assert rc == 2 and len(err) == 1 and "does not exist" in err[0]
    assert not (tmp_path / "none.sqlite").exists() and not (tmp_path / "ds").exists()


def test_collect_needs_a_log_or_an_output(capsys: pytest.CaptureFixture[str]) -> None:
    rc, err = _run(["collect", "--trials", "1"], capsys)
    assert rc == 2 and len(err) == 1 and "--out" in err[0]


# --------------------------------------------------------------------------------------------
# Settings the service or the loop would refuse mid-trial are refused before anything moves


def _model_info(**over: object) -> dict[str, object]:
    info: dict[str, object] = {
        "name": "excavator", "version": "v0001", "drag_step": 0.03, "depth_map_shape": [24, 32],
        "limits": {"max_batch": 256, "max_samples": 256, "max_drag_options": 64,
                   "max_trajectory_points": 1000}}
    info.update(over)
    return info


@pytest.fixture()
def stub_service() -> Iterator[tuple[str, dict[str, object], list[str]]]:
    """A service that is ready and lists one model (``info``, editable); it records the paths
    asked and answers 500 to any control request (none may come)."""
    info = _model_info()
    paths: list[str] = []

    class Handler(http.server.BaseHTTPRequestHandler):
        def log_message(self, *args: object) -> None:
            pass

        def _send(self, status: int, body: object) -> None:
            raw = json.dumps(body).encode()
            self.send_response(status)
            self.send_header("Content-Type", "application/json")
            self.send_header("Content-Length", str(len(raw)))
            self.end_headers()
            self.wfile.write(raw)

        def do_GET(self) -> None:
            paths.append(self.path)
            if self.path == "/readyz":
                self._send(200, {"status": "ready", "models": []})
            elif self.path == "/v1/models":
                self._send(200, {"models": [info]})
            elif self.path == f"/v1/models/{info['name']}":
                self._send(200, info)
            else:
                self._send(404, {"error": {"code": "not_found", "message": "no", "field": None}})

        def do_POST(self) -> None:
            paths.append(self.path)
            self._send(500, {"error": {"code": "internal_error", "message": "unexpected",
                                       "field": None}})

    server = http.server.ThreadingHTTPServer(("127.0.0.1", 0), Handler)
    thread = threading.Thread(target=server.serve_forever, daemon=True)
    thread.start()
    try:
        yield f"http://127.0.0.1:{server.server_address[1]}", info, paths
    finally:
        server.shutdown()
        server.server_close()


def _run_against(url: str, tmp_path: Path, extra: list[str],
                 capsys: pytest.CaptureFixture[str]) -> tuple[int, list[str]]:
    return _run(["run", "--service", url, "--target", "0.65", "--log",
                 str(tmp_path / "log.sqlite"), "--trials", "2", "--no-progress", *extra], capsys)


@pytest.mark.parametrize("samples", ["-5", "0"])
def test_samples_below_one_are_refused_before_the_service_is_asked(
        samples: str, tmp_path: Path, connects: list[str],
        stub_service: tuple[str, dict[str, object], list[str]],
        capsys: pytest.CaptureFixture[str]) -> None:
    url, _, paths = stub_service
    rc, err = _run_against(url, tmp_path, ["--samples", samples], capsys)
    assert (rc, len(err)) == (2, 1)
    assert err[0] == f"error (samples): --samples must be an integer >= 1, got {samples}"
    assert connects == [] and paths == [] and not (tmp_path / "log.sqlite").exists()


def test_samples_over_the_service_limit_are_refused_before_anything_moves(
        tmp_path: Path, connects: list[str],
        stub_service: tuple[str, dict[str, object], list[str]],
        capsys: pytest.CaptureFixture[str]) -> None:
    url, _, paths = stub_service
    rc, err = _run_against(url, tmp_path, ["--samples", "100000"], capsys)
    assert (rc, len(err)) == (2, 1)
    assert err[0] == ("error (samples): --samples 100000 is over the service's limit of 256 "
                      "importance samples")
    assert connects == [] and not (tmp_path / "log.sqlite").exists()
    assert paths == ["/readyz", "/v1/models"]


def test_samples_within_the_limit_of_a_named_model_pass_the_start_up_check(
        tmp_path: Path, connects: list[str],
        stub_service: tuple[str, dict[str, object], list[str]],
        capsys: pytest.CaptureFixture[str]) -> None:
    # the check passes, the arm connects, and the stub's 500 to the first decision ends the
    # trial (fallback stop): the settings were not what stopped it
    url, _, paths = stub_service
    rc, _ = _run_against(url, tmp_path, ["--samples", "256", "--model", "excavator",
                                         "--trials", "1"], capsys)
    assert rc == 1 and connects == ["connect"]
    assert paths[:3] == ["/readyz", "/v1/models/excavator", "/v1/decide-transition"]


def test_a_stroke_with_more_drag_options_than_the_service_takes_is_refused(
        tmp_path: Path, connects: list[str],
        stub_service: tuple[str, dict[str, object], list[str]],
        capsys: pytest.CaptureFixture[str]) -> None:
    url, info, _ = stub_service
    info["drag_step"] = 0.001  # a stroke of many hundred steps against at most 64
    rc, err = _run_against(url, tmp_path, [], capsys)
    assert (rc, len(err)) == (2, 1)
    assert err[0].startswith("error (stroke): the rig's stroke ")
    assert "the service takes at most 64" in err[0]
    assert connects == [] and not (tmp_path / "log.sqlite").exists()


def test_a_model_of_another_depth_map_shape_is_refused_before_anything_moves(
        tmp_path: Path, connects: list[str],
        stub_service: tuple[str, dict[str, object], list[str]],
        capsys: pytest.CaptureFixture[str]) -> None:
    url, info, _ = stub_service
    info["depth_map_shape"] = [16, 16]
    rc, err = _run_against(url, tmp_path, [], capsys)
    assert (rc, len(err)) == (2, 1)
    assert err[0] == ("error (depth_map): the rig's depth maps are 24×32 cells, model excavator "
                      "takes 16×16")
    assert connects == [] and not (tmp_path / "log.sqlite").exists()


# --------------------------------------------------------------------------------------------
# One writer per log; damaged logs; one line instead of a traceback


def _collected(tmp_path: Path, trials: int = 3) -> Path:
    log = tmp_path / "log.sqlite"
    assert main(["collect", "--trials", str(trials), "--log", str(log), "--max-steps", "2",
                 "--no-progress"]) == 0
    return log


def test_a_second_run_on_a_log_in_use_is_refused_and_the_live_trial_is_untouched(
        tmp_path: Path, connects: list[str],
        stub_service: tuple[str, dict[str, object], list[str]],
        capsys: pytest.CaptureFixture[str]) -> None:
    url, _, paths = stub_service
    log = tmp_path / "log.sqlite"
    with TrialStore(log) as first:
        live = first.begin_trial(config={"robot": "sim"}, target=0.65)
        rc, err = _run_against(url, tmp_path, [], capsys)
        assert (rc, len(err)) == (2, 1)
        assert err[0].startswith(f"error (log): trial log {log} is in use by another client")
        assert connects == [] and "/v1/decide-transition" not in paths
        assert first.trial(live).status == "running"
        first.add_step(live, "observe")  # the first client goes on writing


def test_export_works_while_a_writer_holds_the_log(tmp_path: Path,
                                                   capsys: pytest.CaptureFixture[str]) -> None:
    log = _collected(tmp_path, trials=2)
    capsys.readouterr()
    with TrialStore(log) as writer:
        writer.begin_trial(config={}, target=0.65)
        assert main(["export", "--log", str(log), "--out", str(tmp_path / "ds")]) == 0
    assert "2 trials written" in capsys.readouterr().out
    assert len(TrialDataset(tmp_path / "ds")) == 2


def _damage_depth_map(log: Path, trial_id: int) -> np.ndarray:
    """Change bytes of one depth map of ``trial_id`` in the file itself (not through SQLite);
    return the map as it was."""
    db = sqlite3.connect(log)
    blob = db.execute("SELECT depth_map FROM steps WHERE trial_id=? AND kind='observe' "
                      "ORDER BY idx", (trial_id,)).fetchone()[0]
    db.close()
    raw = bytearray(log.read_bytes())
    at = raw.find(blob)
    assert at > 0 and raw.find(blob, at + 1) < 0
    raw[at + 100:at + 1600] = bytes(1500)
    log.write_bytes(bytes(raw))
    return np.frombuffer(blob, dtype="<f4")


def test_export_skips_a_trial_with_damaged_bytes_exports_the_rest_and_exits_3(
        tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    log = _collected(tmp_path)
    _damage_depth_map(log, 2)
    capsys.readouterr()
    rc, err = _run(["export", "--log", str(log), "--out", str(tmp_path / "ds")], capsys)
    assert rc == 3
    assert [e.strip() for e in err] == [
        f"damaged trial 2 skipped: step 2 of trial 2 of trial log {log} is damaged: the stored "
        "row does not match its digest"]
    assert sorted(r.trial_id for r in TrialDataset(tmp_path / "ds")) == [1, 3]


def test_export_skips_a_trial_with_an_implausible_depth_cell(
        tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    log = _collected(tmp_path, trials=1)
    with TrialStore(log) as store:
        (first,) = store.trials()
        steps = store.steps(first.id)
        tid = store.begin_trial(config=first.config, target=first.target)
        for s in steps:
            dm = s.depth_map
            if dm is not None and s.kind == "observe":
                dm = dm.copy()
                dm[3, 4] = 3e38
            store.add_step(tid, s.kind, depth_map=dm, action=s.action, decision=s.decision,
                           data=s.data)
        store.end_trial(tid, "ok", fill_factor=first.fill_factor)
    capsys.readouterr()
    rc, err = _run(["export", "--log", str(log), "--out", str(tmp_path / "ds")], capsys)
    assert rc == 3 and len(err) == 1
    assert err[0].strip().startswith(f"damaged trial {tid} skipped: implausible values: depth "
                                     "map 0 cell (3, 4) is 3e+38 m from the bucket centre")
    assert [r.trial_id for r in TrialDataset(tmp_path / "ds")] == [first.id]


def _damage_page(log: Path, page: int) -> None:
    raw = bytearray(log.read_bytes())
    raw[(page - 1) * 4096:page * 4096] = b"\xa5" * 4096
    log.write_bytes(bytes(raw))


def test_run_on_a_log_with_a_damaged_page_is_one_line(
        tmp_path: Path, connects: list[str],
        stub_service: tuple[str, dict[str, object], list[str]],
        capsys: pytest.CaptureFixture[str]) -> None:
    url, _, _ = stub_service
    log = _collected(tmp_path)
    _damage_page(log, 2)  # the root page of the trials table
    before = log.read_bytes()
    connects.clear()  # (the collection connected)
    capsys.readouterr()
    rc, err = _run_against(url, tmp_path, [], capsys)
    assert (rc, len(err)) == (2, 1)
    assert err[0].startswith(f"error (log): trial log {log} is damaged")
    assert connects == [] and log.read_bytes() == before


def test_export_of_a_log_with_a_damaged_page_is_one_line(
        tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    log = _collected(tmp_path)
    _damage_page(log, 2)
    capsys.readouterr()
    rc, err = _run(["export", "--log", str(log), "--out", str(tmp_path / "ds")], capsys)
    assert (rc, len(err)) == (2, 1) and "is damaged" in err[0]
    assert not (tmp_path / "ds").exists()


@pytest.mark.parametrize("command", ["export", "collect"])
def test_an_output_that_is_an_existing_file_is_one_line_and_left_intact(
        command: str, tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    log = _collected(tmp_path, trials=1)
    out = tmp_path / "notes.txt"
    out.write_text("keep me")
    capsys.readouterr()
    argv = ["export", "--log", str(log), "--out", str(out)] if command == "export" else \
        ["collect", "--trials", "1", "--out", str(out), "--no-progress"]
    rc, err = _run(argv, capsys)
    assert (rc, len(err)) == (2, 1)
    assert err[0] == f"error (out): trial data set {out} exists and is not a directory" or \
        err[0] == f"error (out): export target {out} exists and is not a directory"
    assert out.read_text() == "keep me"


def test_run_on_a_log_with_a_damaged_steps_page_stops_before_the_arm_moves(
        tmp_path: Path, connects: list[str],
        stub_service: tuple[str, dict[str, object], list[str]],
        capsys: pytest.CaptureFixture[str]) -> None:
    url, _, _ = stub_service
    log = _collected(tmp_path)
    db = sqlite3.connect(log)
    ((last,),) = db.execute("PRAGMA page_count").fetchall()
    db.close()
    _damage_page(log, last)  # the newest steps, which closing interrupted trials does not read
    connects.clear()
    capsys.readouterr()
    rc, err = _run_against(url, tmp_path, [], capsys)
    assert (rc, len(err)) == (2, 1) and "is damaged" in err[0]
    assert connects == []


def test_a_model_of_another_drag_step_is_refused_before_anything_moves(
        tmp_path: Path, connects: list[str],
        stub_service: tuple[str, dict[str, object], list[str]],
        capsys: pytest.CaptureFixture[str]) -> None:
    url, info, _ = stub_service
    info["drag_step"] = 0.02
    rc, err = _run_against(url, tmp_path, [], capsys)
    assert (rc, len(err)) == (2, 1)
    assert err[0] == ("error (drag_step): the rig drags in steps of 0.03 m, model excavator was "
                      "trained on steps of 0.02 m")
    assert connects == [] and not (tmp_path / "log.sqlite").exists()


def test_a_model_whose_scoop_box_reaches_outside_the_rigs_is_refused_before_anything_moves(
        tmp_path: Path, connects: list[str],
        stub_service: tuple[str, dict[str, object], list[str]],
        capsys: pytest.CaptureFixture[str]) -> None:
    url, info, _ = stub_service
    info["action_bounds"] = [[0.0, 0.03], [0.0, 0.2], [0.0, 0.06]]
    rc, err = _run_against(url, tmp_path, [], capsys)
    assert (rc, len(err)) == (2, 1)
    assert err[0].startswith("error (scoop_box): model excavator's scoop actions ")
    assert connects == [] and not (tmp_path / "log.sqlite").exists()
