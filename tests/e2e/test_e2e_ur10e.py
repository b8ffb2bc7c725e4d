"""End to end on the UR10e path: ``bucketfill-edge run --robot ur10e --camera replay`` against
the protocol-level UR controller emulator (its own process, ``tests/client/ur_emulator.py``,
through the real ``ur_rtde``) and the real model service (``bucketfill serve``, the e2e bundle,
whose fill model reads the arm's state: ``fill_inputs="proprio"``).

- The camera replays one recorded depth frame of a fresh simulated bin (as the URSim profile
  does, docker/record_sim_depth.py); each trial starts at the pose where the simulated bucket's
  cutting edge touches that soil. The depth maps follow the emulated bucket pose.
- The emulator has no soil: each finished scoop loads the next mass of ``PAYLOADS`` into the
  bucket, which the wrist sensor then reads (the tare empties it), so the logged fills are
  ``PAYLOADS[k] / mass_per_fill`` of the lab rig, read through the real weighing path.
- A protective stop is injected 600 servo samples into the third scoop. The loop stops the arm,
  logs that trial aborted with the fault and ends the run (exit 1: a faulted arm needs the
  operator). A run started while the arm is still stopped is refused with one line before
  anything moves (exit 2). Once the operator releases the stop (the dashboard's
  ``unlock protective stop``, as the pendant does), the next run connects, re-uploads the control
  script and its trial completes.
"""

from __future__ import annotations

import re
import socket
import subprocess
import sys
import time
from pathlib import Path

import pytest

sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "client"))

from ur_emulator import EmulatorConfig, EmulatorHandle

from bucketfill.client.backends.replay import record
from bucketfill.client.backends.ur10e import DASHBOARD_PORT, UR10eSettings
from bucketfill.client.loop import LoopSettings
from bucketfill.client.store import TrialStore
from bucketfill.core.rig import LAB_RIG, load_rig
from bucketfill.sim.devices import SimDepthCamera, SimRig

pytestmark = pytest.mark.slow

#: Servo samples of one scoop: the loop's scoop duration at the backend's servo frequency.
SCOOP_SAMPLES = round(LoopSettings().scoop_duration_s * UR10eSettings().servo_frequency) + 1
#: Mass (kg) each finished scoop loads, in order.
PAYLOADS = (0.45, 0.70, 0.90)
#: The protective stop: after this many servo samples in all, 600 into the third scoop.
PSTOP_AT = 2 * SCOOP_SAMPLES + 600
#: The weighing's noise: 0.05 N per reading, 100 readings for the tare and for the weight.
MASS_TOL_KG = 0.005


def _bin_recording(folder: Path) -> tuple[Path, str]:
    """One depth frame of a fresh simulated bin, and the start pose 'x,z,theta' on its soil."""
    rig = SimRig(seed=0)
    camera = SimDepthCamera(rig=rig)
    camera.connect()
    try:
        path = record(camera, folder / "bin.npz", frames=1)
    finally:
        camera.disconnect()
    pose = rig.world.bucket_pose()
    return path, f"{pose.x:.6f},{pose.z - rig.params.clearance:.6f},{pose.theta:.6f}"


def _edge_run(url: str, host: str, replay: Path, pose: str, log: Path,
              trials: int) -> subprocess.CompletedProcess[str]:
    exe = Path(sys.executable).with_name("bucketfill-edge")
    cmd = [str(exe), "run", "--service", url, "--robot", "ur10e", "--robot-host", host,
           "--camera", "replay", "--replay", str(replay), "--start-pose", pose,
           "--target", "0.5", "--depth", "0.03", "--trials", str(trials), "--log", str(log),
           "--no-progress"]
    return subprocess.run(cmd, capture_output=True, text=True, timeout=300, check=False)


def _release_protective_stop(host: str) -> str:
    """What the operator does at the pendant: unlock the stop (refused until its delay has
    passed), through the dashboard server."""
    with socket.create_connection((host, DASHBOARD_PORT), timeout=5.0) as sock:
        f = sock.makefile("rwb", buffering=0)
        f.readline()  # greeting
        for _ in range(100):
            f.write(b"unlock protective stop\n")
            answer = f.readline().decode().strip()
            if answer == "Protective stop releasing":
                return answer
            time.sleep(0.05)
    raise AssertionError(f"protective stop not released: {answer}")


def _kinds(store: TrialStore, tid: int) -> list[str]:
    return [s.kind for s in store.steps(tid)]


def test_ur10e_dig_loop_end_to_end_with_a_protective_stop_and_recovery(
        service_url: str, tmp_path: Path) -> None:
    replay, pose = _bin_recording(tmp_path)
    log = tmp_path / "log.sqlite"
    mass_per_fill = load_rig(LAB_RIG).mass_per_fill
    emu = EmulatorHandle(EmulatorConfig(scoop_payloads=PAYLOADS, pstop_after_servo=PSTOP_AT,
                                        unlock_delay_s=0.5))
    try:
        # run 1: two trials complete, the third is cut by the protective stop mid-scoop
        first = _edge_run(service_url, emu.host, replay, pose, log, trials=3)
        assert first.returncode == 1, first.stderr
        lines = first.stderr.strip().splitlines()
        assert lines[-1] == "run cut short: 2 of 3 trials finished"
        # the only other line ur_rtde itself may print (C++, on fd 2) when a command races the
        # controller's stop: 'RTDEControlInterface: RTDE control script is not running!'
        assert all(line.startswith("RTDEControlInterface: ") for line in lines[:-1]), lines
        assert "0.500      3    2    0     1" in first.stdout
        snap = emu.snapshot()
        assert snap["pstopped"] and snap["pstop_count"] == 1
        assert snap["scoops_loaded"] == 2 and len(snap["servo_log"]) == PSTOP_AT
        assert not snap["moving"] and not snap["servoing"]
        commands = len(snap["commands"])

        # run 2, the arm still stopped: refused in one line, nothing moves, nothing logged
        refused = _edge_run(service_url, emu.host, replay, pose, log, trials=1)
        assert refused.returncode == 2
        assert refused.stderr.strip().splitlines() == [
            f"error: ur10e {emu.host}: the arm is in a protective stop; find its cause, release "
            "it on the teach pendant, then run again"]
        assert len(emu.snapshot()["commands"]) == commands

        # the operator releases the stop; run 3 connects again and its trial completes
        _release_protective_stop(emu.host)
        third = _edge_run(service_url, emu.host, replay, pose, log, trials=1)
        assert third.returncode == 0, third.stderr
        snap = emu.snapshot()
        assert not snap["pstopped"] and snap["scoops_loaded"] == 3
        assert snap["scripts_received"] == 2  # by runs 1 and 3: run 2 uploaded nothing
        assert len(snap["servo_log"]) == PSTOP_AT + SCOOP_SAMPLES
    finally:
        emu.close()

    with TrialStore(log, readonly=True) as store:
        trials = store.trials()
        assert [t.id for t in trials] == [1, 2, 3, 4]
        assert [t.status for t in trials] == ["ok", "ok", "aborted", "ok"]
        done = [t for t in trials if t.status == "ok"]
        for t, mass in zip(done, PAYLOADS, strict=True):
            assert t.fill_factor == pytest.approx(mass / mass_per_fill, abs=MASS_TOL_KG / 0.9)
            assert t.faults == []
            assert t.config["robot"] == "ur10e" and t.config["camera"] == "replay"
            assert t.config["plan"]["depth"] == 0.03 and t.target == 0.5
            steps = store.steps(t.id)
            kinds = [s.kind for s in steps]
            assert kinds[:3] == ["weigh", "penetrate", "observe"]
            assert kinds[-3:] == ["decide", "scoop", "weigh"]
            assert kinds.count("observe") == kinds.count("decide") == kinds.count("drag") + 1
            tare, final = steps[0].data, steps[-1].data
            assert tare["phase"] == "tare" and final["phase"] == "final"
            assert final["mass_kg"] == pytest.approx(mass, abs=MASS_TOL_KG)
            assert final["fill_factor"] == pytest.approx(t.fill_factor)
            scoop = steps[-2]
            assert scoop.data["samples"] == SCOOP_SAMPLES and scoop.data["controller"] == "vhgpr"
            for s in steps:
                if s.kind == "decide":
                    assert s.decision["controller"] == "vhgpr"
                    assert s.decision["model_version"] == "v0001"
                if s.kind == "observe":
                    assert s.depth_map is not None and s.depth_map.shape == (24, 32)
        # the aborted trial: the fault, no scoop or final weighing logged, no fill
        aborted = trials[2]
        assert aborted.fill_factor is None
        (fault,) = aborted.faults
        m = re.fullmatch(rf"DeviceError: ur10e {re.escape(emu.host)}: protective stop during "
                         r"scoop \(servoL sample (\d+)\); arm stopped, trial aborted", fault)
        assert m is not None, fault
        assert 599 <= int(m.group(1)) < SCOOP_SAMPLES  # noticed within the scoop's stream
        kinds = _kinds(store, aborted.id)
        assert kinds[:2] == ["weigh", "penetrate"] and kinds[-1] == "decide"
        assert "scoop" not in kinds and kinds.count("weigh") == 1
