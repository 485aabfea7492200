"""Checked access to a Dynamixel bus, with one choke point for every goal.

:class:`GoalGuard` is the only place a goal value is turned into what goes on the wire: it
clamps goal positions to the rig's tick limits and goal currents to the tension cap, and every
goal path of :class:`ServoBus` (sync write, single write) goes through it. The generic
:meth:`ServoBus.write` refuses goal registers, so there is no way around the guard.

Every transaction checks the communication result and the status packet's error byte:

* no reply / corrupt reply / servo-reported CRC error: retried ``retries`` times, then
  :class:`~.errors.ServoCommError` naming the servo;
* hardware alert (bit 7): Hardware Error Status (70) is read and :class:`~.errors.ServoAlarm`
  raised, naming the servo and the error;
* any other status error (access, data limit, ...): :class:`~.errors.ServoPacketError`.

:class:`DynamixelBus` talks to real servos (or the emulator) through dynamixel-sdk;
:class:`DryRunBus` opens nothing and records the packets it would send.
"""

from __future__ import annotations

import contextlib
import dataclasses
import logging
import math
from typing import Callable, Iterable, Iterator, Mapping

from . import protocol
from .errors import ConfigMismatch, ServoAlarm, ServoCommError, ServoPacketError
from .rig import GOAL_REGISTERS, ControlTable, Register, Rig

__all__ = ["COMM_SUCCESS", "DryRunBus", "DynamixelBus", "GoalGuard", "ServoBus", "ServoState", "bus_for_rig"]

logger = logging.getLogger(__name__)

try:
    import termios

    PORT_ERRORS: tuple[type[Exception], ...] = (OSError, termios.error)
except ImportError:  # pragma: no cover - no termios on Windows
    PORT_ERRORS = (OSError,)
"""What a failing serial port raises inside dynamixel-sdk: OSError (pyserial's
SerialException is one) and termios.error (a flush on a vanished device)."""

COMM_SUCCESS = 0
COMM_TEXT = {
    0: "success",
    -1000: "port busy",
    -1001: "failed to transmit the instruction packet",
    -1002: "failed to receive the status packet",
    -2000: "incorrect instruction packet",
    -3000: "still receiving the status packet",
    -3001: "no status packet (timeout)",
    -3002: "corrupt status packet",
    -9000: "not available with this protocol",
}


def comm_text(result: int) -> str:
    """Text of a dynamixel-sdk communication result code."""
    return COMM_TEXT.get(result, f"communication result {result}")


class GoalGuard:
    """The single choke point for goals: clamp to the rig's limits before anything is sent.

    Parameters
    ----------
    position_limits : mapping of int to (int, int)
        Servo ID -> (low, high) goal-position limits [ticks].
    current_limits : mapping of int to int
        Servo ID -> largest Goal Current [register units].
    """

    def __init__(self, position_limits: Mapping[int, tuple[int, int]], current_limits: Mapping[int, int]) -> None:
        self._position = {int(k): (int(lo), int(hi)) for k, (lo, hi) in position_limits.items()}
        self._current = {int(k): int(v) for k, v in current_limits.items()}
        for k, (lo, hi) in self._position.items():
            if lo > hi:
                raise ValueError(f"GoalGuard: servo {k} position limits ({lo}, {hi}) are reversed")
        self.clamped = 0
        """How many goals had to be clamped (each is also logged as a warning)."""

    @classmethod
    def from_rig(cls, rig: Rig) -> "GoalGuard":
        """Guard with the rig's travel (tick) limits and tension caps."""
        return cls({s.servo_id: rig.tick_limits(k) for k, s in enumerate(rig.strings)},
                   {s.servo_id: rig.goal_current_units(k) for k, s in enumerate(rig.strings)})

    def position_limits(self, servo_id: int) -> tuple[int, int]:
        """(low, high) goal-position limits of a servo [ticks]."""
        try:
            return self._position[servo_id]
        except KeyError:
            raise ValueError(f"servo {servo_id} is not part of the rig; refusing to send it a goal") from None

    def position(self, servo_id: int, ticks: float) -> int:
        """Goal position as it may be sent [ticks]: rounded, and clamped to the limits.

        Raises
        ------
        ValueError
            For an unknown servo or a non-finite goal (a bug upstream; nothing is sent).
        """
        lo, hi = self.position_limits(servo_id)
        value = float(ticks)
        if not math.isfinite(value):
            raise ValueError(f"servo {servo_id}: goal position {ticks!r} is not finite; nothing sent")
        goal = int(round(value))
        if goal < lo or goal > hi:
            self.clamped += 1
            clamped = min(max(goal, lo), hi)
            logger.warning("servo %d: goal position %d outside [%d, %d], clamped to %d", servo_id, goal, lo, hi, clamped)
            return clamped
        return goal

    def current(self, servo_id: int, units: float) -> int:
        """Goal current as it may be sent [register units]: clamped to [1, cap]."""
        try:
            cap = self._current[servo_id]
        except KeyError:
            raise ValueError(f"servo {servo_id} is not part of the rig; refusing to send it a goal") from None
        value = float(units)
        if not math.isfinite(value):
            raise ValueError(f"servo {servo_id}: goal current {units!r} is not finite; nothing sent")
        goal = int(round(value))
        if goal < 1 or goal > cap:
            self.clamped += 1
            clamped = min(max(goal, 1), cap)
            logger.warning("servo %d: goal current %d outside [1, %d], clamped to %d", servo_id, goal, cap, clamped)
            return clamped
        return goal


@dataclasses.dataclass(frozen=True)
class ServoState:
    """State read back from one servo."""

    goal: int
    """Goal Position register as the servo holds it [ticks] (shows whether the last goal was taken)."""
    position: int
    """Present Position [ticks]."""
    velocity: int
    """Present Velocity [register units]."""
    current: int
    """Present Current [register units]."""


RawRead = tuple[int, int, int]  # value, comm result, error byte


class ServoBus:
    """Checked servo access; subclasses provide the raw transactions.

    Parameters
    ----------
    table : ControlTable
        Register addresses and units.
    guard : GoalGuard
        The goal choke point.
    retries : int
        Extra attempts after a missing or corrupt reply.
    labels : mapping of int to str, optional
        Servo ID -> label for messages (e.g. ``"string 3 (servo 3)"``).
    """

    port_name = "(none)"

    def __init__(self, table: ControlTable, guard: GoalGuard, retries: int = 2,
                 labels: Mapping[int, str] | None = None) -> None:
        self.table = table
        self.guard = guard
        self.retries = int(retries)
        self.labels = dict(labels or {})
        self.retry_count = 0
        """Transactions that needed another attempt."""
        self.last_goals: dict[int, int] = {}
        """Last goal position sent to each servo [ticks]."""
        start = table.register("goal_position")
        end = table.register("present_position")
        self._state_span = (start.address, end.address + end.size - start.address)

    # -- subclass hooks ------------------------------------------------------------------------
    def open(self) -> None:
        """Open the port."""

    def close(self) -> None:
        """Close the port."""

    def reset_after_interrupt(self) -> None:
        """Make the port usable again after an exception interrupted a transaction."""

    def _read_raw(self, servo_id: int, reg: Register) -> RawRead:
        raise NotImplementedError

    def _write_raw(self, servo_id: int, reg: Register, value: int) -> tuple[int, int]:
        raise NotImplementedError

    def _ping_raw(self, servo_id: int) -> RawRead:
        raise NotImplementedError

    def _broadcast_write_raw(self, reg: Register, value: int) -> int:
        raise NotImplementedError

    def _sync_write_raw(self, reg: Register, values: Mapping[int, int]) -> int:
        raise NotImplementedError

    def _sync_read_raw(self, ids: tuple[int, ...], address: int, length: int) -> dict[int, tuple[bytes | None, int, int]]:
        raise NotImplementedError

    def broadcast_ping(self) -> dict[int, int]:
        """Servo ID -> model number of every servo that answers a broadcast ping."""
        return {}

    # -- checked transactions ------------------------------------------------------------------
    def name(self, servo_id: int) -> str:
        """Label of a servo for messages."""
        return self.labels.get(servo_id, f"servo {servo_id}")

    def _transact(self, servo_id: int, what: str, fn: Callable[[], RawRead], allow_alert: bool = False) -> int:
        attempts = self.retries + 1
        for attempt in range(1, attempts + 1):
            value, comm, error = fn()
            retryable = comm != COMM_SUCCESS or (error & 0x7F) == protocol.ERR_CRC
            if not retryable:
                break
            reason = comm_text(comm) if comm != COMM_SUCCESS else "servo reported a CRC error"
            if attempt < attempts:
                self.retry_count += 1
                logger.warning("%s: %s: %s; retrying (%d/%d)", self.name(servo_id), what, reason, attempt, attempts)
                self.reset_after_interrupt()
            else:
                raise ServoCommError(f"{self.name(servo_id)}: {what}: {reason} after {attempts} attempts "
                                     f"on {self.port_name}", servo_id=servo_id, result=comm, attempts=attempts)
        self._check_error(servo_id, what, error, allow_alert)
        return value

    def _check_error(self, servo_id: int, what: str, error: int, allow_alert: bool = False) -> None:
        if error & protocol.ERRBIT_ALERT and not allow_alert:
            status = self.hardware_error_status(servo_id)
            detail = protocol.describe_hardware_error(status) if status >= 0 else "status could not be read"
            raise ServoAlarm(f"{self.name(servo_id)}: hardware error 0x{max(status, 0):02X} ({detail}) "
                             f"reported during {what}", servo_id=servo_id, status=status)
        if error & 0x7F:
            raise ServoPacketError(f"{self.name(servo_id)}: {what}: servo answered "
                                   f"{protocol.describe_status_error(error & 0x7F)} (error byte 0x{error:02X})",
                                   servo_id=servo_id, error=error)

    def hardware_error_status(self, servo_id: int) -> int:
        """Hardware Error Status (70) of a servo, or -1 if it cannot be read."""
        reg = self.table.register("hardware_error_status")
        try:
            return self._transact(servo_id, "read hardware_error_status", lambda: self._read_raw(servo_id, reg),
                                  allow_alert=True)
        except (ServoCommError, ServoPacketError) as exc:
            logger.error("%s", exc)
            return -1

    def ping(self, servo_id: int, allow_alert: bool = False) -> int:
        """Ping a servo; returns its model number."""
        return self._transact(servo_id, "ping", lambda: self._ping_raw(servo_id), allow_alert=allow_alert)

    def read(self, servo_id: int, name: str, allow_alert: bool = False) -> int:
        """Read a register by name (signed registers decoded as such)."""
        reg = self.table.register(name)
        return self._transact(servo_id, f"read {name} (addr {reg.address})", lambda: self._read_raw(servo_id, reg),
                              allow_alert=allow_alert)

    def write(self, servo_id: int, name: str, value: int) -> None:
        """Write a non-goal register by name and check the reply.

        Goal registers are refused here: use :meth:`send_goal_positions`, :meth:`set_goal_position`
        or :meth:`set_goal_current`, which go through the guard.
        """
        if name in GOAL_REGISTERS:
            raise ValueError(f"{name} may only be written through the goal guard")
        self._write_checked(servo_id, self.table.register(name), int(value))

    def _write_checked(self, servo_id: int, reg: Register, value: int, allow_alert: bool = False) -> None:
        def fn() -> RawRead:
            comm, error = self._write_raw(servo_id, reg, value)
            return 0, comm, error
        self._transact(servo_id, f"write {reg.name} (addr {reg.address}) = {value}", fn, allow_alert=allow_alert)

    def write_verified(self, servo_id: int, name: str, value: int) -> None:
        """Write a register, read it back, and raise :class:`ConfigMismatch` if it differs."""
        self.write(servo_id, name, value)
        self.verify(servo_id, name, value)

    def verify(self, servo_id: int, name: str, value: int) -> None:
        """Read a register back and raise :class:`ConfigMismatch` unless it equals ``value``."""
        got = self.read(servo_id, name)
        if got != int(value):
            raise ConfigMismatch(f"{self.name(servo_id)}: {name} reads back {got}, expected {value}", servo_id)

    # -- goals: always through the guard ---------------------------------------------------------
    def send_goal_positions(self, goals: Mapping[int, float]) -> dict[int, int]:
        """Send goal positions to several servos in one Sync Write (no replies).

        Every value passes :meth:`GoalGuard.position` first. Returns what was sent [ticks].
        """
        values = {int(k): self.guard.position(int(k), v) for k, v in goals.items()}
        reg = self.table.register("goal_position")
        attempts = self.retries + 1
        for attempt in range(1, attempts + 1):
            comm = self._sync_write_raw(reg, values)
            if comm == COMM_SUCCESS:
                break
            if attempt < attempts:
                self.retry_count += 1
                logger.warning("sync write of goal positions: %s; retrying (%d/%d)", comm_text(comm), attempt, attempts)
                self.reset_after_interrupt()
        else:
            raise ServoCommError(f"sync write of goal positions: {comm_text(comm)} after {attempts} attempts "
                                 f"on {self.port_name}", result=comm, attempts=attempts)
        self.last_goals.update(values)
        return values

    def set_goal_position(self, servo_id: int, ticks: float) -> int:
        """Write one goal position with a checked reply (through the guard); returns what was sent."""
        value = self.guard.position(servo_id, ticks)
        self._write_checked(servo_id, self.table.register("goal_position"), value)
        self.last_goals[servo_id] = value
        return value

    def set_goal_current(self, servo_id: int, units: float) -> int:
        """Write Goal Current (through the guard), read it back; returns what was sent [units]."""
        value = self.guard.current(servo_id, units)
        self._write_checked(servo_id, self.table.register("goal_current"), value)
        self.verify(servo_id, "goal_current", value)
        return value

    # -- state ---------------------------------------------------------------------------------
    def read_state(self, ids: Iterable[int]) -> dict[int, ServoState]:
        """Goal position, present current, velocity and position of several servos in one Sync Read.

        Every reply's result and error byte are checked; a hardware alert raises
        :class:`ServoAlarm` for the first servo that reports it.
        """
        ids = tuple(ids)
        address, length = self._state_span
        attempts = self.retries + 1
        for attempt in range(1, attempts + 1):
            replies = self._sync_read_raw(ids, address, length)
            bad = [(i, c, e) for i, (_, c, e) in replies.items()
                   if c != COMM_SUCCESS or (e & 0x7F) == protocol.ERR_CRC]
            if not bad:
                break
            sid, comm, _ = bad[0]
            reason = comm_text(comm) if comm != COMM_SUCCESS else "servo reported a CRC error"
            if attempt < attempts:
                self.retry_count += 1
                logger.warning("%s: sync read of present state: %s; retrying (%d/%d)", self.name(sid), reason,
                               attempt, attempts)
                self.reset_after_interrupt()
            else:
                raise ServoCommError(f"{self.name(sid)}: sync read of present state: {reason} after {attempts} "
                                     f"attempts on {self.port_name}", servo_id=sid, result=comm, attempts=attempts)
        for sid in ids:
            self._check_error(sid, "sync read of present state", replies[sid][2])
        out = {}
        t = self.table
        for sid in ids:
            data = replies[sid][0]

            def field(name: str) -> int:
                reg = t.register(name)
                off = reg.address - address
                return protocol.from_bytes(data[off:off + reg.size], reg.signed)

            out[sid] = ServoState(goal=field("goal_position"), position=field("present_position"),
                                  velocity=field("present_velocity"), current=field("present_current"))
        return out

    # -- safety --------------------------------------------------------------------------------
    def torque_off(self, ids: Iterable[int]) -> list[int]:
        """Switch torque off everywhere, best effort; never raises.

        Sends a broadcast write first (reaches every servo at once, even one in error), then a
        checked write and a read-back per servo. Returns the servos whose torque could not be
        confirmed off.
        """
        ids = tuple(ids)
        reg = self.table.register("torque_enable")
        self.reset_after_interrupt()
        try:
            self._broadcast_write_raw(reg, 0)
        except Exception as exc:  # noqa: BLE001 - cleanup must go on
            logger.error("broadcast torque off failed: %s", exc)
        unconfirmed = []
        for sid in ids:
            ok = False
            for _ in range(self.retries + 2):
                try:
                    self.reset_after_interrupt()
                    comm, _err = self._write_raw(sid, reg, 0)
                    if comm != COMM_SUCCESS:
                        continue
                    value, comm, _err = self._read_raw(sid, reg)
                    if comm == COMM_SUCCESS and value == 0:
                        ok = True
                        break
                except Exception as exc:  # noqa: BLE001 - cleanup must go on
                    logger.error("%s: torque off failed: %s", self.name(sid), exc)
                    break
            if not ok:
                unconfirmed.append(sid)
        if unconfirmed:
            logger.error("torque off NOT confirmed on %s: switch off the servo power",
                         ", ".join(self.name(i) for i in unconfirmed))
        else:
            logger.info("torque off confirmed on %d servo(s)", len(ids))
        return unconfirmed


class DynamixelBus(ServoBus):
    """A real bus through dynamixel-sdk (``PortHandler``, ``PacketHandler(2.0)``, group sync).

    Parameters
    ----------
    port_name : str
        Serial device (``/dev/ttyUSB0``, or the emulator's pseudo-terminal).
    baud_rate : int
        Baud rate [bit/s].
    latency_timer_ms : float
        Sets ``dynamixel_sdk.port_handler.LATENCY_TIMER`` (process-wide) when the port opens;
        the SDK waits about twice this for a reply.
    Other parameters as :class:`ServoBus`.

    A port that fails under a transaction (adapter unplugged, device gone) raises
    :class:`~.errors.ServoCommError` naming the port, never the serial library's exception.
    """

    def __init__(self, port_name: str, baud_rate: int, table: ControlTable, guard: GoalGuard, retries: int = 2,
                 latency_timer_ms: float = 16.0, labels: Mapping[int, str] | None = None) -> None:
        super().__init__(table, guard, retries, labels)
        try:
            import dynamixel_sdk
        except ImportError as exc:  # pragma: no cover - depends on the installation
            raise RuntimeError("the servo controller needs dynamixel-sdk: pip install 'characterdesign[hardware]'") from exc
        self._dxl = dynamixel_sdk
        self.port_name = port_name
        self.baud_rate = baud_rate
        self.latency_timer_ms = latency_timer_ms
        self._port = None
        self._ph = None
        self._goal_writer = None
        self._readers: dict[tuple[int, ...], object] = {}

    def open(self) -> None:
        dxl = self._dxl
        dxl.port_handler.LATENCY_TIMER = self.latency_timer_ms
        port = dxl.PortHandler(self.port_name)
        try:
            ok = port.setBaudRate(self.baud_rate)  # opens the port
        except Exception as exc:  # serial.SerialException, OSError
            raise ServoCommError(f"cannot open {self.port_name}: {exc}") from None
        if not ok:
            raise ServoCommError(f"cannot open {self.port_name} at {self.baud_rate} baud")
        self._port = port
        self._ph = dxl.PacketHandler(2.0)
        reg = self.table.register("goal_position")
        self._goal_writer = dxl.GroupSyncWrite(port, self._ph, reg.address, reg.size)
        self._readers = {}
        logger.info("opened %s at %d baud", self.port_name, self.baud_rate)

    def close(self) -> None:
        port, self._port = self._port, None
        if port is not None and port.is_open:
            try:
                port.closePort()
                logger.info("closed %s", self.port_name)
            except PORT_ERRORS as exc:
                logger.warning("closing %s: %s", self.port_name, exc)

    @contextlib.contextmanager
    def _port_errors(self, servo_id: int | None = None) -> Iterator[None]:
        """Turn a failure of the serial port under an SDK call into ServoCommError."""
        try:
            yield
        except PORT_ERRORS as exc:
            if self._port is not None:
                self._port.is_using = False  # the SDK's transaction died holding it
            who = f"{self.name(servo_id)}: " if servo_id is not None else ""
            raise ServoCommError(f"{who}port {self.port_name} failed ({type(exc).__name__}: {exc}); the adapter "
                                 "was unplugged or lost its USB connection", servo_id=servo_id) from exc

    def reset_after_interrupt(self) -> None:
        if self._port is not None and self._port.is_open:
            self._port.is_using = False
            try:
                self._port.clearPort()
            except Exception:  # noqa: BLE001
                pass

    def _require_open(self) -> None:
        if self._port is None:
            raise ServoCommError(f"{self.port_name}: port is not open")

    def _read_raw(self, servo_id: int, reg: Register) -> RawRead:
        self._require_open()
        fn = {1: self._ph.read1ByteTxRx, 2: self._ph.read2ByteTxRx, 4: self._ph.read4ByteTxRx}[reg.size]
        with self._port_errors(servo_id):
            value, comm, error = fn(self._port, servo_id, reg.address)
        if reg.signed and comm == COMM_SUCCESS:
            value = protocol.from_bytes(protocol.to_bytes(value, reg.size), True)
        return value, comm, error

    def _write_raw(self, servo_id: int, reg: Register, value: int) -> tuple[int, int]:
        self._require_open()
        data = list(protocol.to_bytes(value, reg.size))
        with self._port_errors(servo_id):
            return self._ph.writeTxRx(self._port, servo_id, reg.address, reg.size, data)

    def _ping_raw(self, servo_id: int) -> RawRead:
        self._require_open()
        with self._port_errors(servo_id):
            return self._ph.ping(self._port, servo_id)

    def _broadcast_write_raw(self, reg: Register, value: int) -> int:
        self._require_open()
        data = list(protocol.to_bytes(value, reg.size))
        with self._port_errors():
            return self._ph.writeTxOnly(self._port, protocol.BROADCAST_ID, reg.address, reg.size, data)

    def _sync_write_raw(self, reg: Register, values: Mapping[int, int]) -> int:
        self._require_open()
        writer = self._goal_writer
        if reg.address != writer.start_address or reg.size != writer.data_length:  # pragma: no cover
            writer = self._dxl.GroupSyncWrite(self._port, self._ph, reg.address, reg.size)
        writer.clearParam()
        for sid, value in values.items():
            if not writer.addParam(sid, list(protocol.to_bytes(value, reg.size))):
                raise ValueError(f"servo {sid}: could not add sync write parameter")
        with self._port_errors():
            return writer.txPacket()

    def _sync_read_raw(self, ids: tuple[int, ...], address: int, length: int) -> dict[int, tuple[bytes | None, int, int]]:
        self._require_open()
        reader = self._readers.get((ids, address, length))
        if reader is None:
            reader = self._dxl.GroupSyncRead(self._port, self._ph, address, length)
            for sid in ids:
                reader.addParam(sid)
            self._readers[(ids, address, length)] = reader
        with self._port_errors():
            comm = reader.txPacket()
        if comm != COMM_SUCCESS:
            self._port.is_using = False
            return {sid: (None, comm, 0) for sid in ids}
        # GroupSyncRead.rxPacket drops the error byte, so receive each status packet here
        out: dict[int, tuple[bytes | None, int, int]] = {}
        for n, sid in enumerate(ids):
            with self._port_errors(sid):
                data, comm, error = self._ph.readRx(self._port, sid, length)
            if comm != COMM_SUCCESS:
                for rest in ids[n:]:
                    out[rest] = (None, comm, 0)
                break
            out[sid] = (bytes(data), comm, error)
        return out

    def broadcast_ping(self) -> dict[int, int]:
        self._require_open()
        with self._port_errors():
            found, comm = self._ph.broadcastPing(self._port)
        if comm not in (COMM_SUCCESS, -3001):
            logger.warning("broadcast ping: %s", comm_text(comm))
        return {int(k): int(v[0]) for k, v in found.items()}


class DryRunBus(ServoBus):
    """Opens no port: records (and logs) every packet it would send, and plays a perfect servo.

    Reads return what was last written; Present Position follows the goal when torque is on.
    ``packets`` holds ``(description, bytes)`` of everything that would have been sent.
    """

    port_name = "(dry run)"

    def __init__(self, table: ControlTable, guard: GoalGuard, initial_positions: Mapping[int, int],
                 labels: Mapping[int, str] | None = None, model_number: int | None = None) -> None:
        super().__init__(table, guard, retries=0, labels=labels)
        self.packets: list[tuple[str, bytes]] = []
        self._mem: dict[int, dict[str, int]] = {}
        for sid, pos in initial_positions.items():
            self._mem[int(sid)] = {"model_number": model_number if model_number is not None else 0,
                                   "present_position": int(pos), "goal_position": int(pos),
                                   "torque_enable": 0, "hardware_error_status": 0}

    def _record(self, text: str, packet: bytes, debug: bool = True) -> None:
        self.packets.append((text, packet))
        logger.debug("dry run: would send %s: %s", text, packet.hex(" "))

    def open(self) -> None:
        logger.info("dry run: no port opened")

    def _read_raw(self, servo_id: int, reg: Register) -> RawRead:
        params = bytes([reg.address & 0xFF, reg.address >> 8, reg.size, 0])
        self._record(f"read {reg.name} from servo {servo_id}", protocol.build_packet(servo_id, protocol.INST_READ, params),
                     debug=True)
        mem = self._mem.get(servo_id)
        if mem is None:
            return 0, -3001, 0
        if reg.name == "present_position":
            return mem.get("goal_position", 0) if mem.get("torque_enable") else mem["present_position"], 0, 0
        return mem.get(reg.name, 0), 0, 0

    def _write_raw(self, servo_id: int, reg: Register, value: int) -> tuple[int, int]:
        params = bytes([reg.address & 0xFF, reg.address >> 8]) + protocol.to_bytes(value, reg.size)
        self._record(f"write {reg.name} = {value} to servo {servo_id}",
                     protocol.build_packet(servo_id, protocol.INST_WRITE, params))
        mem = self._mem.get(servo_id)
        if mem is None:
            return -3001, 0
        mem[reg.name] = int(value)
        if reg.name == "torque_enable" and not value:
            mem["present_position"] = mem.get("goal_position", mem["present_position"])
        return 0, 0

    def _ping_raw(self, servo_id: int) -> RawRead:
        self._record(f"ping servo {servo_id}", protocol.build_packet(servo_id, protocol.INST_PING), debug=True)
        mem = self._mem.get(servo_id)
        return (mem["model_number"], 0, 0) if mem is not None else (0, -3001, 0)

    def _broadcast_write_raw(self, reg: Register, value: int) -> int:
        params = bytes([reg.address & 0xFF, reg.address >> 8]) + protocol.to_bytes(value, reg.size)
        self._record(f"broadcast write {reg.name} = {value}",
                     protocol.build_packet(protocol.BROADCAST_ID, protocol.INST_WRITE, params))
        for mem in self._mem.values():
            mem[reg.name] = int(value)
        return 0

    def _sync_write_raw(self, reg: Register, values: Mapping[int, int]) -> int:
        packet = protocol.build_sync_write(reg.address, reg.size,
                                           {sid: protocol.to_bytes(v, reg.size) for sid, v in values.items()})
        self._record(f"sync write {reg.name} " + " ".join(f"{sid}:{v}" for sid, v in values.items()), packet,
                     debug=True)
        for sid, v in values.items():
            if sid in self._mem:
                self._mem[sid][reg.name] = int(v)
        return 0

    def _sync_read_raw(self, ids: tuple[int, ...], address: int, length: int) -> dict[int, tuple[bytes | None, int, int]]:
        params = bytes([address & 0xFF, address >> 8, length & 0xFF, length >> 8]) + bytes(ids)
        self._record("sync read present state", protocol.build_packet(protocol.BROADCAST_ID, protocol.INST_SYNC_READ,
                                                                      params), debug=True)
        out = {}
        for sid in ids:
            mem = self._mem.get(sid)
            if mem is None:
                out[sid] = (None, -3001, 0)
                continue
            data = bytearray(length)
            pos = mem.get("goal_position", 0) if mem.get("torque_enable") else mem["present_position"]
            off = self.table.addr_present_position - address
            data[off:off + 4] = protocol.to_bytes(pos, 4)
            off = self.table.addr_goal_position - address
            data[off:off + 4] = protocol.to_bytes(mem.get("goal_position", 0), 4)
            out[sid] = (bytes(data), 0, 0)
        return out


def bus_for_rig(rig: Rig, port: str | None = None, baud_rate: int | None = None, dry_run: bool = False) -> ServoBus:
    """The bus a rig asks for: a :class:`DynamixelBus` on ``port`` (default: the rig's), or a dry run."""
    guard = GoalGuard.from_rig(rig)
    labels = {s.servo_id: rig.label(k) for k, s in enumerate(rig.strings)}
    if dry_run:
        return DryRunBus(rig.servo.table, guard, {s.servo_id: s.zero_offset for s in rig.strings}, labels=labels,
                         model_number=rig.servo.table.model_number)
    return DynamixelBus(port or rig.bus.port, baud_rate or rig.bus.baud_rate, rig.servo.table, guard,
                        retries=rig.bus.retries, latency_timer_ms=rig.bus.latency_timer_ms, labels=labels)
