"""A protocol-level UR e-Series controller emulator for testing the ``ur10e`` backend.

It speaks the wire protocols the real ``ur_rtde`` library uses and runs the *semantics* of the
control script's main loop instead of interpreting URScript:

- RTDE (port 30004): framing ``>HB`` (size incl. header, type), request protocol version ``V``,
  controller version ``v``, output/input setup ``O``/``I`` (reply types by variable name from a
  table of the real RTDE variable types; unknown names get ``NOT_FOUND``), start ``S``, pause
  ``P``, data packages ``U`` both ways (outputs streamed at the requested frequency).
- Dashboard (port 29999): one line in, one line out, with the real server's answers for the
  commands the library sends.
- Script port (30003): accepts the uploaded control script (``def …():`` … ``end``) and starts
  "running" it: runtime_state PLAYING, ``output_int_register_0`` = 1 (ready).

The main loop (500 Hz) follows the script's handshake: the command code arrives in
``input_int_register_0``; real-time commands (servoL 24, forceMode 6) are applied and the loop
signals ready (1); other commands run once and signal done (2), synchronous moves only when the
motion ends; a clear (0) brings back ready. Implemented codes: moveL 3 (sync and async), forceMode
6, forceModeStop 7, zeroFtSensor 8, servoStop 16, servoL 24, stopL 33, stopScript 255 (others are
logged and acknowledged). The TCP pose follows the commands (linear moves at the commanded speed,
servo targets at once); the wrist sensor reads the weight of the tool plus a configurable payload
(``set_payload``), with seeded noise; with ``scoop_payloads`` each finished scoop (a servoStop
ending a servoL stream) loads the next of those masses into the bucket and a zeroFtSensor (the
tare, before which the rig empties the bucket) empties it; a protective stop can be triggered
after N servoL packets (``pstop_after_servo``) or on request, and unlocked from the dashboard
after ``unlock_delay_s``.

It runs in its own process (``ur_rtde``'s pybind11 constructors hold the GIL while they connect,
so a thread in the test process would deadlock) on a loopback address of its own; the test talks
to it through a :mod:`multiprocessing` pipe (:class:`EmulatorHandle`).
"""

from __future__ import annotations

import multiprocessing as mp
import random
import socket
import struct
import threading
import time
from dataclasses import dataclass, field
from typing import Any

import numpy as np
from scipy.spatial.transform import Rotation, Slerp

# ---------------------------------------------------------------------------------------------
# RTDE variable types (UR RTDE guide)

_VEC6 = (
    "target_q target_qd target_qdd target_current target_moment actual_q actual_qd "
    "actual_current joint_control_output actual_TCP_pose actual_TCP_speed actual_TCP_force "
    "target_TCP_pose target_TCP_speed joint_temperatures actual_joint_voltage ft_raw_wrench "
    "payload_inertia actual_current_window"
).split()
_VEC3 = "actual_tool_accelerometer elbow_position elbow_velocity payload_cog".split()
_DOUBLE = (
    "timestamp actual_execution_time speed_scaling target_speed_fraction actual_momentum "
    "actual_main_voltage actual_robot_voltage actual_robot_current standard_analog_input0 "
    "standard_analog_input1 standard_analog_output0 standard_analog_output1 io_current "
    "tool_analog_input0 tool_analog_input1 tool_output_current tool_temperature "
    "tcp_force_scalar payload"
).split()
_INT32 = "robot_mode safety_mode safety_status tool_output_voltage".split()
_UINT32 = (
    "runtime_state robot_status_bits safety_status_bits analog_io_types tool_mode "
    "tool_analog_input_types output_bit_registers0_to_31 output_bit_registers32_to_63 "
    "input_bit_registers0_to_31 input_bit_registers32_to_63 script_control_line"
).split()
_UINT64 = "actual_digital_input_bits actual_digital_output_bits".split()

OUTPUT_TYPES: dict[str, str] = {
    **dict.fromkeys(_VEC6, "VECTOR6D"),
    **dict.fromkeys(_VEC3, "VECTOR3D"),
    **dict.fromkeys(_DOUBLE, "DOUBLE"),
    **dict.fromkeys(_INT32, "INT32"),
    **dict.fromkeys(_UINT32, "UINT32"),
    **dict.fromkeys(_UINT64, "UINT64"),
    "joint_mode": "VECTOR6INT32",
}
for _i in range(48):
    OUTPUT_TYPES[f"output_int_register_{_i}"] = "INT32"
    OUTPUT_TYPES[f"output_double_register_{_i}"] = "DOUBLE"
    OUTPUT_TYPES[f"input_int_register_{_i}"] = "INT32"
    OUTPUT_TYPES[f"input_double_register_{_i}"] = "DOUBLE"
for _i in range(64, 128):
    OUTPUT_TYPES[f"output_bit_register_{_i}"] = "BOOL"

INPUT_TYPES: dict[str, str] = {
    "standard_digital_output_mask": "UINT8", "standard_digital_output": "UINT8",
    "configurable_digital_output_mask": "UINT8", "configurable_digital_output": "UINT8",
    "tool_digital_output_mask": "UINT8", "tool_digital_output": "UINT8",
    "standard_analog_output_mask": "UINT8", "standard_analog_output_type": "UINT8",
    "standard_analog_output_0": "DOUBLE", "standard_analog_output_1": "DOUBLE",
    "speed_slider_mask": "UINT32", "speed_slider_fraction": "DOUBLE",
    "external_force_torque": "VECTOR6D",
    "input_bit_registers0_to_31": "UINT32", "input_bit_registers32_to_63": "UINT32",
}
for _i in range(48):
    INPUT_TYPES[f"input_int_register_{_i}"] = "INT32"
    INPUT_TYPES[f"input_double_register_{_i}"] = "DOUBLE"
for _i in range(64, 128):
    INPUT_TYPES[f"input_bit_register_{_i}"] = "BOOL"

_FMT = {"DOUBLE": ">d", "INT32": ">i", "UINT32": ">I", "UINT64": ">Q", "UINT8": ">B",
        "BOOL": ">?", "VECTOR6D": ">6d", "VECTOR3D": ">3d", "VECTOR6INT32": ">6i",
        "VECTOR6UINT32": ">6I"}

V, v_, O, I, S, P, U, M = (ord(c) for c in "VvOISPUM")
RT_COMMANDS = {24, 11, 9, 10, 6, 25, 26, 27, 38, 58}
PLAYING, STOPPED = 2, 1
PSTOP_BITS = (1 << 2) | (1 << 10)
NORMAL_BITS = 1 << 0
G = 9.80665
CONTROLLER_VERSION = (5, 12, 4, 1101534)
POLYSCOPE = "URSoftware 5.12.4.1101534 (Aug 23 2022)"
SERIAL = "20205500001"


@dataclass
class EmulatorConfig:
    """Knobs a test sets at start. Masses in kg, times in s, poses base frame [x,y,z,rx,ry,rz]."""

    start_pose: tuple[float, ...] = (0.6, 0.0, 0.4, np.pi, 0.0, 0.0)
    tool_mass: float = 3.0
    payload: float = 0.0
    noise_n: float = 0.05
    pstop_after_servo: int | None = None
    scoop_payloads: tuple[float, ...] | None = None
    unlock_delay_s: float = 0.5
    tick_hz: float = 500.0
    seed: int = 0


@dataclass
class _Motion:
    start: np.ndarray
    target: np.ndarray
    t0: float
    duration: float
    sync: bool


@dataclass
class Controller:
    """The emulated controller state; every access holds ``lock``."""

    cfg: EmulatorConfig
    lock: threading.Lock = field(default_factory=threading.Lock)
    t_start: float = field(default_factory=time.monotonic)

    def __post_init__(self) -> None:
        self.pose = np.array(self.cfg.start_pose, dtype=float)
        self.speed = np.zeros(6)
        self.in_int = [0] * 48
        self.in_double = [0.0] * 48
        self.out_int = [0] * 48
        self.out_double = [0.0] * 48
        self.script_running = False
        self.scripts_received = 0
        self.executing = False
        self.motion: _Motion | None = None
        self.servoing = False
        self.force_mode: dict[str, Any] | None = None
        self.force_log: list[dict[str, Any]] = []
        self.payload = self.cfg.payload
        self.scoops_loaded = 0
        self._servo_seen = 0  # len(servo_log) at the last servoStop
        self.ft_zero = np.zeros(6)
        self.rng = np.random.default_rng(self.cfg.seed)
        self.raw = np.zeros(6)
        self.servo_log: list[tuple[float, list[float], float]] = []
        self.servo_after_pstop = 0
        self.commands: list[tuple[float, int]] = []
        self.pstopped = False
        self.pstop_time = 0.0
        self.pstop_count = 0
        self.unlock_refusals = 0
        self._update_sensor()

    # -- state ----------------------------------------------------------------------------

    def _update_sensor(self) -> None:
        weight = -(self.cfg.tool_mass + self.payload) * G
        noise = self.rng.normal(0.0, self.cfg.noise_n, 6) if self.cfg.noise_n > 0 else 0.0
        self.raw = np.array([0.0, 0.0, weight, 0.0, 0.0, 0.0]) + noise

    def value(self, name: str) -> Any:
        """The current value of RTDE output ``name``."""
        if name == "timestamp":
            return time.monotonic() - self.t_start
        if name in ("actual_TCP_pose", "target_TCP_pose"):
            return self.pose.tolist()
        if name in ("actual_TCP_speed", "target_TCP_speed"):
            return self.speed.tolist()
        if name == "actual_TCP_force":
            return (self.raw - self.ft_zero).tolist()
        if name == "ft_raw_wrench":
            return self.raw.tolist()
        if name == "runtime_state":
            return PLAYING if self.script_running else STOPPED
        if name == "robot_status_bits":
            return 1 | (2 if self.script_running else 0)
        if name == "safety_status_bits":
            return PSTOP_BITS if self.pstopped else NORMAL_BITS
        if name in ("safety_mode", "safety_status"):
            return 3 if self.pstopped else 1
        if name == "robot_mode":
            return 7
        if name == "payload":
            return self.cfg.tool_mass
        if name in ("speed_scaling", "target_speed_fraction"):
            return 1.0
        if name.startswith("output_int_register_"):
            return self.out_int[int(name.rsplit("_", 1)[1])]
        if name.startswith("output_double_register_"):
            return self.out_double[int(name.rsplit("_", 1)[1])]
        if name == "joint_mode":
            return [255] * 6
        kind = OUTPUT_TYPES[name]
        if kind.startswith("VECTOR6"):
            return [0] * 6
        if kind == "VECTOR3D":
            return [0.0] * 3
        return 0

    def protective_stop(self) -> None:
        if self.pstopped:
            return
        self.pstopped = True
        self.pstop_time = time.monotonic()
        self.pstop_count += 1
        self._servo_seen = len(self.servo_log)  # an interrupted scoop loads nothing
        self.motion = None
        self.servoing = False
        self.speed = np.zeros(6)
        self.script_running = False
        self.out_int[0] = 0

    def unlock(self) -> str:
        if self.pstopped and time.monotonic() - self.pstop_time < self.cfg.unlock_delay_s:
            self.unlock_refusals += 1
            return ("Cannot unlock protective stop until 5s after occurrence. Always inspect "
                    "cause of protective stop before unlocking")
        self.pstopped = False
        return "Protective stop releasing"

    def start_script(self) -> None:
        self.scripts_received += 1
        if self.pstopped:
            return
        self.script_running = True
        self.executing = False
        self.out_int[0] = 1

    # -- inputs (RTDE reader thread) ---------------------------------------------------------

    def on_input(self, values: dict[str, Any]) -> None:
        for name, val in values.items():
            if name.startswith("input_int_register_"):
                self.in_int[int(name.rsplit("_", 1)[1])] = int(val)
            elif name.startswith("input_double_register_"):
                self.in_double[int(name.rsplit("_", 1)[1])] = float(val)
        if values.get("input_int_register_0") == 24 and "input_double_register_10" in values:
            if not self.script_running:
                self.servo_after_pstop += 1
                return
            pose = self.in_double[0:6]
            self.servo_log.append((time.monotonic(), list(pose), self.in_double[8]))
            self._servo(np.array(pose))
            limit = self.cfg.pstop_after_servo
            if limit is not None and len(self.servo_log) >= limit and self.pstop_count == 0:
                self.protective_stop()

    def _servo(self, pose: np.ndarray) -> None:
        self.servoing = True
        self.motion = None
        dt = self.in_double[8] or 0.002
        self.speed = (pose - self.pose) / dt
        self.pose = pose

    # -- the control script's main loop ------------------------------------------------------

    def tick(self) -> None:
        now = time.monotonic()
        self._update_sensor()
        if self.motion is not None:
            m = self.motion
            s = 1.0 if m.duration <= 0 else min(1.0, (now - m.t0) / m.duration)
            pos = m.start[:3] + s * (m.target[:3] - m.start[:3])
            rots = Rotation.from_rotvec([m.start[3:], m.target[3:]])
            rot = Slerp([0.0, 1.0], rots)([s])[0].as_rotvec()
            new = np.concatenate([pos, rot])
            self.speed = (new - self.pose) * self.cfg.tick_hz
            self.pose = new
            if s >= 1.0:
                self.motion = None
                self.speed = np.zeros(6)
                if m.sync:
                    self.out_int[0] = 2
        elif not self.servoing:
            self.speed = np.zeros(6)
        if not self.script_running or self.pstopped:
            return
        cmd = self.in_int[0]
        if cmd in RT_COMMANDS:
            self._process(cmd)
            self.out_int[0] = 1
        elif cmd == 0:
            self.executing = False
            if self.motion is None or not self.motion.sync:
                self.out_int[0] = 1
        elif not self.executing:
            self.executing = True
            self._process(cmd)

    def _process(self, cmd: int) -> None:
        d, n = self.in_double, self.in_int
        if cmd != 24:
            self.commands.append((time.monotonic(), cmd))
        if cmd == 3:  # moveL: pose d0..5, speed d6, acceleration d7, async i1
            target = np.array(d[0:6])
            speed = max(d[6], 1e-6)
            dist = float(np.linalg.norm(target[:3] - self.pose[:3]))
            self.servoing = False
            sync = n[1] != 1
            self.motion = _Motion(self.pose.copy(), target, time.monotonic(), dist / speed, sync)
            if not sync:
                self.out_int[0] = 2
            return
        if cmd == 6:  # forceMode: type i1, selection i2..7, frame d0..5, wrench d6..11, limits
            fm = {"type": n[1], "selection": n[2:8], "task_frame": d[0:6], "wrench": d[6:12],
                  "limits": d[12:18]}
            if self.force_mode != fm:
                self.force_log.append({"t": time.monotonic(), **fm})
            self.force_mode = fm
            return
        if cmd == 24:
            return  # applied on reception (on_input)
        if cmd == 7:  # forceModeStop (the script also stopl()s)
            self.force_mode = None
            self.motion = None
        elif cmd == 8:  # zeroFtSensor
            if self.cfg.scoop_payloads is not None:
                self.payload = 0.0
                self._update_sensor()
            self.ft_zero = self.raw.copy()
        elif cmd in (16, 33):  # servoStop / stopL: decelerate to rest (at once here)
            if cmd == 16 and len(self.servo_log) > self._servo_seen:
                self._servo_seen = len(self.servo_log)
                loads = self.cfg.scoop_payloads
                if loads:
                    self.payload = float(loads[self.scoops_loaded % len(loads)])
                    self.scoops_loaded += 1
            self.servoing = False
            self.motion = None
            self.speed = np.zeros(6)
        elif cmd == 255:  # stopScript
            self.script_running = False
            self.out_int[0] = 0
            return
        self.out_int[0] = 2

    def snapshot(self) -> dict[str, Any]:
        return {
            "pose": self.pose.tolist(), "speed": self.speed.tolist(),
            "servo_log": list(self.servo_log), "servo_after_pstop": self.servo_after_pstop,
            "commands": list(self.commands), "force_log": list(self.force_log),
            "force_mode": self.force_mode, "pstopped": self.pstopped,
            "pstop_count": self.pstop_count, "script_running": self.script_running,
            "scripts_received": self.scripts_received, "servoing": self.servoing,
            "moving": self.motion is not None, "unlock_refusals": self.unlock_refusals,
            "ft_zero": self.ft_zero.tolist(), "payload": self.payload,
            "scoops_loaded": self.scoops_loaded,
        }


# ---------------------------------------------------------------------------------------------
# Servers


def _recv_exact(sock: socket.socket, n: int) -> bytes:
    buf = b""
    while len(buf) < n:
        chunk = sock.recv(n - len(buf))
        if not chunk:
            raise ConnectionError("closed")
        buf += chunk
    return buf


class _RTDESession:
    def __init__(self, sock: socket.socket, ctl: Controller) -> None:
        self.sock, self.ctl = sock, ctl
        self.send_lock = threading.Lock()
        self.out_names: list[str] = []
        self.out_types: list[str] = []
        self.out_freq = 500.0
        self.inputs: dict[int, tuple[list[str], list[str]]] = {}
        self.streaming = threading.Event()
        self.closed = threading.Event()

    def send(self, kind: int, payload: bytes) -> None:
        with self.send_lock:
            self.sock.sendall(struct.pack(">HB", len(payload) + 3, kind) + payload)

    def run(self) -> None:
        threading.Thread(target=self._stream, daemon=True).start()
        try:
            while True:
                size, kind = struct.unpack(">HB", _recv_exact(self.sock, 3))
                self._handle(kind, _recv_exact(self.sock, size - 3))
        except (ConnectionError, OSError):
            pass
        finally:
            self.closed.set()
            self.streaming.clear()
            self.sock.close()

    def _handle(self, kind: int, body: bytes) -> None:
        if kind == V:
            self.send(V, b"\x01")
        elif kind == v_:
            self.send(v_, struct.pack(">IIII", *CONTROLLER_VERSION))
        elif kind == O:
            self.out_freq = struct.unpack(">d", body[:8])[0]
            self.out_names = [n for n in body[8:].decode().split(",") if n]
            self.out_types = [OUTPUT_TYPES.get(n, "NOT_FOUND") for n in self.out_names]
            self.send(O, b"\x01" + ",".join(self.out_types).encode())
        elif kind == I:
            names = [n for n in body.decode().split(",") if n]
            types = [INPUT_TYPES.get(n, "NOT_FOUND") for n in names]
            rid = len(self.inputs) + 1
            self.inputs[rid] = (names, types)
            self.send(I, bytes([rid]) + ",".join(types).encode())
        elif kind == S:
            self.send(S, b"\x01")
            self.streaming.set()
        elif kind == P:
            self.streaming.clear()
            self.send(P, b"\x01")
        elif kind == U:
            names, types = self.inputs[body[0]]
            off, values = 1, {}
            for name, typ in zip(names, types, strict=True):
                fmt = _FMT[typ]
                vals = struct.unpack_from(fmt, body, off)
                off += struct.calcsize(fmt)
                values[name] = vals[0] if len(vals) == 1 else list(vals)
            with self.ctl.lock:
                self.ctl.on_input(values)

    def _stream(self) -> None:
        next_t = time.monotonic()
        while not self.closed.is_set():
            if not self.streaming.wait(0.05):
                next_t = time.monotonic()
                continue
            with self.ctl.lock:
                vals = [self.ctl.value(n) for n in self.out_names]
            parts = [b"\x01"]
            for typ, val in zip(self.out_types, vals, strict=True):
                fmt = _FMT[typ]
                parts.append(struct.pack(fmt, *val) if isinstance(val, list)
                             else struct.pack(fmt, val))
            try:
                self.send(U, b"".join(parts))
            except OSError:
                return
            next_t += 1.0 / self.out_freq
            delay = next_t - time.monotonic()
            if delay > 0:
                time.sleep(delay)
            else:
                next_t = time.monotonic()


def _dashboard_session(sock: socket.socket, ctl: Controller) -> None:
    f = sock.makefile("rwb", buffering=0)

    def say(text: str) -> None:
        f.write((text + "\n").encode())

    try:
        say("Connected: Universal Robots Dashboard Server")
        for raw in f:
            cmd = raw.decode().strip()
            with ctl.lock:
                if cmd == "PolyscopeVersion":
                    say(POLYSCOPE)
                elif cmd == "get serial number":
                    say(SERIAL)
                elif cmd == "is in remote control":
                    say("true")
                elif cmd == "unlock protective stop":
                    say(ctl.unlock())
                elif cmd == "close safety popup":
                    say("closing safety popup")
                elif cmd == "stop":
                    ctl.script_running = False
                    ctl.out_int[0] = 0
                    say("Stopped")
                elif cmd == "robotmode":
                    say("Robotmode: RUNNING")
                elif cmd == "safetystatus":
                    say("Safetystatus: " + ("PROTECTIVE_STOP" if ctl.pstopped else "NORMAL"))
                elif cmd == "quit":
                    say("Disconnected")
                    break
                else:
                    say(f"could not understand: '{cmd}'")
    except (ConnectionError, OSError):
        pass
    finally:
        sock.close()


def _script_session(sock: socket.socket, ctl: Controller) -> None:
    buf = ""
    try:
        while True:
            chunk = sock.recv(65536)
            if not chunk:
                break
            buf += chunk.decode(errors="replace")
            while "\nend\n" in buf and buf.lstrip().startswith("def "):
                _, buf = buf.split("\nend\n", 1)
                with ctl.lock:
                    ctl.start_script()
    except OSError:
        pass
    finally:
        sock.close()


def _serve(listener: socket.socket, handler: Any, ctl: Controller) -> None:
    while True:
        try:
            conn, _ = listener.accept()
        except OSError:
            return
        conn.setsockopt(socket.IPPROTO_TCP, socket.TCP_NODELAY, 1)
        threading.Thread(target=handler, args=(conn, ctl), daemon=True).start()


def _rtde_handler(sock: socket.socket, ctl: Controller) -> None:
    _RTDESession(sock, ctl).run()


def _tick_loop(ctl: Controller) -> None:
    period = 1.0 / ctl.cfg.tick_hz
    next_t = time.monotonic()
    while True:
        with ctl.lock:
            ctl.tick()
        next_t += period
        delay = next_t - time.monotonic()
        if delay > 0:
            time.sleep(delay)
        else:
            next_t = time.monotonic()


def serve(host: str, cfg: EmulatorConfig, conn: Any) -> None:
    """Process entry point: bind the three ports on ``host``, then answer the control pipe."""
    listeners = []
    try:
        for port in (29999, 30004, 30003):
            s = socket.socket(socket.AF_INET, socket.SOCK_STREAM)
            s.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)
            s.bind((host, port))
            s.listen(8)
            listeners.append(s)
    except OSError as err:
        conn.send(("bind-error", str(err)))
        return
    ctl = Controller(cfg)
    for s, handler in zip(listeners, (_dashboard_session, _rtde_handler, _script_session),
                          strict=True):
        threading.Thread(target=_serve, args=(s, handler, ctl), daemon=True).start()
    threading.Thread(target=_tick_loop, args=(ctl,), daemon=True).start()
    conn.send(("ready", host))
    while True:
        try:
            msg = conn.recv()
        except EOFError:
            return
        op, args = msg[0], msg[1:]
        with ctl.lock:
            if op == "snapshot":
                conn.send(ctl.snapshot())
            elif op == "set_payload":
                ctl.payload = float(args[0])
                conn.send(True)
            elif op == "protective_stop":
                ctl.protective_stop()
                conn.send(True)
            elif op == "close":
                conn.send(True)
                return
            else:
                conn.send(("unknown", op))


class EmulatorHandle:
    """The test side: start an emulator process on a fresh loopback address, query, stop it."""

    def __init__(self, cfg: EmulatorConfig | None = None) -> None:
        self.cfg = cfg or EmulatorConfig()
        ctx = mp.get_context("spawn")
        rnd = random.Random()
        for _ in range(20):
            host = f"127.{rnd.randint(1, 254)}.{rnd.randint(0, 255)}.{rnd.randint(1, 254)}"
            parent, child = ctx.Pipe()
            proc = ctx.Process(target=serve, args=(host, self.cfg, child), daemon=True)
            proc.start()
            if not parent.poll(60):
                proc.kill()
                raise RuntimeError("the UR emulator did not start within 60 s")
            status = parent.recv()
            if status[0] == "ready":
                self.host, self.proc, self.conn = host, proc, parent
                return
            proc.join(5)
        raise RuntimeError("no free loopback address for the UR emulator")

    def call(self, op: str, *args: Any) -> Any:
        self.conn.send((op, *args))
        return self.conn.recv()

    def snapshot(self) -> dict[str, Any]:
        snap: dict[str, Any] = self.call("snapshot")
        return snap

    def close(self) -> None:
        try:
            self.call("close")
        except (OSError, EOFError):
            pass
        self.proc.join(5)
        if self.proc.is_alive():
            self.proc.kill()
            self.proc.join(5)
