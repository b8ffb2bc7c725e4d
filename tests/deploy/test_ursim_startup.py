"""The URSim start-up (power on, brake release) against a small fake dashboard server.

The fake speaks the dashboard's line protocol (greeting, ``robotmode``, ``safetystatus``,
``power on``, ``brake release``, ``unlock protective stop``) and moves through the robot modes
a few polls after each command, as URSim does.
"""

from __future__ import annotations

import re
import socket
import subprocess
import sys
import threading
import time
from collections.abc import Iterator

import pytest
from deploy_helpers import FakeDashboard

from bucketfill.client.backends.ursim_startup import (
    DashboardConnection,
    StartupSettings,
    start_robot,
)
from bucketfill.core.errors import DeviceError, InputError

FAST = StartupSettings(boot_timeout_s=5.0, mode_timeout_s=3.0, socket_timeout_s=2.0,
                       poll_interval_s=0.01)


@pytest.fixture
def dashboard(request: pytest.FixtureRequest) -> Iterator[FakeDashboard]:
    params = getattr(request, "param", {})
    fake = FakeDashboard(**params).start()
    yield fake
    fake.close()


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return int(s.getsockname()[1])


def test_startup_powers_on_then_releases_brakes_and_ends_running(dashboard: FakeDashboard) -> None:
    mode = start_robot("127.0.0.1", dashboard.port, FAST)
    assert mode == "RUNNING"
    assert dashboard.mode == "RUNNING"
    actions = [c for c in dashboard.commands if c not in ("robotmode", "safetystatus")]
    assert actions == ["power on", "brake release"]
    # brake release only once the arm reported IDLE
    first_brake = dashboard.commands.index("brake release")
    assert dashboard.commands[first_brake - 1] == "robotmode"


@pytest.mark.parametrize("dashboard", [{"mode": "RUNNING"}], indirect=True)
def test_startup_leaves_a_running_robot_alone(dashboard: FakeDashboard) -> None:
    assert start_robot("127.0.0.1", dashboard.port, FAST) == "RUNNING"
    assert "power on" not in dashboard.commands
    assert "brake release" not in dashboard.commands


@pytest.mark.parametrize("dashboard", [{"mode": "IDLE"}], indirect=True)
def test_startup_of_a_powered_robot_only_releases_brakes(dashboard: FakeDashboard) -> None:
    assert start_robot("127.0.0.1", dashboard.port, FAST) == "RUNNING"
    assert "power on" not in dashboard.commands
    assert dashboard.commands.count("brake release") == 1


@pytest.mark.parametrize("dashboard", [{"boot_modes": ["NO_CONTROLLER", "BOOTING", "BOOTING"]}],
                         indirect=True)
def test_startup_waits_while_the_controller_boots(dashboard: FakeDashboard) -> None:
    assert start_robot("127.0.0.1", dashboard.port, FAST) == "RUNNING"
    # power on is sent only after the booting modes were polled through
    assert dashboard.commands.index("power on") > 3


@pytest.mark.parametrize("dashboard", [{"safety": "PROTECTIVE_STOP"}], indirect=True)
def test_startup_unlocks_a_protective_stop(dashboard: FakeDashboard) -> None:
    assert start_robot("127.0.0.1", dashboard.port, FAST) == "RUNNING"
    assert dashboard.commands.index("unlock protective stop") < dashboard.commands.index(
        "power on")


@pytest.mark.parametrize("dashboard", [{"safety": "ROBOT_EMERGENCY_STOP"}], indirect=True)
def test_startup_refuses_to_clear_an_emergency_stop(dashboard: FakeDashboard) -> None:
    with pytest.raises(DeviceError, match="ROBOT_EMERGENCY_STOP"):
        start_robot("127.0.0.1", dashboard.port, FAST)
    assert "power on" not in dashboard.commands


@pytest.mark.parametrize("dashboard", [{"mode": "CONFIRM_SAFETY"}], indirect=True)
def test_startup_reports_an_unconfirmed_safety_configuration(dashboard: FakeDashboard) -> None:
    with pytest.raises(DeviceError, match="safety configuration"):
        start_robot("127.0.0.1", dashboard.port, FAST)


@pytest.mark.parametrize("dashboard", [{"refuse": {"power on"}}], indirect=True)
def test_startup_reports_a_refused_command_with_its_reply(dashboard: FakeDashboard) -> None:
    with pytest.raises(DeviceError, match=r"refused 'power on'.*Remote Control"):
        start_robot("127.0.0.1", dashboard.port, FAST)


@pytest.mark.parametrize("dashboard", [{"stuck": True}], indirect=True)
def test_startup_times_out_when_the_arm_never_reaches_idle(dashboard: FakeDashboard) -> None:
    settings = StartupSettings(boot_timeout_s=5.0, mode_timeout_s=0.3, poll_interval_s=0.01)
    with pytest.raises(DeviceError, match=r"power on: robot still in mode POWER_ON.*IDLE"):
        start_robot("127.0.0.1", dashboard.port, settings)
    assert "brake release" not in dashboard.commands


def test_startup_waits_for_a_dashboard_that_opens_later() -> None:
    fake = FakeDashboard()
    timer = threading.Timer(0.4, fake.start)
    timer.start()
    try:
        settings = StartupSettings(boot_timeout_s=10.0, mode_timeout_s=3.0, poll_interval_s=0.05)
        assert start_robot("127.0.0.1", fake.port, settings) == "RUNNING"
    finally:
        timer.join()
        fake.close()


def test_startup_gives_up_on_an_absent_dashboard_naming_it() -> None:
    port = _free_port()
    settings = StartupSettings(boot_timeout_s=0.3, poll_interval_s=0.05)
    with pytest.raises(DeviceError, match=re.escape(f"127.0.0.1:{port} not reachable")):
        start_robot("127.0.0.1", port, settings)


@pytest.mark.parametrize(("host", "port", "what"), [("", 29999, "host"), ("a b", 29999, "host"),
                                                    ("127.0.0.1", 0, "port"),
                                                    ("127.0.0.1", 70000, "port"),
                                                    ("127.0.0.1", True, "port")])
def test_startup_refuses_a_bad_address(host: str, port: int, what: str) -> None:
    with pytest.raises(InputError) as info:
        start_robot(host, port, FAST)
    assert info.value.field == what


@pytest.mark.parametrize("name", ["boot_timeout_s", "mode_timeout_s", "socket_timeout_s",
                                  "poll_interval_s"])
@pytest.mark.parametrize("value", [0.0, -1.0, float("nan"), float("inf")])
def test_startup_settings_refuse_non_positive_or_non_finite_times(name: str, value: float) -> None:
    with pytest.raises(InputError) as info:
        StartupSettings(**{name: value})
    assert info.value.field == name


def test_dashboard_connection_refuses_a_non_dashboard_server() -> None:
    srv = socket.socket()
    srv.bind(("127.0.0.1", 0))
    srv.listen(1)

    def greet_wrongly() -> None:
        conn, _ = srv.accept()
        conn.sendall(b"SSH-2.0-OpenSSH_9.2\n")
        time.sleep(0.2)
        conn.close()

    t = threading.Thread(target=greet_wrongly, daemon=True)
    t.start()
    try:
        with pytest.raises(DeviceError, match="unexpected greeting"):
            DashboardConnection("127.0.0.1", srv.getsockname()[1], timeout_s=2.0)
    finally:
        t.join(timeout=2)
        srv.close()


def test_startup_command_line_prints_running_and_exits_zero(dashboard: FakeDashboard) -> None:
    proc = subprocess.run(
        [sys.executable, "-m", "bucketfill.client.backends.ursim_startup", "--host", "127.0.0.1",
         "--port", str(dashboard.port), "--poll", "0.01", "--boot-timeout", "10"],
        capture_output=True, text=True, timeout=60, check=False)
    assert proc.returncode == 0, proc.stderr
    assert proc.stdout.strip() == "RUNNING"
    assert "power on sent" in proc.stderr


def test_startup_command_line_fails_with_one_error_line_for_an_absent_dashboard() -> None:
    proc = subprocess.run(
        [sys.executable, "-m", "bucketfill.client.backends.ursim_startup", "--host", "127.0.0.1",
         "--port", str(_free_port()), "--boot-timeout", "0.2", "--poll", "0.05"],
        capture_output=True, text=True, timeout=60, check=False)
    assert proc.returncode == 2
    lines = proc.stderr.strip().splitlines()
    assert lines[-1].startswith("error: dashboard 127.0.0.1:")
    assert proc.stdout == ""
