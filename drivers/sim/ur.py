"""A simulated Universal Robots controller: Dashboard server, secondary interface and RTDE on
loopback sockets, with the simulated arm of a ``SimScene`` behind them.

Built from Universal Robots' published definitions, so that UR's own clients can talk to it:
the RTDE guide's output table (every variable with its type; ``ur-rtde``'s receive interface asks
for 58 at once and refuses a controller that answers NOT_FOUND to any), the Dashboard server's
command replies, the secondary interface's robot messages. The arm is a wrapped
``drivers.sim.robot.SimRobot``, so a simulated UR cell measures the same world as ``sim.yaml``.

Ports: ``port`` None gives three free ports; ``port`` P serves the Dashboard on P, the secondary
interface on P + 3 and RTDE on P + 5, so P = 29999 is the controller's own 29999/30002/30004
(what ``ur-rtde`` dials: it takes no port, so a second simulator needs another loopback address
such as 127.0.0.2).

What the secondary interface runs: a program ``def name(): ... end`` (or one bare statement)
made of ``movej([six joint angles], a=.., v=..)``, ``write_output_integer_register(n, value)``
and ``stopj(a)``; anything else is answered, as the controller does, with a runtime-exception
robot message, and nothing moves. A new program replaces a running one. ``movej`` honours ``v``
(the leading joint's speed, up to the arm's maximum) and scales the acceleration with it.

Not simulated: the robot-state packets the real secondary interface streams at 10 Hz (only
robot messages are sent), TCP pose and forces (zeros), RTDE inputs beyond their setup.
"""
from __future__ import annotations

import math
import re
import select
import socket
import struct
import threading
import time
from typing import Annotated, Any, Callable

import numpy as np
from annotated_types import Ge

from drivers.base import DriverError, LimitError, RobotFault
from drivers.motion import MotionModel
from drivers.registry import DriverContext
from drivers.sim.robot import SimRobot, SimRobotOptions
from drivers.sim.servers import DeviceSimulator, SimulatorOptions
from drivers.ur import rtde, secondary
from drivers.ur.robot import ROBOT_MODES, RUNTIME_STATES, SAFETY_MODES
from solver.schema import Int, Text

MoveNumber = Annotated[Int, Ge(1)] | None

# ------------------------------------------------------------------ the RTDE guide's tables

def _outputs() -> dict[str, str]:
    table = {
        "timestamp": "DOUBLE", "target_q": "VECTOR6D", "target_qd": "VECTOR6D", "target_qdd": "VECTOR6D",
        "target_current": "VECTOR6D", "target_moment": "VECTOR6D", "actual_q": "VECTOR6D",
        "actual_qd": "VECTOR6D", "actual_current": "VECTOR6D", "actual_current_window": "VECTOR6D",
        "joint_control_output": "VECTOR6D", "actual_TCP_pose": "VECTOR6D", "actual_TCP_speed": "VECTOR6D",
        "actual_TCP_force": "VECTOR6D", "target_TCP_pose": "VECTOR6D", "target_TCP_speed": "VECTOR6D",
        "actual_digital_input_bits": "UINT64", "joint_temperatures": "VECTOR6D",
        "actual_execution_time": "DOUBLE", "robot_mode": "INT32", "joint_mode": "VECTOR6INT32",
        "safety_mode": "INT32", "safety_status": "INT32", "actual_tool_accelerometer": "VECTOR3D",
        "speed_scaling": "DOUBLE", "target_speed_fraction": "DOUBLE", "actual_momentum": "DOUBLE",
        "actual_main_voltage": "DOUBLE", "actual_robot_voltage": "DOUBLE", "actual_robot_current": "DOUBLE",
        "actual_joint_voltage": "VECTOR6D", "actual_digital_output_bits": "UINT64", "runtime_state": "UINT32",
        "elbow_position": "VECTOR3D", "elbow_velocity": "VECTOR3D", "robot_status_bits": "UINT32",
        "safety_status_bits": "UINT32", "analog_io_types": "UINT32", "standard_analog_input0": "DOUBLE",
        "standard_analog_input1": "DOUBLE", "standard_analog_output0": "DOUBLE",
        "standard_analog_output1": "DOUBLE", "io_current": "DOUBLE", "euromap67_input_bits": "UINT32",
        "euromap67_output_bits": "UINT32", "euromap67_24V_voltage": "DOUBLE", "euromap67_24V_current": "DOUBLE",
        "tool_mode": "UINT32", "tool_analog_input_types": "UINT32", "tool_analog_input0": "DOUBLE",
        "tool_analog_input1": "DOUBLE", "tool_output_voltage": "INT32", "tool_output_current": "DOUBLE",
        "tool_temperature": "DOUBLE", "tcp_force_scalar": "DOUBLE", "output_bit_registers0_to_31": "UINT32",
        "output_bit_registers32_to_63": "UINT32", "actual_robot_energy_consumed": "DOUBLE",
        "actual_robot_braking_energy_dissipated": "DOUBLE", "encoder0_raw": "INT32", "encoder1_raw": "INT32",
        "tool_output_mode": "UINT8", "tool_digital_output0_mode": "UINT8", "tool_digital_output1_mode": "UINT8",
        "joint_position_deviation_ratio": "DOUBLE", "collision_detection_ratio": "DOUBLE",
        "ft_raw_wrench": "VECTOR6D", "wrench_calc_from_currents": "VECTOR6D", "payload": "DOUBLE",
        "payload_cog": "VECTOR3D", "payload_inertia": "VECTOR6D", "script_control_line": "UINT32",
        "time_scale_source": "INT32", "actual_current_as_torque": "VECTOR6D",
    }
    table.update({f"output_bit_register_{i}": "BOOL" for i in range(64, 128)})
    table.update({f"output_int_register_{i}": "INT32" for i in range(48)})
    table.update({f"output_double_register_{i}": "DOUBLE" for i in range(48)})
    table.update({f"input_bit_registers{a}_to_{b}": "UINT32" for a, b in ((0, 31), (32, 63))})
    table.update({f"input_bit_register_{i}": "BOOL" for i in range(64, 128)})
    table.update({f"input_int_register_{i}": "INT32" for i in range(48)})
    table.update({f"input_double_register_{i}": "DOUBLE" for i in range(48)})
    return table


def _inputs() -> dict[str, str]:
    table = {
        "speed_slider_mask": "UINT32", "speed_slider_fraction": "DOUBLE",
        "standard_digital_output_mask": "UINT8", "standard_digital_output": "UINT8",
        "configurable_digital_output_mask": "UINT8", "configurable_digital_output": "UINT8",
        "tool_digital_output_mask": "UINT8", "tool_digital_output": "UINT8",
        "standard_analog_output_mask": "UINT8", "standard_analog_output_type": "UINT8",
        "standard_analog_output_0": "DOUBLE", "standard_analog_output_1": "DOUBLE",
        "input_bit_registers0_to_31": "UINT32", "input_bit_registers32_to_63": "UINT32",
        "external_force_torque": "VECTOR6D",
    }
    table.update({f"input_bit_register_{i}": "BOOL" for i in range(64, 128)})
    table.update({f"input_int_register_{i}": "INT32" for i in range(48)})
    table.update({f"input_double_register_{i}": "DOUBLE" for i in range(48)})
    return table


OUTPUTS, INPUTS = _outputs(), _inputs()
MAX_RECIPE_NAMES = 2048              # bytes of variable names in one setup (RTDE guide)
MAX_CONNECTIONS = 8                  # per port
MAX_LINE = 4096                      # a Dashboard command
MAX_SCRIPT = 65536                   # URScript buffered on the secondary interface
SAFETY_BITS = {1: 1 << 0, 2: 1 << 1, 3: 1 << 2, 4: 1 << 3, 5: 1 << 4, 6: (1 << 5) | (1 << 7),
               7: (1 << 6) | (1 << 7), 8: 1 << 8, 9: 1 << 9, 12: 1 << 4, 13: 1 << 4}
POWER_OFF, IDLE, RUNNING = 3, 5, 7
NORMAL, PROTECTIVE_STOP, ROBOT_EMERGENCY_STOP = 1, 3, 7
STOPPED, PLAYING = 1, 2
URSCRIPT_DEFAULT_A, URSCRIPT_DEFAULT_V = 1.4, 1.05      # movej's defaults (rad/s^2, rad/s)

_NUMBER = r"[-+]?(?:\d+\.?\d*|\.\d+)(?:[eE][-+]?\d+)?"
_MOVEJ = re.compile(rf"movej\(\s*\[([^\]]*)\]\s*((?:,\s*[avtr]\s*=\s*{_NUMBER}\s*)*)\)")
_KWARG = re.compile(rf"([avtr])\s*=\s*({_NUMBER})")
_WRITE_INT = re.compile(rf"write_output_integer_register\(\s*(\d+)\s*,\s*({_NUMBER})\s*\)")
_STOPJ = re.compile(rf"stopj\(\s*({_NUMBER})\s*\)")


class UrSimulatorOptions(SimulatorOptions):
    """``simulation.devices.ur``: fault injection (the N-th movej, 1-based, counted since the
    simulator started), the controller's identity and mode."""

    protective_stop_at_move: MoveNumber = None     # stops halfway, safety mode PROTECTIVE_STOP
    estop_at_move: MoveNumber = None               # stops halfway, ROBOT_EMERGENCY_STOP, power off
    power_off_at_move: MoveNumber = None           # stops halfway, robot mode POWER_OFF
    disconnect_at_move: MoveNumber = None          # drops every client connection; the move completes
    script_error_at_move: MoveNumber = None        # a runtime exception instead of the move
    serial: Text = "20185500571"
    model: Text = "UR5"
    polyscope_version: Text = "5.11.1.108318"
    remote_control: bool = True                    # False: scripts are ignored, as in Local mode
    unlock_delay_s: Annotated[float, Ge(0)] = 5.0  # a protective stop cannot be unlocked sooner
    max_speed_deg_s: Annotated[float, Ge(1)] = 180.0
    max_accel_deg_s2: Annotated[float, Ge(1)] = 800.0


def _shut(connections: list[socket.socket]) -> None:
    for conn in connections:
        try:
            conn.shutdown(socket.SHUT_RDWR)
        except OSError:
            pass


class _Server:
    """One listening port: accepts up to MAX_CONNECTIONS sessions, each on its own thread."""

    def __init__(self, host: str, port: int, session: Callable[[socket.socket], None], name: str) -> None:
        self.listener = socket.create_server((host, port), reuse_port=False)
        self.listener.settimeout(0.2)
        self.port = self.listener.getsockname()[1]
        self._session, self._name = session, name
        self._closing = threading.Event()
        self._lock = threading.Lock()
        self.clients: set[socket.socket] = set()
        self._threads: list[threading.Thread] = []
        self._accept = threading.Thread(target=self._serve, daemon=True, name=f"ur-sim-{name}")
        self._accept.start()

    def _serve(self) -> None:
        while not self._closing.is_set():
            try:
                conn, _ = self.listener.accept()
            except socket.timeout:
                continue
            except OSError:
                return
            with self._lock:
                self._threads = [t for t in self._threads if t.is_alive()]
                if len(self.clients) >= MAX_CONNECTIONS:
                    conn.close()
                    continue
                self.clients.add(conn)
            thread = threading.Thread(target=self._run, args=(conn,), daemon=True, name=f"ur-sim-{self._name}-c")
            self._threads.append(thread)
            thread.start()

    def _run(self, conn: socket.socket) -> None:
        try:
            self._session(conn)
        except (OSError, ValueError, struct.error, rtde.RtdeError, secondary.SecondaryError):
            pass
        finally:
            with self._lock:
                self.clients.discard(conn)
            conn.close()

    def connections(self) -> list[socket.socket]:
        """The client connections open now."""
        with self._lock:
            return list(self.clients)

    def sever(self) -> None:
        """Drop every client connection (a cable pulled); keep listening."""
        _shut(self.connections())

    def close(self) -> None:
        self._closing.set()
        self.sever()
        self._accept.join(timeout=2.0)
        self.listener.close()
        for thread in list(self._threads):
            thread.join(timeout=2.0)


class UrSimulator(DeviceSimulator):
    """A UR controller on loopback: Dashboard server, secondary interface, RTDE (module doc)."""

    name = "ur"
    role = "robot"
    interface = "ur"
    Options = UrSimulatorOptions
    default_robot = "ur5"

    def __init__(self, context: DriverContext, options: SimulatorOptions | None = None,
                 inner: dict[str, Any] | None = None, host: str = "127.0.0.1",
                 port: int | None = None) -> None:
        super().__init__(context, options, inner, host, port)
        opts = self.options
        assert isinstance(opts, UrSimulatorOptions)
        self.opts = opts
        n = context.robot.n_joints
        if n != 6:
            raise DriverError(f"a Universal Robots arm has 6 joints, the robot model {n}")
        arm_options = SimRobotOptions(speed_deg_s=[opts.max_speed_deg_s], accel_deg_s2=[opts.max_accel_deg_s2],
                                      **(inner or {}))
        self._arm = SimRobot(context, arm_options)
        self._motion = MotionModel.of([opts.max_speed_deg_s] * n, [opts.max_accel_deg_s2] * n, arm_options.settle_s)
        self._lock = threading.RLock()
        self.robot_mode, self.safety_mode, self.runtime_state = RUNNING, NORMAL, STOPPED
        self.remote_control = opts.remote_control
        self.int_registers = [0] * 48
        self.double_registers = [0.0] * 48
        self.scripts: list[str] = []             # every program received, in order
        self.errors: list[str] = []              # every runtime exception sent
        self.moves = 0
        self._program_name = "<unnamed>"
        self._protective_at = 0.0                # time.monotonic() of the last protective stop
        self._program: threading.Thread | None = None
        self._abort = threading.Event()
        self._t0 = time.monotonic()
        self._servers: list[_Server] = []
        self._secondaries: set[socket.socket] = set()
        version = [int(p) for p in re.findall(r"\d+", opts.polyscope_version)[:4]]
        self.version = tuple((version + [0, 0, 0, 0])[:4])

    # ------------------------------------------------------------------------- lifecycle
    def start(self) -> None:
        self._arm.connect()
        base = self.port
        ports = (0, 0, 0) if not base else (base, base + 3, base + 5)
        try:
            for port, session, name in zip(ports, (self._dashboard, self._secondary, self._rtde),
                                           ("dashboard", "secondary", "rtde")):
                self._servers.append(_Server(self.host, port, session, name))
        except OSError:
            self.close()
            raise

    def close(self) -> None:
        self._abort.set()
        self._arm.stop()
        for server in self._servers:
            server.close()
        self._servers = []
        program = self._program
        if program is not None:
            program.join(timeout=5.0)
        self._arm.close()

    @property
    def ports(self) -> tuple[int, int, int]:
        """(dashboard, secondary, rtde) as bound."""
        dash, sec, rt = (s.port for s in self._servers)
        return dash, sec, rt

    def driver_options(self) -> dict[str, Any]:
        dash, sec, rt = self.ports
        return {"host": self.host, "dashboard_port": dash, "secondary_port": sec, "rtde_port": rt}

    # ------------------------------------------------------------------ operator actions
    def press_estop(self) -> None:
        with self._lock:
            self.safety_mode, self.robot_mode = ROBOT_EMERGENCY_STOP, POWER_OFF
        self._abort_program()

    def release_estop(self) -> None:
        """The E-stop button released: safety normal, the arm stays powered off."""
        with self._lock:
            if self.safety_mode in (6, ROBOT_EMERGENCY_STOP):
                self.safety_mode = NORMAL

    def protective_stop(self) -> None:
        with self._lock:
            self.safety_mode, self._protective_at = PROTECTIVE_STOP, time.monotonic()
        self._abort_program()

    def unlock_protective_stop(self) -> None:
        with self._lock:
            if self.safety_mode == PROTECTIVE_STOP:
                self.safety_mode = NORMAL

    def power_off(self) -> None:
        with self._lock:
            self.robot_mode = POWER_OFF
        self._abort_program()

    def power_on(self) -> None:
        """Power on and release the brakes (what the pendant's ON / START do)."""
        with self._lock:
            if self.safety_mode in (NORMAL, 2) and self.robot_mode in (POWER_OFF, 4, IDLE):
                self.robot_mode = RUNNING

    def sever_connections(self) -> None:
        """Drop every client connection of every port at one instant (a cable pulled): all are
        taken before any is shut, so a client that reconnects when it notices the first drop
        keeps its new connections (severed a port at a time, a reconnect on a busy machine was
        sometimes cut by the later ports' turn, and the campaign paused as disconnected)."""
        _shut([conn for server in self._servers for conn in server.connections()])

    # ----------------------------------------------------------------------- state
    def _values(self) -> dict[str, Any]:
        """The live values of the RTDE variables that are not constant zeros."""
        # one snapshot: a program writes its registers under this lock after its move has
        # ended, so a package never shows a move's done register with the arm short of its end
        with self._lock:
            mode, safety, runtime = self.robot_mode, self.safety_mode, self.runtime_state
            ints, doubles = list(self.int_registers), list(self.double_registers)
            q = tuple(math.radians(v) for v in self._arm.read_joints())
        powered = mode in (4, IDLE, 6, RUNNING)
        values: dict[str, Any] = {
            "timestamp": time.monotonic() - self._t0, "target_q": q, "actual_q": q,
            "robot_mode": mode, "safety_mode": safety, "safety_status": safety, "runtime_state": runtime,
            "joint_mode": (254 if mode == RUNNING else 255 if powered else 239,) * 6,
            "robot_status_bits": (1 if powered else 0) | (2 if runtime == PLAYING else 0),
            "safety_status_bits": SAFETY_BITS.get(safety, 0) | ((1 << 10) if 3 <= safety <= 9 else 0),
            "speed_scaling": 1.0, "target_speed_fraction": 1.0, "joint_temperatures": (30.0,) * 6,
            "actual_main_voltage": 48.0, "actual_robot_voltage": 48.0 if powered else 0.0,
        }
        values.update({f"output_int_register_{i}": v for i, v in enumerate(ints)})
        values.update({f"output_double_register_{i}": v for i, v in enumerate(doubles)})
        return values

    # --------------------------------------------------------------------- Dashboard
    def _dashboard(self, conn: socket.socket) -> None:
        conn.sendall(b"Connected: Universal Robots Dashboard Server\n")
        buffer = b""
        while True:
            while b"\n" not in buffer:
                if len(buffer) > MAX_LINE:
                    return                          # a line no client sends: hang up
                chunk = conn.recv(MAX_LINE)
                if not chunk:
                    return
                buffer += chunk
            raw, _, buffer = buffer.partition(b"\n")
            command = raw.decode("utf-8", "replace").strip()
            reply = self._dashboard_reply(command)
            conn.sendall(reply.encode() + b"\n")
            if command == "quit":
                return

    def _dashboard_reply(self, command: str) -> str:
        opts = self.opts
        with self._lock:
            mode, safety = ROBOT_MODES[self.robot_mode], SAFETY_MODES[self.safety_mode]
            runtime = RUNTIME_STATES[self.runtime_state]
        if command == "PolyscopeVersion":
            return f"URSoftware {opts.polyscope_version} (Dec 06 2021)"
        if command == "get serial number":
            return opts.serial
        if command == "get robot model":
            return opts.model
        if command == "robotmode":
            return f"Robotmode: {mode}"
        if command == "safetymode":
            return f"Safetymode: {safety}"
        if command == "safetystatus":
            return f"Safetystatus: {safety}"
        if command == "is in remote control":
            return "true" if self.remote_control else "false"
        if command == "programState":
            return f"{runtime} {self._program_name}"
        if command == "running":
            return f"Program running: {'true' if runtime == 'PLAYING' else 'false'}"
        if command == "power on":
            with self._lock:
                if self.safety_mode in (NORMAL, 2) and self.robot_mode == POWER_OFF:
                    self.robot_mode = IDLE
            return "Powering on"
        if command == "power off":
            self.power_off()
            return "Powering off"
        if command == "brake release":
            with self._lock:
                if self.safety_mode in (NORMAL, 2) and self.robot_mode in (4, IDLE):
                    self.robot_mode = RUNNING
            return "Brake releasing"
        if command == "unlock protective stop":
            with self._lock:
                if self.safety_mode != PROTECTIVE_STOP:
                    return "Cannot unlock protective stop: the robot is not protective stopped"
                if time.monotonic() - self._protective_at < opts.unlock_delay_s:
                    return ("Cannot unlock protective stop until 5s after occurrence. "
                            "Always inspect cause of protective stop before unlocking")
                self.safety_mode = NORMAL
            return "Protective stop releasing"
        if command == "close safety popup":
            return "closing safety popup"
        if command == "close popup":
            return "closing popup"
        if command == "stop":
            self._abort_program()
            return "Stopped"
        if command == "quit":
            return "Disconnected"
        return f"could not understand: '{command}'"

    # ------------------------------------------------------------ secondary interface
    def _secondary(self, conn: socket.socket) -> None:
        major, minor, bugfix, build = self.version
        conn.sendall(secondary.pack_message(self._stamp(), -2, secondary.MSG_VERSION,
                                            struct.pack(">b", 9) + b"URControl"
                                            + struct.pack(">BBii", major, minor, bugfix, build)
                                            + b"06-12-2021, 10:00:00"))
        with self._lock:
            self._secondaries.add(conn)
        try:
            buffer = ""
            while True:
                chunk = conn.recv(8192)
                if not chunk:
                    return
                buffer += chunk.decode("utf-8", "replace")
                if len(buffer) > MAX_SCRIPT:
                    self._error(0, 0, f"script longer than {MAX_SCRIPT} bytes")
                    return
                while True:
                    program, buffer = _take_program(buffer)
                    if program is None:
                        break
                    self._run_script(program)
        finally:
            with self._lock:
                self._secondaries.discard(conn)

    def _stamp(self) -> int:
        return int((time.monotonic() - self._t0) * 1e6)

    def _error(self, line: int, column: int, text: str) -> None:
        """A runtime exception robot message to every secondary client (as the controller does)."""
        packet = secondary.runtime_exception(self._stamp(), line, column, text)
        with self._lock:
            self.errors.append(text)
            clients = list(self._secondaries)
        for conn in clients:
            try:
                conn.sendall(packet)
            except OSError:
                pass

    def _run_script(self, program: str) -> None:
        with self._lock:
            self.scripts.append(program)
            if not self.remote_control:
                return                                   # Local mode: the controller ignores it
        statements, problem = _parse(program)
        if problem is not None:
            self._error(*problem)
            return
        self._abort_program()
        with self._lock:
            self._abort.clear()
            name = re.match(r"\s*def\s+(\w+)", program)
            self._program_name = name.group(1) if name else "<unnamed>"
            self.runtime_state = PLAYING
            self._program = threading.Thread(target=self._execute, args=(statements,), daemon=True,
                                             name="ur-sim-program")
            self._program.start()

    def _abort_program(self) -> None:
        program = self._program
        if program is not None and program.is_alive() and program is not threading.current_thread():
            self._abort.set()
            self._arm.stop()
            program.join(timeout=10.0)

    def _execute(self, statements: list[tuple[int, str, tuple[float, ...]]]) -> None:
        try:
            for line, kind, args in statements:
                if self._abort.is_set():
                    return
                if kind == "movej" and not self._movej(line, args):
                    return
                if kind == "write_int":
                    with self._lock:
                        self.int_registers[int(args[0])] = int(args[1])
                if kind == "stopj":
                    self._arm.stop()
        finally:
            with self._lock:
                self.runtime_state = STOPPED

    def _movej(self, line: int, args: tuple[float, ...]) -> bool:
        """Run one movej (joints rad, a, v); False if the program ends here."""
        opts = self.opts
        target = np.degrees(np.asarray(args[:6]))
        v_deg = math.degrees(args[7])
        with self._lock:
            if self.robot_mode != RUNNING or self.safety_mode not in (NORMAL, 2):
                ready = False
            else:
                ready = True
                self.moves += 1
            n = self.moves
        if not ready:
            self._error(line, 1, f"movej: the robot cannot move (robot mode {ROBOT_MODES[self.robot_mode]}, "
                                 f"safety {SAFETY_MODES[self.safety_mode]})")
            return False
        if n == opts.script_error_at_move:
            self._error(line, 1, "movej: runtime error (injected fault)")
            return False
        if n == opts.disconnect_at_move:
            self.sever_connections()
        stop_kind = next((kind for kind, at in (("protective", opts.protective_stop_at_move),
                                                ("estop", opts.estop_at_move),
                                                ("power_off", opts.power_off_at_move)) if at == n), None)
        scale = min(1.0, max(v_deg / opts.max_speed_deg_s, 1e-6))
        start = self._arm.read_joints()
        duration = self._motion.scaled(scale).duration(start, target)
        try:
            self._arm.move_to(target, duration / 2 if stop_kind else duration * 2 + 1.0, speed_scale=scale)
        except LimitError as exc:
            self._error(line, 1, f"movej: {exc}")
            return False
        except RobotFault as fault:
            if fault.code == "timeout" and stop_kind is not None:
                with self._lock:
                    if stop_kind == "protective":
                        self.safety_mode, self._protective_at = PROTECTIVE_STOP, time.monotonic()
                    elif stop_kind == "estop":
                        self.safety_mode, self.robot_mode = ROBOT_EMERGENCY_STOP, POWER_OFF
                    else:
                        self.robot_mode = POWER_OFF
            self._arm.reset_fault()
            return False
        return True

    # ------------------------------------------------------------------------- RTDE
    def _rtde(self, conn: socket.socket) -> None:
        recipe: tuple[int, list[str], list[str]] | None = None
        inputs = 0
        started, period, next_send = False, 1.0, 0.0
        while True:
            wait = max(next_send - time.monotonic(), 0.0) if started else 1.0
            readable, _, _ = select.select([conn], [], [], wait)
            if readable:
                kind, body = rtde.read_packet(conn)
                if kind == rtde.REQUEST_PROTOCOL_VERSION:
                    ok = len(body) >= 2 and struct.unpack(">H", body[:2])[0] == rtde.PROTOCOL_VERSION
                    conn.sendall(rtde.pack(kind, b"\x01" if ok else b"\x00"))
                elif kind == rtde.GET_URCONTROL_VERSION:
                    conn.sendall(rtde.pack(kind, struct.pack(">IIII", *self.version)))
                elif kind == rtde.CONTROL_PACKAGE_SETUP_OUTPUTS:
                    frequency = struct.unpack(">d", body[:8])[0] if len(body) >= 8 else 0.0
                    names = [n for n in body[8:8 + MAX_RECIPE_NAMES].decode("ascii", "replace").split(",") if n]
                    types = [OUTPUTS.get(n, rtde.NOT_FOUND) for n in names]
                    good = bool(names) and rtde.NOT_FOUND not in types and 1 <= frequency <= 500 \
                        and len(body) - 8 <= MAX_RECIPE_NAMES
                    if good:
                        recipe, period = (1, names, types), 1.0 / frequency
                    conn.sendall(rtde.pack(kind, bytes([1 if good else 0]) + ",".join(types).encode()))
                elif kind == rtde.CONTROL_PACKAGE_SETUP_INPUTS:
                    names = [n for n in body[:MAX_RECIPE_NAMES].decode("ascii", "replace").split(",") if n]
                    types = [INPUTS.get(n, rtde.NOT_FOUND) for n in names]
                    inputs += 1
                    good = bool(names) and rtde.NOT_FOUND not in types
                    conn.sendall(rtde.pack(kind, bytes([1 + inputs if good else 0]) + ",".join(types).encode()))
                elif kind == rtde.CONTROL_PACKAGE_START:
                    started = recipe is not None
                    next_send = time.monotonic()
                    conn.sendall(rtde.pack(kind, b"\x01" if started else b"\x00"))
                elif kind == rtde.CONTROL_PACKAGE_PAUSE:
                    started = False
                    conn.sendall(rtde.pack(kind, b"\x01"))
                # data packages of an input recipe (and anything else) are taken and ignored
            if started and recipe is not None and time.monotonic() >= next_send:
                recipe_id, names, types = recipe
                values = self._values()
                data = [values.get(n, _zero(t)) for n, t in zip(names, types)]
                conn.sendall(rtde.pack(rtde.DATA_PACKAGE, bytes([recipe_id]) + rtde.encode_values(types, data)))
                next_send = max(next_send + period, time.monotonic() - period)


def _zero(kind: str) -> Any:
    code = rtde.TYPE_CODES[kind]
    if code[0].isdigit():
        return (0.0 if code[1] == "d" else 0,) * int(code[0])
    return 0.0 if code == "d" else False if code == "?" else 0


def _take_program(buffer: str) -> tuple[str | None, str]:
    """The first complete program in ``buffer`` (a ``def``/``sec`` block through its ``end``,
    or one line) and the rest; (None, buffer) while it is incomplete."""
    stripped = buffer.lstrip()
    if not stripped:
        return None, ""
    if re.match(r"(def|sec)\s", stripped):
        lines = stripped.split("\n")
        for i, line in enumerate(lines[1:], start=1):
            if line.strip() == "end" and not line.startswith((" ", "\t")) and i < len(lines) - 1:
                return "\n".join(lines[:i + 1]) + "\n", "\n".join(lines[i + 1:])
        return None, buffer
    if "\n" not in stripped:
        return None, buffer
    line, _, rest = stripped.partition("\n")
    return line + "\n", rest


def _parse(program: str) -> tuple[list[tuple[int, str, tuple[float, ...]]], tuple[int, int, str] | None]:
    """The statements the simulator runs, or the runtime exception (line, column, text) the
    controller would send for the first one it cannot."""
    lines = program.rstrip("\n").split("\n")
    body = list(enumerate(lines, start=1))
    if re.match(r"\s*(def|sec)\s+\w+\(\):\s*$", lines[0]):
        body = body[1:-1]
    out: list[tuple[int, str, tuple[float, ...]]] = []
    for number, raw in body:
        text = raw.strip()
        if not text or text.startswith("#"):
            continue
        if (m := _MOVEJ.fullmatch(text)) is not None:
            joints = [float(v) for v in m.group(1).split(",") if v.strip()] if m.group(1).strip() else []
            kwargs = {k: float(v) for k, v in _KWARG.findall(m.group(2))}
            if len(joints) != 6:
                return [], (number, 1, f"movej: expected 6 joint positions, got {len(joints)}")
            out.append((number, "movej", tuple(joints) + (kwargs.get("a", URSCRIPT_DEFAULT_A),
                                                          kwargs.get("v", URSCRIPT_DEFAULT_V))))
        elif (m := _WRITE_INT.fullmatch(text)) is not None:
            register, value = int(m.group(1)), float(m.group(2))
            if not 0 <= register < 48 or value != int(value) or abs(value) >= 2 ** 31:
                return [], (number, 1, f"write_output_integer_register: bad argument in {text!r}")
            out.append((number, "write_int", (register, value)))
        elif (m := _STOPJ.fullmatch(text)) is not None:
            out.append((number, "stopj", (float(m.group(1)),)))
        else:
            word = re.match(r"[A-Za-z_]\w*", text)
            what = f"name '{word.group(0)}' is not defined" if word else "syntax error"
            return [], (number, 1, f"compile_error: {what}: {text[:80]}")
    return out, None
