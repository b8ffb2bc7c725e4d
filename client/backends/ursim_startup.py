"""Bring a UR controller (URSim or a real UR10e) from boot to RUNNING through its dashboard server.

The dashboard server (TCP port 29999) speaks one text line per command and one reply line. A
freshly started URSim container boots with the arm powered off and the brakes engaged, so before
``ur_rtde`` can connect and upload its control script the start-up must:

1. wait until the dashboard port accepts connections and sends its greeting line (URSim takes a
   minute or more to boot its controller and PolyScope);
2. send ``power on`` and poll ``robotmode`` until the arm reports ``IDLE``;
3. send ``brake release`` and poll ``robotmode`` until it reports ``RUNNING``.

A controller already ``RUNNING`` is left alone, one already ``IDLE`` only gets ``brake release``.
A protective stop is unlocked (``unlock protective stop``); any other non-normal safety state
(emergency stop, fault, violation, the safety configuration awaiting confirmation) is an error
for a person at the pendant (URSim: its web VNC on port 6080), never cleared automatically.

Use it as ``python -m bucketfill.client.backends.ursim_startup --host HOST`` (exit status 0 when the
arm is RUNNING; one ``error: ...`` line on stderr and status 2 otherwise) or call
:func:`start_robot`. Only the standard library is used (no ``ur_rtde``), so it runs before the
robot backend is imported.
"""

from __future__ import annotations

import math
import socket
import sys
import time
from collections.abc import Callable
from dataclasses import dataclass, fields

import click

from bucketfill.core.errors import BucketfillError, DeviceError, InputError

DASHBOARD_PORT = 29999
GREETING = "Connected: Universal Robots Dashboard Server"

ROBOT_MODES = (
    "NO_CONTROLLER",
    "DISCONNECTED",
    "CONFIRM_SAFETY",
    "BOOTING",
    "POWER_OFF",
    "POWER_ON",
    "IDLE",
    "BACKDRIVE",
    "RUNNING",
)
"""The robot modes the dashboard's ``robotmode`` reports (``Robotmode: <MODE>``)."""

_BOOTING = ("NO_CONTROLLER", "DISCONNECTED", "BOOTING")
"""Modes a controller passes through while it starts: wait, then power on."""


@dataclass(frozen=True)
class StartupSettings:
    """Timing of the start-up (seconds).

    ``boot_timeout_s``: how long to wait for the dashboard to accept a connection, send its
    greeting and leave the booting modes (URSim needs one to two minutes on a cold start).
    ``mode_timeout_s``: how long each of power-on (until IDLE) and brake release (until RUNNING)
    may take. ``socket_timeout_s``: the timeout of each connect and each reply.
    ``poll_interval_s``: the pause between two ``robotmode`` polls or connection attempts.
    """

    boot_timeout_s: float = 300.0
    mode_timeout_s: float = 60.0
    socket_timeout_s: float = 5.0
    poll_interval_s: float = 0.5

    def __post_init__(self) -> None:
        for f in fields(self):
            value = getattr(self, f.name)
            if isinstance(value, bool) or not isinstance(value, int | float):
                raise InputError(f"{f.name} must be a number of seconds", field=f.name)
            if not math.isfinite(value) or value <= 0:
                raise InputError(f"{f.name} must be a finite number of seconds > 0, got {value}",
                                 field=f.name)


def _check_address(host: object, port: object) -> tuple[str, int]:
    if not isinstance(host, str) or not host.strip() or any(c.isspace() for c in host):
        raise InputError(f"controller host must be a non-empty host name or address, got "
                         f"{host!r}", field="host")
    if isinstance(port, bool) or not isinstance(port, int) or not 1 <= port <= 65535:
        raise InputError(f"dashboard port must be an integer in 1..65535, got {port!r}",
                         field="port")
    return host, port


class DashboardConnection:
    """One open connection to a dashboard server: :meth:`command` sends a line, returns the reply.

    Raises :class:`DeviceError` when the connection fails, closes, or a reply takes longer than
    the socket timeout.
    """

    def __init__(self, host: str, port: int = DASHBOARD_PORT, timeout_s: float = 5.0) -> None:
        self.host, self.port = _check_address(host, port)
        self._buffer = b""
        try:
            self._sock = socket.create_connection((self.host, self.port), timeout=timeout_s)
        except OSError as exc:
            raise DeviceError(f"dashboard {self.host}:{self.port} refused the connection: "
                              f"{exc}") from exc
        self._sock.settimeout(timeout_s)
        try:
            self.greeting = self._read_line()
        except DeviceError:
            self.close()
            raise
        if not self.greeting.startswith("Connected"):
            self.close()
            raise DeviceError(f"dashboard {self.host}:{self.port} sent an unexpected greeting "
                              f"{self.greeting!r} (expected {GREETING!r})")

    def _read_line(self) -> str:
        while b"\n" not in self._buffer:
            try:
                chunk = self._sock.recv(4096)
            except OSError as exc:
                raise DeviceError(f"dashboard {self.host}:{self.port}: no reply ({exc})") from exc
            if not chunk:
                raise DeviceError(f"dashboard {self.host}:{self.port} closed the connection")
            self._buffer += chunk
        line, _, self._buffer = self._buffer.partition(b"\n")
        return line.decode("utf-8", errors="replace").strip()

    def command(self, text: str) -> str:
        """Send one dashboard command (no newline) and return its reply line, stripped."""
        if not text or "\n" in text:
            raise InputError("a dashboard command is one non-empty line", field="command")
        try:
            self._sock.sendall(text.encode("utf-8") + b"\n")
        except OSError as exc:
            raise DeviceError(f"dashboard {self.host}:{self.port}: sending {text!r} failed "
                              f"({exc})") from exc
        return self._read_line()

    def robot_mode(self) -> str:
        """The robot mode (one of :data:`ROBOT_MODES`), from ``robotmode``."""
        reply = self.command("robotmode")
        head, _, mode = reply.partition(":")
        mode = mode.strip().upper()
        if head.strip().lower() != "robotmode" or mode not in ROBOT_MODES:
            raise DeviceError(f"dashboard answered robotmode with {reply!r}")
        return mode

    def safety_status(self) -> str:
        """The safety status (e.g. ``NORMAL``, ``PROTECTIVE_STOP``), from ``safetystatus``."""
        reply = self.command("safetystatus")
        head, _, status = reply.partition(":")
        if head.strip().lower() != "safetystatus" or not status.strip():
            raise DeviceError(f"dashboard answered safetystatus with {reply!r}")
        return status.strip().upper()

    def close(self) -> None:
        try:
            self._sock.close()
        except OSError:
            pass

    def __enter__(self) -> DashboardConnection:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()


def wait_for_dashboard(host: str, port: int = DASHBOARD_PORT,
                       settings: StartupSettings | None = None,
                       log: Callable[[str], None] | None = None) -> DashboardConnection:
    """Connect to the dashboard, retrying until it greets us or ``boot_timeout_s`` passes."""
    s = settings or StartupSettings()
    host, port = _check_address(host, port)
    say = log or (lambda _m: None)
    deadline = time.monotonic() + s.boot_timeout_s
    attempts = 0
    while True:
        attempts += 1
        try:
            conn = DashboardConnection(host, port, timeout_s=s.socket_timeout_s)
        except DeviceError as exc:
            if time.monotonic() + s.poll_interval_s > deadline:
                raise DeviceError(f"dashboard {host}:{port} not reachable after "
                                  f"{s.boot_timeout_s:g} s ({attempts} attempts; last: "
                                  f"{exc.message})") from exc
            if attempts == 1:
                say(f"waiting for the dashboard at {host}:{port} ...")
            time.sleep(s.poll_interval_s)
            continue
        say(f"dashboard {host}:{port}: {conn.greeting}")
        return conn


def _expect(reply: str, prefix: str, command: str) -> None:
    if not reply.lower().startswith(prefix.lower()):
        raise DeviceError(f"dashboard refused {command!r}: {reply!r}")


def _wait_mode(conn: DashboardConnection, wanted: tuple[str, ...], timeout_s: float,
               poll_s: float, what: str, passing: tuple[str, ...] = ()) -> str:
    """Poll ``robotmode`` until it is one of ``wanted``; modes outside ``wanted + passing`` are
    an error at once."""
    deadline = time.monotonic() + timeout_s
    while True:
        mode = conn.robot_mode()
        if mode in wanted:
            return mode
        if mode not in passing:
            raise DeviceError(f"{what}: the robot went to mode {mode} (waiting for "
                              f"{' or '.join(wanted)})")
        if time.monotonic() + poll_s > deadline:
            raise DeviceError(f"{what}: robot still in mode {mode} after {timeout_s:g} s "
                              f"(waiting for {' or '.join(wanted)})")
        time.sleep(poll_s)


def start_robot(host: str, port: int = DASHBOARD_PORT, settings: StartupSettings | None = None,
                log: Callable[[str], None] | None = None) -> str:
    """Power on the arm and release its brakes; returns the final robot mode (``RUNNING``).

    Raises :class:`InputError` for a bad address or settings and :class:`DeviceError` when the
    controller cannot be reached, refuses a command, is in a safety state a person must clear,
    or does not reach the next mode in time.
    """
    s = settings or StartupSettings()
    say = log or (lambda _m: None)
    with wait_for_dashboard(host, port, s, say) as conn:
        mode = _wait_mode(conn, ("CONFIRM_SAFETY", "POWER_OFF", "POWER_ON", "IDLE", "BACKDRIVE",
                                 "RUNNING"), s.boot_timeout_s, s.poll_interval_s,
                          "controller boot", passing=_BOOTING)
        say(f"robot mode {mode}")
        if mode == "CONFIRM_SAFETY":
            raise DeviceError("the controller waits for its safety configuration to be confirmed "
                              "on the pendant (URSim: open the web VNC on port 6080)")
        safety = conn.safety_status()
        if safety == "PROTECTIVE_STOP":
            _expect(conn.command("unlock protective stop"), "Protective stop releasing",
                    "unlock protective stop")
            say("protective stop unlocked")
        elif safety not in ("NORMAL", "REDUCED"):
            raise DeviceError(f"safety status {safety}: clear it on the pendant before the "
                              "start-up (it is not cleared automatically)")
        if mode == "RUNNING":
            say("robot already RUNNING")
            return mode
        if mode in ("POWER_OFF", "POWER_ON", "BACKDRIVE"):
            if mode == "POWER_OFF":
                _expect(conn.command("power on"), "Powering on", "power on")
                say("power on sent")
            mode = _wait_mode(conn, ("IDLE", "RUNNING"), s.mode_timeout_s, s.poll_interval_s,
                              "power on", passing=("POWER_OFF", "POWER_ON", "BOOTING",
                                                   "BACKDRIVE"))
            say(f"robot mode {mode}")
        if mode == "IDLE":
            _expect(conn.command("brake release"), "Brake releasing", "brake release")
            say("brake release sent")
            mode = _wait_mode(conn, ("RUNNING",), s.mode_timeout_s, s.poll_interval_s,
                              "brake release", passing=("IDLE", "POWER_ON", "BACKDRIVE"))
        say(f"robot mode {mode}")
        return mode


@click.command("ursim-startup")
@click.option("--host", required=True, help="Controller address (URSim container or robot).")
@click.option("--port", type=int, default=DASHBOARD_PORT, show_default=True,
              help="Dashboard server port.")
@click.option("--boot-timeout", type=float, default=StartupSettings.boot_timeout_s,
              show_default=True, help="Seconds to wait for the dashboard and the boot.")
@click.option("--mode-timeout", type=float, default=StartupSettings.mode_timeout_s,
              show_default=True, help="Seconds each of power-on and brake release may take.")
@click.option("--poll", type=float, default=StartupSettings.poll_interval_s, show_default=True,
              help="Seconds between robotmode polls.")
@click.option("--quiet", is_flag=True, help="Print nothing but errors.")
def cli(host: str, port: int, boot_timeout: float, mode_timeout: float, poll: float,
        quiet: bool) -> None:
    """Power on a UR controller and release its brakes through the dashboard (port 29999)."""
    settings = StartupSettings(boot_timeout_s=boot_timeout, mode_timeout_s=mode_timeout,
                               poll_interval_s=poll)
    log = None if quiet else (lambda m: click.echo(f"ursim-startup: {m}", err=True))
    mode = start_robot(host, port, settings, log)
    click.echo(mode)


def main(argv: list[str] | None = None) -> int:
    """Entry point: errors become one ``error: ...`` line on stderr and exit status 2."""
    try:
        cli.main(args=argv, prog_name="ursim-startup", standalone_mode=False)
    except click.exceptions.Exit as exc:
        return int(exc.exit_code)
    except click.UsageError as exc:
        click.echo(f"error: {exc.format_message()}", err=True)
        return 2
    except BucketfillError as exc:
        where = f" ({exc.field})" if exc.field else ""
        click.echo(f"error{where}: {exc.message}", err=True)
        return 2
    return 0


if __name__ == "__main__":
    sys.exit(main())
