"""A Dynamixel protocol 2.0 bus with X-series servos, served on a pseudo-terminal.

The emulator runs in its own process (dynamixel-sdk busy-waits for replies, so a thread in the
client's process would starve) and serves the slave side of an ``os.openpty()`` pair, which
any serial client, dynamixel-sdk included, opens like ``/dev/ttyUSB0``.

What it implements
------------------
* framing (header search, length, resynchronisation after garbage), CRC-16, byte stuffing in
  both directions;
* instructions ping (unicast and broadcast), read, write, reboot, sync read (0x82) and sync
  write (0x83); others get an instruction error;
* status error byte: CRC error for a corrupt instruction, access error for read-only
  registers and for EEPROM (addresses < 64) while torque is on, data range / data limit errors
  (goal position outside the position limits in mode 3 or the +-1,048,575 range in modes 4/5,
  goal current above the current limit, ...), data length error, and the hardware alert bit 7
  while Hardware Error Status (70) is non-zero; status return level (68);
* a control table per servo (X-series addresses, checked independently of :mod:`.rig`) and
  simulated motion: with torque on, a velocity-limited first-order move toward Goal Position
  (limit: Profile Velocity, or Velocity Limit if that is 0; its change per step limited by
  Profile Acceleration (108) unless that is 0, as the servo's own profile does); Present
  Current follows the
  position error plus a constant load (the string), capped by Goal Current (mode 5) or the
  Current Limit;
* bus watchdog (98, units of 20 ms), monitored while torque is on: if no packet for a servo
  arrives in time, the servo stops (goal := present), register 98 reads -1 and goal registers
  refuse writes (data range error) until 98 is written with 0, as the e-Manual describes;
* hardware errors: setting Hardware Error Status raises the alert bit in every reply, and
  bits that are also set in Shutdown (63) switch torque off; only Reboot clears them;
* injectable faults, at start-up (:class:`EmulatorConfig`) or at run time over the control
  channel: dropped replies, corrupted replies (bad CRC), hardware errors (at once or after a
  number of goal writes).

Everything received is logged (goal writes with their value and whether they were accepted,
torque writes, rejected writes, counts per instruction) and can be queried over the control
channel, so tests can check what reached the wire.

Use :class:`EmulatorProcess` from Python, or ``python hardware/emulator.py`` from a shell (it
prints the pseudo-terminal path; JSON commands on stdin, see :func:`main`).
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import logging
import os
import random
import select
import subprocess
import sys
import threading
import time
import tty
from typing import Any, Callable

from . import protocol
from .protocol import CorruptPacket, Packet, PacketParser

__all__ = ["Emulator", "EmulatorConfig", "EmulatorProcess", "Fault", "main"]

logger = logging.getLogger(__name__)

# ---------------------------------------------------------------------------------------------
# X-series control table (ROBOTIS e-Manual, XM430-W350), written out independently of rig.py

TABLE_SIZE = 256
TICKS_PER_REV = 4096
VELOCITY_UNIT_TICKS_S = 0.229 * TICKS_PER_REV / 60.0  # one velocity unit in ticks/s
# one Profile Acceleration unit (214.577 rev/min^2) in ticks/s^2
ACCELERATION_UNIT_TICKS_S2 = 214.577 * TICKS_PER_REV / 3600.0
MULTI_TURN = 1_048_575
MAX_CURRENT_LIMIT = 1193
MAX_VELOCITY_LIMIT = 1023


@dataclasses.dataclass(frozen=True)
class _Reg:
    name: str
    address: int
    size: int
    signed: bool = False
    writable: bool = True
    default: int = 0

    @property
    def eeprom(self) -> bool:
        return self.address < 64


_REGS = [
    _Reg("model_number", 0, 2, writable=False),
    _Reg("model_information", 2, 4, writable=False),
    _Reg("firmware_version", 6, 1, writable=False),
    _Reg("id", 7, 1),
    _Reg("baud_rate", 8, 1, default=1),
    _Reg("return_delay_time", 9, 1, default=250),
    _Reg("drive_mode", 10, 1),
    _Reg("operating_mode", 11, 1, default=3),
    _Reg("secondary_id", 12, 1, default=255),
    _Reg("protocol_type", 13, 1, default=2),
    _Reg("homing_offset", 20, 4, signed=True),
    _Reg("moving_threshold", 24, 4, default=10),
    _Reg("temperature_limit", 31, 1, default=80),
    _Reg("max_voltage_limit", 32, 2, default=160),
    _Reg("min_voltage_limit", 34, 2, default=95),
    _Reg("pwm_limit", 36, 2, default=885),
    _Reg("current_limit", 38, 2, default=1193),
    _Reg("velocity_limit", 44, 4, default=200),
    _Reg("max_position_limit", 48, 4, default=4095),
    _Reg("min_position_limit", 52, 4, default=0),
    _Reg("startup_configuration", 60, 1),
    _Reg("shutdown", 63, 1, default=0b0011_0100),
    _Reg("torque_enable", 64, 1),
    _Reg("led", 65, 1),
    _Reg("status_return_level", 68, 1, default=2),
    _Reg("registered_instruction", 69, 1, writable=False),
    _Reg("hardware_error_status", 70, 1, writable=False),
    _Reg("velocity_i_gain", 76, 2, default=1920),
    _Reg("velocity_p_gain", 78, 2, default=100),
    _Reg("position_d_gain", 80, 2),
    _Reg("position_i_gain", 82, 2),
    _Reg("position_p_gain", 84, 2, default=800),
    _Reg("feedforward_2nd_gain", 88, 2),
    _Reg("feedforward_1st_gain", 90, 2),
    _Reg("bus_watchdog", 98, 1, signed=True),
    _Reg("goal_pwm", 100, 2, signed=True),
    _Reg("goal_current", 102, 2, signed=True),
    _Reg("goal_velocity", 104, 4, signed=True),
    _Reg("profile_acceleration", 108, 4),
    _Reg("profile_velocity", 112, 4),
    _Reg("goal_position", 116, 4, signed=True),
    _Reg("realtime_tick", 120, 2, writable=False),
    _Reg("moving", 122, 1, writable=False),
    _Reg("moving_status", 123, 1, writable=False),
    _Reg("present_pwm", 124, 2, signed=True, writable=False),
    _Reg("present_current", 126, 2, signed=True, writable=False),
    _Reg("present_velocity", 128, 4, signed=True, writable=False),
    _Reg("present_position", 132, 4, signed=True, writable=False),
    _Reg("velocity_trajectory", 136, 4, signed=True, writable=False),
    _Reg("position_trajectory", 140, 4, signed=True, writable=False),
    _Reg("present_input_voltage", 144, 2, writable=False, default=120),
    _Reg("present_temperature", 146, 1, writable=False, default=35),
]
REGISTERS = {r.name: r for r in _REGS}
_BY_ADDRESS = {r.address: r for r in _REGS}
_GOALS = ("goal_pwm", "goal_current", "goal_velocity", "goal_position")


# ---------------------------------------------------------------------------------------------
# configuration

@dataclasses.dataclass(frozen=True)
class Fault:
    """An injected fault.

    ``kind``:

    * ``"drop"``: matching replies are not sent;
    * ``"corrupt"``: matching replies are sent with a wrong CRC;
    * ``"lose"``: matching instructions never reach the servo (noise on the wire); for a sync
      write or sync read only that servo's part is lost, for a broadcast write or ping that
      servo does not hear it;
    * ``"hardware_error"``: Hardware Error Status of ``servo_id`` gets ``bits`` once the
      servo has accepted ``after_goal_writes`` goal-position writes (0: at once).
    """

    kind: str
    """``drop``, ``corrupt``, ``lose`` or ``hardware_error``."""
    servo_id: int | None = None
    """Servo affected; ``None`` means every servo (not for ``hardware_error``)."""
    count: int | None = None
    """How many replies (instructions for ``lose``) to affect; ``None`` means every one from now on."""
    skip: int = 0
    """Matching replies (instructions for ``lose``) to let through untouched before the fault starts."""
    probability: float = 1.0
    """Chance that a matching reply is affected (seeded by :attr:`EmulatorConfig.seed`)."""
    instruction: str | None = None
    """Only replies to this instruction (``ping``, ``read``, ``write``, ``sync read``); ``None``: all."""
    bits: int = 0x20
    """Hardware Error Status bits to set (default 0x20, overload)."""
    after_goal_writes: int = 0
    """For ``hardware_error``: goal-position writes accepted before the error appears."""

    def __post_init__(self) -> None:
        if self.kind not in ("drop", "corrupt", "lose", "hardware_error"):
            raise ValueError(f"fault kind = {self.kind!r}: must be 'drop', 'corrupt', 'lose' or 'hardware_error'")
        if self.kind == "hardware_error" and self.servo_id is None:
            raise ValueError("fault kind = 'hardware_error' needs a servo_id")
        if self.count is not None and self.count < 0:
            raise ValueError(f"fault count = {self.count!r}: must be >= 0 or None")
        if not 0.0 <= self.probability <= 1.0:
            raise ValueError(f"fault probability = {self.probability!r}: must be in [0, 1]")
        if self.instruction is not None and self.instruction not in protocol.INSTRUCTION_NAMES.values():
            raise ValueError(f"fault instruction = {self.instruction!r}: unknown")
        if not 0 < self.bits <= 0xFF and self.kind == "hardware_error":
            raise ValueError(f"fault bits = {self.bits!r}: must be in 1..255")


@dataclasses.dataclass(frozen=True)
class EmulatorConfig:
    """What the emulated bus contains."""

    servo_ids: tuple[int, ...] = (1, 2, 3, 4, 5)
    """IDs of the servos on the bus."""
    model_number: int = 1020
    """Model Number returned by ping (1020 = XM430-W350)."""
    firmware_version: int = 48
    """Firmware Version register."""
    positions: tuple[int, ...] | None = None
    """Initial Present Position per servo [ticks]; default 2048 each."""
    load_current: int = 20
    """Present Current a taut string adds while torque is on [current units]."""
    time_constant_s: float = 0.02
    """Time constant of the first-order move toward the goal [s]."""
    faults: tuple[Fault, ...] = ()
    """Faults active from the start."""
    seed: int = 0
    """Seed for probabilistic faults."""

    def __post_init__(self) -> None:
        if not self.servo_ids or len(set(self.servo_ids)) != len(self.servo_ids):
            raise ValueError(f"servo_ids = {self.servo_ids!r}: must be distinct and non-empty")
        for i in self.servo_ids:
            if not 0 <= i <= 252:
                raise ValueError(f"servo_ids: {i} is not a valid ID (0..252)")
        if self.positions is not None and len(self.positions) != len(self.servo_ids):
            raise ValueError(f"positions: {len(self.positions)} values for {len(self.servo_ids)} servos")
        if self.time_constant_s <= 0:
            raise ValueError(f"time_constant_s = {self.time_constant_s!r}: must be > 0")


def _fault_from_dict(d: dict[str, Any]) -> Fault:
    return Fault(**d)


def _config_from_dict(d: dict[str, Any]) -> EmulatorConfig:
    d = dict(d)
    d["servo_ids"] = tuple(d.get("servo_ids", (1, 2, 3, 4, 5)))
    if d.get("positions") is not None:
        d["positions"] = tuple(d["positions"])
    d["faults"] = tuple(_fault_from_dict(f) if isinstance(f, dict) else f for f in d.get("faults", ()))
    return EmulatorConfig(**d)


# ---------------------------------------------------------------------------------------------
# one servo

class _Servo:
    def __init__(self, servo_id: int, config: EmulatorConfig, position: int) -> None:
        self.id = servo_id
        self.mem = bytearray(TABLE_SIZE)
        for reg in _REGS:
            self.set(reg.name, reg.default)
        self.set("model_number", config.model_number)
        self.set("firmware_version", config.firmware_version)
        self.set("id", servo_id)
        self.pos = float(position)
        self.vel = 0.0  # ticks/s
        self.set("goal_position", int(position))
        self.set("goal_current", self.get("current_limit"))
        self.load = config.load_current
        self.tau = config.time_constant_s
        self.watchdog_error = False
        self.last_comm = time.monotonic()
        self.goal_writes = 0
        self.pending_hw: list[Fault] = []
        self._update_present()

    def get(self, name: str) -> int:
        reg = REGISTERS[name]
        return protocol.from_bytes(self.mem[reg.address:reg.address + reg.size], reg.signed)

    def set(self, name: str, value: int) -> None:
        reg = REGISTERS[name]
        self.mem[reg.address:reg.address + reg.size] = protocol.to_bytes(value, reg.size)

    @property
    def torque(self) -> bool:
        return bool(self.get("torque_enable"))

    def error_byte(self) -> int:
        return protocol.ERRBIT_ALERT if self.get("hardware_error_status") else 0

    def raise_hardware_error(self, bits: int) -> None:
        status = self.get("hardware_error_status") | bits
        self.set("hardware_error_status", status)
        if status & self.get("shutdown"):
            self.set("torque_enable", 0)
            self.vel = 0.0
        logger.info("servo %d: hardware error status 0x%02X", self.id, status)

    def reboot(self) -> None:
        self.set("hardware_error_status", 0)
        self.set("torque_enable", 0)
        self.set("bus_watchdog", 0)
        self.watchdog_error = False
        self.vel = 0.0
        self.set("goal_position", int(round(self.pos)))

    # motion ---------------------------------------------------------------------------------
    def step(self, dt: float, now: float, watchdog: bool = True) -> None:
        wd = self.get("bus_watchdog")
        if (watchdog and self.torque and 1 <= wd <= 127 and not self.watchdog_error
                and now - self.last_comm > wd * 0.020):  # the e-Manual: monitored with torque on
            self.watchdog_error = True
            self.set("bus_watchdog", -1)
            self.set("goal_position", int(round(self.pos)))
            self.vel = 0.0
            logger.info("servo %d: bus watchdog error after %.0f ms without a packet", self.id,
                        (now - self.last_comm) * 1e3)
        mode = self.get("operating_mode")
        if self.torque and mode in (3, 4, 5) and dt > 0:
            goal = self.get("goal_position")
            limit_units = self.get("profile_velocity") or self.get("velocity_limit")
            vmax = max(limit_units, 1) * VELOCITY_UNIT_TICKS_S
            v = (goal - self.pos) / self.tau
            v = max(-vmax, min(vmax, v))
            accel = self.get("profile_acceleration")  # 0: unlimited
            if accel > 0:
                dv = accel * ACCELERATION_UNIT_TICKS_S2 * dt
                v = max(self.vel - dv, min(self.vel + dv, v))
            new = self.pos + v * dt
            # do not overshoot within a step
            if (goal - self.pos) * (goal - new) < 0:
                new = float(goal)
            self.vel = (new - self.pos) / dt
            self.pos = new
        elif not self.torque:
            self.vel = 0.0
        self._update_present()

    def _update_present(self) -> None:
        self.set("present_position", int(round(self.pos)))
        self.set("present_velocity", int(round(self.vel / VELOCITY_UNIT_TICKS_S)))
        if self.torque:
            error = self.get("goal_position") - self.pos
            cap = self.get("current_limit")
            if self.get("operating_mode") == 5:
                cap = min(cap, abs(self.get("goal_current")))
            current = max(-cap, min(cap, 0.5 * error + self.load))
        else:
            current = 0.0
        self.set("present_current", int(round(current)))
        moving = abs(self.get("present_velocity")) > self.get("moving_threshold")
        self.set("moving", 1 if moving else 0)

    # access -----------------------------------------------------------------------------------
    def read(self, address: int, length: int) -> tuple[int, bytes]:
        if length < 1 or address + length > TABLE_SIZE:
            return protocol.ERR_ACCESS, b""
        return 0, bytes(self.mem[address:address + length])

    def check_write(self, address: int, data: bytes) -> tuple[int, list[tuple[_Reg, int]]]:
        """Error number (0 if fine) and the (register, value) pairs a write would set."""
        if not data:
            return protocol.ERR_DATA_LENGTH, []
        regs: list[tuple[_Reg, int]] = []
        i, end = address, address + len(data)
        while i < end:
            reg = _BY_ADDRESS.get(i)
            if reg is None:
                return protocol.ERR_ACCESS, []
            if i + reg.size > end:
                return protocol.ERR_DATA_LENGTH, []
            regs.append((reg, protocol.from_bytes(data[i - address:i - address + reg.size], reg.signed)))
            i += reg.size
        values = {reg.name: v for reg, v in regs}

        def pending(name: str) -> int:
            return values.get(name, self.get(name))

        for reg, value in regs:
            if not reg.writable:
                return protocol.ERR_ACCESS, []
            if reg.eeprom and self.torque:
                return protocol.ERR_ACCESS, []
            if self.watchdog_error and reg.name in _GOALS:
                return protocol.ERR_DATA_RANGE, []  # the e-Manual: goals are read-only, Data Range Error
            err = self._range_error(reg.name, value, pending)
            if err:
                return err, []
        return 0, regs

    @staticmethod
    def _range_error(name: str, value: int, pending: Callable[[str], int]) -> int:
        r, lim = protocol.ERR_DATA_RANGE, protocol.ERR_DATA_LIMIT
        ranges = {
            "id": (0, 252), "baud_rate": (0, 7), "return_delay_time": (0, 254), "drive_mode": (0, 13),
            "operating_mode": (0, 16), "torque_enable": (0, 1), "led": (0, 1), "status_return_level": (0, 2),
            "bus_watchdog": (0, 127), "current_limit": (0, MAX_CURRENT_LIMIT),
            "velocity_limit": (0, MAX_VELOCITY_LIMIT), "max_position_limit": (0, TICKS_PER_REV - 1),
            "min_position_limit": (0, TICKS_PER_REV - 1), "profile_velocity": (0, 32767),
            "profile_acceleration": (0, 32767), "moving_threshold": (0, 1023),
        }
        if name in ranges:
            lo, hi = ranges[name]
            if not lo <= value <= hi:
                return r
        if name == "operating_mode" and value not in (0, 1, 3, 4, 5, 16):
            return r
        if name == "goal_current" and abs(value) > pending("current_limit"):
            return lim
        if name == "goal_position":
            mode = pending("operating_mode")
            if mode == 3:
                if not pending("min_position_limit") <= value <= pending("max_position_limit"):
                    return lim
            elif abs(value) > MULTI_TURN:
                return lim
        return 0


# ---------------------------------------------------------------------------------------------
# the bus

class Emulator:
    """The emulated bus, independent of any transport: bytes in, bytes out.

    Parameters
    ----------
    config : EmulatorConfig
    clock : callable
        Monotonic time [s].
    """

    def __init__(self, config: EmulatorConfig | None = None, clock: Callable[[], float] = time.monotonic) -> None:
        self.config = config or EmulatorConfig()
        self.clock = clock
        positions = self.config.positions or tuple(2048 for _ in self.config.servo_ids)
        self.servos = {sid: _Servo(sid, self.config, pos) for sid, pos in zip(self.config.servo_ids, positions)}
        now = clock()
        for s in self.servos.values():
            s.last_comm = now
        self.parser = PacketParser()
        self.rng = random.Random(self.config.seed)
        self.faults: list[dict[str, Any]] = []
        for f in self.config.faults:
            self.add_fault(f)
        self.t0 = now
        self.last_tick = now
        self.seq = 0
        self.goal_log: list[dict[str, Any]] = []
        self.torque_log: list[dict[str, Any]] = []
        self.rejected: list[dict[str, Any]] = []
        self.counts: dict[str, int] = {}
        self.crc_errors = 0
        self.dropped = 0
        self.corrupted = 0
        self.lost = 0

    # faults -------------------------------------------------------------------------------------
    def add_fault(self, fault: Fault | dict[str, Any]) -> None:
        """Activate a fault (see :class:`Fault`)."""
        f = fault if isinstance(fault, Fault) else _fault_from_dict(fault)
        if f.kind == "hardware_error":
            servo = self.servos.get(f.servo_id)
            if servo is None:
                raise ValueError(f"hardware_error fault: no servo {f.servo_id}")
            if f.after_goal_writes <= servo.goal_writes:
                servo.raise_hardware_error(f.bits)
            else:
                servo.pending_hw.append(f)
            return
        self.faults.append({"fault": f, "skip": f.skip, "left": f.count})

    def clear_faults(self) -> None:
        """Remove every reply fault and pending hardware error (latched errors stay)."""
        self.faults.clear()
        for s in self.servos.values():
            s.pending_hw.clear()

    def _match(self, entry: dict[str, Any], servo_id: int, instruction: int) -> bool:
        f: Fault = entry["fault"]
        if f.servo_id is not None and f.servo_id != servo_id:
            return False
        if f.instruction is not None and f.instruction != protocol.INSTRUCTION_NAMES.get(instruction, ""):
            return False
        if entry["left"] is not None and entry["left"] <= 0:
            return False
        if entry["skip"] > 0:
            entry["skip"] -= 1
            return False
        if f.probability < 1.0 and self.rng.random() >= f.probability:
            return False
        if entry["left"] is not None:
            entry["left"] -= 1
        return True

    def _lost(self, servo_id: int, instruction: int) -> bool:
        """Whether an instruction to this servo is lost on the wire (a ``lose`` fault)."""
        for entry in self.faults:
            if entry["fault"].kind == "lose" and self._match(entry, servo_id, instruction):
                self.lost += 1
                return True
        return False

    def _apply_faults(self, servo_id: int, instruction: int, packet: bytes) -> bytes | None:
        for entry in self.faults:
            f: Fault = entry["fault"]
            if f.kind == "lose":
                continue
            if not self._match(entry, servo_id, instruction):
                continue
            if f.kind == "drop":
                self.dropped += 1
                return None
            self.corrupted += 1
            return packet[:-1] + bytes([packet[-1] ^ 0x5A])
        return packet

    # time ---------------------------------------------------------------------------------------
    def tick(self, now: float | None = None, watchdog: bool = True) -> None:
        """Advance motion (and, unless ``watchdog`` is False, the watchdogs) to ``now``."""
        now = self.clock() if now is None else now
        dt = max(0.0, now - self.last_tick)
        self.last_tick = now
        for s in self.servos.values():
            s.step(dt, now, watchdog)

    # bytes in, bytes out ------------------------------------------------------------------------
    def receive(self, data: bytes, now: float | None = None) -> bytes:
        """Process received bytes; return every reply to send back."""
        now = self.clock() if now is None else now
        # bytes waiting in the pty arrived at some time <= now: handle them before judging the
        # watchdog, or a late wake-up of this process would look like a silent bus
        self.tick(now, watchdog=False)
        out = bytearray()
        for pkt in self.parser.feed(data):
            if isinstance(pkt, CorruptPacket):
                self.crc_errors += 1
                servo = self.servos.get(pkt.id)
                if servo is not None:
                    reply = protocol.build_status(servo.id, protocol.ERR_CRC | servo.error_byte())
                    out += self._apply_faults(servo.id, 0, reply) or b""
                continue
            for sid, inst, reply in self._handle(pkt, now):
                sent = self._apply_faults(sid, inst, reply)
                if sent:
                    out += sent
        return bytes(out)

    def _status(self, servo: _Servo, error: int = 0, params: bytes = b"") -> bytes:
        return protocol.build_status(servo.id, error | servo.error_byte(), params)

    def _handle(self, pkt: Packet, now: float) -> list[tuple[int, int, bytes]]:
        inst, p = pkt.instruction, pkt.params
        name = protocol.INSTRUCTION_NAMES.get(inst, f"0x{inst:02X}")
        self.counts[name] = self.counts.get(name, 0) + 1
        replies: list[tuple[int, int, bytes]] = []
        if pkt.id == protocol.BROADCAST_ID:
            if inst == protocol.INST_PING:
                for s in self.servos.values():
                    if self._lost(s.id, inst):
                        continue
                    s.last_comm = now
                    replies.append((s.id, inst, self._status(s, 0, self._ping_params(s))))
            elif inst == protocol.INST_SYNC_READ and len(p) >= 4:
                address, length = p[0] | p[1] << 8, p[2] | p[3] << 8
                for sid in p[4:]:
                    s = self.servos.get(sid)
                    if s is None or self._lost(sid, inst):
                        continue
                    s.last_comm = now
                    err, data = s.read(address, length)
                    replies.append((sid, inst, self._status(s, err, data)))
            elif inst == protocol.INST_SYNC_WRITE and len(p) >= 4:
                address, length = p[0] | p[1] << 8, p[2] | p[3] << 8
                body = p[4:]
                step = 1 + length
                if length == 0 or len(body) % step:
                    self._reject(None, name, address, protocol.ERR_DATA_LENGTH, now)
                else:
                    for k in range(0, len(body), step):
                        s = self.servos.get(body[k])
                        if s is None or self._lost(s.id, inst):
                            continue
                        s.last_comm = now
                        self._write(s, address, body[k + 1:k + step], name, now)
            elif inst == protocol.INST_WRITE and len(p) >= 3:
                address = p[0] | p[1] << 8
                for s in self.servos.values():
                    if self._lost(s.id, inst):
                        continue
                    s.last_comm = now
                    self._write(s, address, p[2:], name, now)
            return replies  # no status packets for other broadcasts
        s = self.servos.get(pkt.id)
        if s is None or self._lost(s.id, inst):
            return replies
        s.last_comm = now
        level = s.get("status_return_level")
        if inst == protocol.INST_PING:
            replies.append((s.id, inst, self._status(s, 0, self._ping_params(s))))
        elif inst == protocol.INST_READ:
            if len(p) != 4:
                err, data = protocol.ERR_DATA_LENGTH, b""
            else:
                err, data = s.read(p[0] | p[1] << 8, p[2] | p[3] << 8)
            if level >= 1:
                replies.append((s.id, inst, self._status(s, err, data)))
        elif inst == protocol.INST_WRITE:
            err = protocol.ERR_DATA_LENGTH if len(p) < 3 else self._write(s, p[0] | p[1] << 8, p[2:], name, now)
            if level >= 2:
                replies.append((s.id, inst, self._status(s, err)))
        elif inst == protocol.INST_REBOOT:
            replies.append((s.id, inst, self._status(s)))  # the status goes out, then the servo restarts
            s.reboot()
        else:
            replies.append((s.id, inst, self._status(s, protocol.ERR_INSTRUCTION)))
        return replies

    @staticmethod
    def _ping_params(s: _Servo) -> bytes:
        return protocol.to_bytes(s.get("model_number"), 2) + bytes([s.get("firmware_version")])

    def _reject(self, servo_id: int | None, instruction: str, address: int, error: int, now: float) -> None:
        self.rejected.append({"t": now - self.t0, "id": servo_id, "instruction": instruction, "address": address,
                              "error": error, "text": protocol.STATUS_ERROR_NAMES.get(error, str(error))})

    def _write(self, s: _Servo, address: int, data: bytes, instruction: str, now: float) -> int:
        err, regs = s.check_write(address, bytes(data))
        t = now - self.t0
        goal_reg = REGISTERS["goal_position"]
        if address <= goal_reg.address < address + len(data) and len(data) >= goal_reg.address - address + 4:
            off = goal_reg.address - address
            value = protocol.from_bytes(bytes(data[off:off + 4]), True)
            self.seq += 1
            self.goal_log.append({
                "seq": self.seq, "t": t, "id": s.id, "value": value, "accepted": err == 0,
                "instruction": instruction, "torque": s.torque,
                "outside_limits": not s.get("min_position_limit") <= value <= s.get("max_position_limit"),
            })
        if err:
            self._reject(s.id, instruction, address, err, now)
            return err
        for reg, value in regs:
            if reg.name == "torque_enable":
                if value and s.get("hardware_error_status") & s.get("shutdown"):
                    value = 0  # a latched hardware error keeps torque off until reboot
                self.torque_log.append({"t": t, "id": s.id, "value": value, "instruction": instruction})
                if not value:
                    s.vel = 0.0
            s.set(reg.name, value)
            if reg.name == "bus_watchdog" and value == 0:
                s.watchdog_error = False
            if reg.name == "goal_position":
                s.goal_writes += 1
                for f in list(s.pending_hw):
                    if s.goal_writes >= f.after_goal_writes:
                        s.pending_hw.remove(f)
                        s.raise_hardware_error(f.bits)
        s._update_present()
        return 0

    # control channel ----------------------------------------------------------------------------
    def command(self, cmd: dict[str, Any]) -> Any:
        """Execute a control command; see :func:`main` for the list."""
        op = cmd.get("cmd")
        self.tick()
        if op == "ping":
            return "pong"
        if op == "state":
            keys = ("torque_enable", "operating_mode", "goal_position", "present_position", "present_current",
                    "goal_current", "hardware_error_status", "bus_watchdog", "current_limit", "velocity_limit",
                    "max_position_limit", "min_position_limit", "profile_velocity", "shutdown")
            return {sid: {k: s.get(k) for k in keys} | {"watchdog_error": s.watchdog_error}
                    for sid, s in self.servos.items()}
        if op == "read":
            return self._servo(cmd).get(cmd["name"])
        if op == "poke":
            s = self._servo(cmd)
            if cmd["name"] == "present_position":
                s.pos = float(cmd["value"])
            elif cmd["name"] == "hardware_error_status":
                s.raise_hardware_error(int(cmd["value"]))
                return None
            s.set(cmd["name"], int(cmd["value"]))
            s._update_present()
            return None
        if op == "goal_log":
            since = int(cmd.get("since", 0))
            return [e for e in self.goal_log if e["seq"] > since]
        if op == "torque_log":
            return list(self.torque_log)
        if op == "rejected":
            return list(self.rejected)
        if op == "stats":
            return {"counts": dict(self.counts), "crc_errors": self.crc_errors, "dropped": self.dropped,
                    "corrupted": self.corrupted, "lost": self.lost, "goal_writes": len(self.goal_log),
                    "goal_writes_accepted": sum(e["accepted"] for e in self.goal_log),
                    "rejected": len(self.rejected), "time": self.clock() - self.t0}
        if op == "inject":
            self.add_fault(cmd["fault"])
            return None
        if op == "clear_faults":
            self.clear_faults()
            return None
        if op == "clear_logs":
            self.goal_log.clear()
            self.torque_log.clear()
            self.rejected.clear()
            self.counts.clear()
            self.crc_errors = self.dropped = self.corrupted = self.lost = 0
            return None
        raise ValueError(f"unknown emulator command {op!r}")

    def _servo(self, cmd: dict[str, Any]) -> _Servo:
        sid = cmd.get("id")
        if sid not in self.servos:
            raise ValueError(f"no servo {sid!r} on the emulated bus")
        return self.servos[sid]


# ---------------------------------------------------------------------------------------------
# serving a pseudo-terminal

def _open_pty() -> tuple[int, int, str]:
    master, slave = os.openpty()
    tty.setraw(slave)
    os.set_blocking(master, False)
    return master, slave, os.ttyname(slave)


def _write_all(fd: int, data: bytes, timeout: float = 0.05) -> None:
    deadline = time.monotonic() + timeout
    view = memoryview(data)
    while view:
        try:
            n = os.write(fd, view)
            view = view[n:]
        except BlockingIOError:
            if time.monotonic() > deadline:
                logger.warning("pty output full; %d reply bytes dropped", len(view))
                return
            select.select([], [fd], [], 0.005)


def serve(emulator: Emulator, master: int, control_fd: int | None,
          on_control: Callable[[], bool], poll_s: float = 0.002) -> None:
    """Serve the pty until ``on_control`` returns False.

    ``on_control`` is called whenever ``control_fd`` is readable; it handles the commands and
    returns whether to go on.
    """
    fds = [master] + ([control_fd] if control_fd is not None else [])
    running = True
    while running:
        try:
            readable, _, _ = select.select(fds, [], [], poll_s)
        except InterruptedError:  # pragma: no cover
            continue
        now = emulator.clock()
        if master in readable:
            try:
                data = os.read(master, 4096)
            except (BlockingIOError, OSError):
                data = b""
            if data:
                reply = emulator.receive(data, now)
                if reply:
                    _write_all(master, reply)
        else:
            emulator.tick(now)
        if control_fd is not None and control_fd in readable:
            running = on_control()


class EmulatorProcess:
    """Run an :class:`Emulator` in a child process on a pseudo-terminal.

    The child is ``python -m characterdesign.hardware.emulator`` (the same program as
    ``hardware/emulator.py``) in its own session, so signals sent to the caller's process group
    do not reach it; it exits when its stdin closes. The control channel is its stdin/stdout,
    one JSON line per command and reply.

    ``with EmulatorProcess(EmulatorConfig(...)) as emu:`` then open ``emu.port`` with any serial
    client and query the bus with ``emu.state()``, ``emu.goal_log()``, ``emu.inject(...)``.
    """

    def __init__(self, config: EmulatorConfig | None = None, **kwargs: Any) -> None:
        if config is not None and kwargs:
            raise TypeError("give either config or keyword arguments")
        self.config = config or EmulatorConfig(**kwargs)
        self.port: str | None = None
        self._proc: subprocess.Popen | None = None
        self._buffer = bytearray()
        self._lock = threading.Lock()

    def _readline(self, timeout: float) -> str:
        if self._proc is None or self._proc.stdout is None:
            raise RuntimeError("emulator not running")
        fd = self._proc.stdout.fileno()
        deadline = time.monotonic() + timeout
        while b"\n" not in self._buffer:
            left = deadline - time.monotonic()
            if left <= 0:
                raise RuntimeError("the emulator process did not answer in time")
            readable, _, _ = select.select([fd], [], [], left)
            if readable:
                chunk = os.read(fd, 65536)
                if not chunk:
                    code = self._proc.poll()
                    err = self._proc.stderr.read().decode(errors="replace") if self._proc.stderr else ""
                    raise RuntimeError(f"the emulator process exited (code {code}): {err.strip()[-2000:]}")
                self._buffer.extend(chunk)
        line, _, rest = bytes(self._buffer).partition(b"\n")
        self._buffer = bytearray(rest)
        return line.decode()

    def start(self, timeout: float = 20.0) -> "EmulatorProcess":
        """Start the child and wait for its pseudo-terminal path."""
        config = json.dumps(dataclasses.asdict(self.config))
        self._proc = subprocess.Popen(
            [sys.executable, "-m", "characterdesign.hardware.emulator", "--config", config, "--exit-on-eof"],
            stdin=subprocess.PIPE, stdout=subprocess.PIPE, stderr=subprocess.PIPE, start_new_session=True)
        try:
            self.port = self._readline(timeout).strip()
        except BaseException:
            self.stop()
            raise
        if not self.port.startswith("/"):
            self.stop()
            raise RuntimeError(f"emulator failed to start: {self.port}")
        return self

    def command(self, cmd: str, **kwargs: Any) -> Any:
        """Send a control command and return its result."""
        if self._proc is None or self._proc.stdin is None:
            raise RuntimeError("emulator not running")
        with self._lock:
            self._proc.stdin.write((json.dumps({"cmd": cmd, **kwargs}) + "\n").encode())
            self._proc.stdin.flush()
            reply = json.loads(self._readline(10.0))
        if not reply.get("ok"):
            raise RuntimeError(f"emulator command {cmd!r} failed: {reply.get('error')}")
        return reply.get("result")

    # conveniences
    def state(self) -> dict[int, dict[str, Any]]:
        """Key registers of every servo, keyed by servo ID."""
        return {int(k): v for k, v in self.command("state").items()}

    def read(self, servo_id: int, name: str) -> int:
        """One register of one servo."""
        return self.command("read", id=servo_id, name=name)

    def poke(self, servo_id: int, name: str, value: int) -> None:
        """Set a register (or the simulated position) directly, bypassing the protocol."""
        self.command("poke", id=servo_id, name=name, value=value)

    def goal_log(self, since: int = 0) -> list[dict[str, Any]]:
        """Every goal-position write received (accepted or not)."""
        return self.command("goal_log", since=since)

    def torque_log(self) -> list[dict[str, Any]]:
        """Every accepted torque-enable write."""
        return self.command("torque_log")

    def rejected(self) -> list[dict[str, Any]]:
        """Every write the servos refused (with the error number)."""
        return self.command("rejected")

    def stats(self) -> dict[str, Any]:
        """Counters (per instruction, CRC errors, dropped/corrupted replies, goal writes)."""
        return self.command("stats")

    def inject(self, **fault: Any) -> None:
        """Activate a :class:`Fault` now."""
        Fault(**fault)  # validate here, with a clear error
        self.command("inject", fault=fault)

    def clear_faults(self) -> None:
        """Remove all reply faults."""
        self.command("clear_faults")

    def clear_logs(self) -> None:
        """Empty the logs and counters."""
        self.command("clear_logs")

    def stop(self) -> None:
        """Stop the child process."""
        proc, self._proc = self._proc, None
        if proc is None:
            return
        try:
            if proc.stdin is not None:
                proc.stdin.write(b'{"cmd": "stop"}\n')
                proc.stdin.flush()
                proc.stdin.close()
        except (OSError, ValueError):
            pass
        try:
            proc.wait(3.0)
        except subprocess.TimeoutExpired:
            proc.terminate()
            try:
                proc.wait(2.0)
            except subprocess.TimeoutExpired:
                proc.kill()
                proc.wait()
        for stream in (proc.stdout, proc.stderr):
            if stream is not None:
                stream.close()

    def __enter__(self) -> "EmulatorProcess":
        return self.start() if self._proc is None else self

    def __exit__(self, *exc: Any) -> None:
        self.stop()


# ---------------------------------------------------------------------------------------------
# command line (hardware/emulator.py)

def main(argv: list[str] | None = None) -> int:
    """Serve an emulated bus in the foreground.

    Prints the pseudo-terminal path on the first line of stdout. Control commands are JSON
    lines on stdin, each answered by a JSON line on stdout, e.g.::

        {"cmd": "state"}
        {"cmd": "inject", "fault": {"kind": "hardware_error", "servo_id": 3, "bits": 32}}
        {"cmd": "inject", "fault": {"kind": "drop", "servo_id": 2, "count": 1}}
        {"cmd": "goal_log", "since": 0}
        {"cmd": "poke", "id": 1, "name": "present_position", "value": 1500}
        {"cmd": "stats"} / {"cmd": "clear_faults"} / {"cmd": "clear_logs"} / {"cmd": "stop"}
    """
    parser = argparse.ArgumentParser(prog="hardware/emulator.py", description=main.__doc__.split("\n")[0])
    parser.add_argument("--ids", default="1,2,3,4,5", help="servo IDs, comma separated (default 1..5)")
    parser.add_argument("--model", type=int, default=1020, help="model number (1020 = XM430-W350)")
    parser.add_argument("--positions", default=None, help="initial positions [ticks], comma separated")
    parser.add_argument("--fault", action="append", default=[], metavar="JSON",
                        help='fault active from the start, e.g. \'{"kind": "drop", "servo_id": 2, "probability": 0.1}\'')
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--config", default=None, metavar="JSON",
                        help="the whole EmulatorConfig as JSON (overrides the options above)")
    parser.add_argument("--exit-on-eof", action="store_true", help="stop when stdin closes")
    parser.add_argument("-v", "--verbose", action="store_true")
    args = parser.parse_args(argv)
    logging.basicConfig(level=logging.INFO if args.verbose else logging.WARNING, stream=sys.stderr,
                        format="emulator %(levelname)s: %(message)s")
    try:
        ids = tuple(int(x) for x in args.ids.split(","))
        positions = tuple(int(x) for x in args.positions.split(",")) if args.positions else None
        faults = tuple(Fault(**json.loads(f)) for f in args.fault)
        if args.config:
            config = _config_from_dict(json.loads(args.config))
        else:
            config = EmulatorConfig(servo_ids=ids, model_number=args.model, positions=positions, faults=faults,
                                    seed=args.seed)
    except (ValueError, TypeError) as exc:
        print(f"error: {exc}", file=sys.stderr)
        return 2
    emulator = Emulator(config)
    master, slave, path = _open_pty()
    print(path, flush=True)
    stdin_fd = sys.stdin.fileno()
    state = {"open": True}
    pending = bytearray()

    def reply(obj: Any) -> None:
        sys.stdout.write(json.dumps(obj) + "\n")
        sys.stdout.flush()

    def on_control() -> bool:
        chunk = os.read(stdin_fd, 65536)
        if not chunk:
            state["open"] = False
            return False
        pending.extend(chunk)
        while b"\n" in pending:
            raw, _, rest = bytes(pending).partition(b"\n")
            pending[:] = rest
            line = raw.decode(errors="replace").strip()
            if not line:
                continue
            try:
                cmd = json.loads(line)
                if cmd.get("cmd") == "stop":
                    reply({"ok": True})
                    return False
                reply({"ok": True, "result": emulator.command(cmd)})
            except Exception as exc:  # noqa: BLE001
                reply({"ok": False, "error": f"{type(exc).__name__}: {exc}"})
        return True

    import signal

    def stop(signum, frame):  # noqa: ARG001
        raise SystemExit(0)

    signal.signal(signal.SIGTERM, stop)
    try:
        serve(emulator, master, stdin_fd, on_control)
        if not state["open"] and not args.exit_on_eof:  # stdin closed (started in the background): serve on
            serve(emulator, master, None, lambda: True)
    except (KeyboardInterrupt, SystemExit):
        pass
    finally:
        os.close(master)
        os.close(slave)
    return 0


if __name__ == "__main__":
    sys.exit(main())
