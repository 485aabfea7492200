"""Rig description: which servo winds which string, and every limit the controller enforces.

A rig is a TOML file (see ``hardware/README.md`` and ``hardware/toureiffel_rig.toml``) parsed
with :mod:`tomllib` into frozen, validated dataclasses. Field names follow the file's keys, and
keys carry their unit (``spool_radius_mm``, ``max_tension_n``), so an error message names the key
exactly as it is written in the file.

Sign conventions
----------------
*Winding* ``w = rest_length - length`` [mm] is how much string the spool has taken in relative
to the rest pose (positive = string shortened). The goal position is::

    ticks = zero_offset + direction * (w / spool_radius) * ticks_per_rev / (2 pi)

so at rest length every servo sits at its calibrated ``zero_offset``.
"""

from __future__ import annotations

import dataclasses
import logging
import math
import pathlib
import tomllib
from typing import Any, Mapping, Sequence

__all__ = [
    "CONTROL_TABLES",
    "REGISTER_SIZES",
    "BusConfig",
    "ControlTable",
    "MotionConfig",
    "Register",
    "Rig",
    "ServoConfig",
    "StringServo",
    "load_rig",
    "rig_from_dict",
    "rig_to_toml",
    "with_zero_offsets",
]

logger = logging.getLogger(__name__)

BAUD_RATES = (9600, 57600, 115200, 1000000, 2000000, 3000000, 4000000)
"""Baud rates of the X series (Baud Rate register 8 = 0..6) that dynamixel-sdk's PortHandler
also accepts (the servos' 4.5 Mbps, value 7, it does not)."""

OPERATING_MODES = {0: "current", 1: "velocity", 3: "position", 4: "extended position",
                   5: "current-based position", 16: "PWM"}

SHUTDOWN_OVERHEAT = 0x04
"""Shutdown (63) bit: torque off on overheating."""
SHUTDOWN_OVERLOAD = 0x20
"""Shutdown (63) bit: torque off on a persistent overload."""

# register name -> (size in bytes, signed)
REGISTER_SIZES: dict[str, tuple[int, bool]] = {
    "model_number": (2, False),
    "firmware_version": (1, False),
    "id": (1, False),
    "baud_rate": (1, False),
    "return_delay_time": (1, False),
    "operating_mode": (1, False),
    "current_limit": (2, False),
    "velocity_limit": (4, False),
    "max_position_limit": (4, False),
    "min_position_limit": (4, False),
    "shutdown": (1, False),
    "torque_enable": (1, False),
    "hardware_error_status": (1, False),
    "bus_watchdog": (1, True),
    "goal_current": (2, True),
    "goal_velocity": (4, True),
    "profile_acceleration": (4, False),
    "profile_velocity": (4, False),
    "goal_position": (4, True),
    "moving": (1, False),
    "present_current": (2, True),
    "present_velocity": (4, True),
    "present_position": (4, True),
    "present_temperature": (1, False),
}

GOAL_REGISTERS = ("goal_current", "goal_velocity", "goal_position")
"""Registers that command motion; only the bus's guarded methods may write them."""


@dataclasses.dataclass(frozen=True)
class Register:
    """Address and encoding of one control-table entry."""

    name: str
    """Register name, e.g. ``"goal_position"``."""
    address: int
    """Control-table address."""
    size: int
    """Width in bytes (1, 2 or 4)."""
    signed: bool
    """Whether the value is two's-complement signed."""


@dataclasses.dataclass(frozen=True)
class ControlTable:
    """Protocol 2.0 control table of one servo family (defaults: X-series, e.g. XM430-W350).

    Addresses are from the ROBOTIS e-Manual of the X-series. Each ``addr_<register>`` field is
    the control-table address of that register (sizes and signedness in
    :data:`REGISTER_SIZES`). Override any of them in the rig's ``[servo.table_overrides]``
    (without the ``addr_`` prefix) if your model differs.
    """

    name: str = "X-series"
    """Name of the table (a key of :data:`CONTROL_TABLES` or a user label)."""
    model_number: int | None = None
    """Expected Model Number (address 0) returned by ping; ``None`` accepts any model."""
    ticks_per_rev: int = 4096
    """Encoder ticks per spool revolution [ticks/rev]."""
    current_unit_ma: float = 2.69
    """Unit of Goal/Present Current and Current Limit [mA per unit]."""
    velocity_unit_rpm: float = 0.229
    """Unit of Velocity Limit, Profile Velocity and Present Velocity [rev/min per unit]."""
    watchdog_unit_ms: float = 20.0
    """Unit of the Bus Watchdog register [ms per unit]."""
    eeprom_end: int = 64
    """First RAM address; EEPROM (below this) is writable only with torque off."""
    multi_turn_range: int = 1_048_575
    """Goal position range in modes 4 and 5: +-this many ticks."""
    addr_model_number: int = 0
    addr_firmware_version: int = 6
    addr_id: int = 7
    addr_baud_rate: int = 8
    addr_return_delay_time: int = 9
    addr_operating_mode: int = 11
    addr_current_limit: int = 38
    addr_velocity_limit: int = 44
    addr_max_position_limit: int = 48
    addr_min_position_limit: int = 52
    addr_shutdown: int = 63
    addr_torque_enable: int = 64
    addr_hardware_error_status: int = 70
    addr_bus_watchdog: int = 98
    addr_goal_current: int = 102
    addr_goal_velocity: int = 104
    addr_profile_acceleration: int = 108
    addr_profile_velocity: int = 112
    addr_goal_position: int = 116
    addr_moving: int = 122
    addr_present_current: int = 126
    addr_present_velocity: int = 128
    addr_present_position: int = 132
    addr_present_temperature: int = 146

    def __post_init__(self) -> None:
        for f in dataclasses.fields(self):
            if f.name.startswith("addr_"):
                value = getattr(self, f.name)
                if not isinstance(value, int) or isinstance(value, bool) or not 0 <= value <= 1023:
                    raise ValueError(f"{f.name[5:]} = {value!r}: an address must be an integer in 0..1023")
        if self.ticks_per_rev <= 0:
            raise ValueError(f"ticks_per_rev = {self.ticks_per_rev}: must be > 0")
        for name in ("current_unit_ma", "velocity_unit_rpm", "watchdog_unit_ms"):
            value = getattr(self, name)
            if not (isinstance(value, (int, float)) and math.isfinite(value) and value > 0):
                raise ValueError(f"{name} = {value!r}: must be a finite number > 0")
        # playback reads goal position .. present position in one sync read
        lo = self.addr_goal_position
        hi = self.addr_present_position + 4
        if not (lo + 4 <= self.addr_present_current and self.addr_present_current + 2 <= self.addr_present_velocity
                and self.addr_present_velocity + 4 <= self.addr_present_position and hi <= lo + 64):
            raise ValueError(
                f"goal_position = {lo}, present_current = {self.addr_present_current}, present_velocity = "
                f"{self.addr_present_velocity}, present_position = {self.addr_present_position}: must be in this "
                "order within 64 bytes (they are read in one sync read every frame)")

    def register(self, name: str) -> Register:
        """The :class:`Register` called ``name`` (a key of :data:`REGISTER_SIZES`)."""
        try:
            size, signed = REGISTER_SIZES[name]
        except KeyError:
            raise ValueError(f"unknown register {name!r}; known: {', '.join(REGISTER_SIZES)}") from None
        return Register(name, getattr(self, "addr_" + name), size, signed)

    def ticks_per_mm(self, spool_radius_mm: float) -> float:
        """Ticks per millimetre of string wound on a spool of the given radius [ticks/mm]."""
        return self.ticks_per_rev / (2.0 * math.pi * spool_radius_mm)


CONTROL_TABLES: dict[str, ControlTable] = {
    "X-series": ControlTable(),
    "XM430-W350": ControlTable(name="XM430-W350", model_number=1020),
    "XM430-W210": ControlTable(name="XM430-W210", model_number=1030),
    "XM540-W270": ControlTable(name="XM540-W270", model_number=1120),
    "XM540-W150": ControlTable(name="XM540-W150", model_number=1130),
}
"""Named control tables; X-series addresses, model numbers from the ROBOTIS e-Manual."""


def _is_number(value: Any) -> bool:
    return isinstance(value, (int, float)) and not isinstance(value, bool) and math.isfinite(value)


def _is_int(value: Any) -> bool:
    return isinstance(value, int) and not isinstance(value, bool)


@dataclasses.dataclass(frozen=True)
class BusConfig:
    """Serial bus settings."""

    port: str = "/dev/ttyUSB0"
    """Serial device of the USB adapter (U2D2, USB2Dynamixel); ``--port`` overrides it."""
    baud_rate: int = 57600
    """Baud rate [bit/s]; must equal the servos' Baud Rate register (factory default 57600)."""
    protocol_version: float = 2.0
    """Dynamixel protocol version; only 2.0 is supported."""
    retries: int = 2
    """Extra attempts after a missing or corrupt reply before the failure is reported."""
    latency_timer_ms: float = 16.0
    """USB adapter latency timer [ms]; dynamixel-sdk waits about 2 x this + 2 ms for a reply."""
    update_rate_hz: float = 50.0
    """Rate at which goals are sent during playback [Hz]."""
    watchdog_ms: float = 100.0
    """Bus watchdog [ms]: servos stop if no packet arrives for this long; 0 disables it."""

    def __post_init__(self) -> None:
        if not isinstance(self.port, str) or not self.port:
            raise ValueError(f"port = {self.port!r}: must be a non-empty string")
        if self.baud_rate not in BAUD_RATES:
            raise ValueError(f"baud_rate = {self.baud_rate!r}: must be one of {BAUD_RATES} (the X series' rates "
                             "that dynamixel-sdk can open)")
        if self.protocol_version != 2.0:
            raise ValueError(f"protocol_version = {self.protocol_version!r}: only 2.0 is supported")
        if not _is_int(self.retries) or not 0 <= self.retries <= 10:
            raise ValueError(f"retries = {self.retries!r}: must be an integer in 0..10")
        if not _is_number(self.latency_timer_ms) or not 0 < self.latency_timer_ms <= 255:
            raise ValueError(f"latency_timer_ms = {self.latency_timer_ms!r}: must be in (0, 255]")
        if not _is_number(self.update_rate_hz) or not 1 <= self.update_rate_hz <= 1000:
            raise ValueError(f"update_rate_hz = {self.update_rate_hz!r}: must be in [1, 1000]")
        if not _is_number(self.watchdog_ms) or not 0 <= self.watchdog_ms <= 127 * 20:
            raise ValueError(f"watchdog_ms = {self.watchdog_ms!r}: must be in [0, 2540] (0 disables)")
        if 0 < self.watchdog_ms < 2000.0 / self.update_rate_hz:
            raise ValueError(
                f"watchdog_ms = {self.watchdog_ms!r}: shorter than two update periods at "
                f"update_rate_hz = {self.update_rate_hz}; the watchdog would trip during playback")

    def frame_wire_time_s(self, n_servos: int) -> float:
        """Time on the wire of one playback frame [s]: sync write of goals, sync read of state.

        10 bits per byte; sync write 14 + 5 n bytes, sync read 14 + n bytes, n status packets of
        31 bytes (goal position .. present position). USB latency and the servos' return delay
        come on top (see :meth:`frame_time_s`).
        """
        n_bytes = (14 + 5 * n_servos) + (14 + n_servos) + 31 * n_servos
        return 10.0 * n_bytes / self.baud_rate

    def frame_time_s(self, n_servos: int) -> float:
        """Worst-case time of one playback frame [s]: :meth:`frame_wire_time_s` plus the USB
        latency timer (the adapter holds the last bytes of the sync read's replies that long)."""
        return self.frame_wire_time_s(n_servos) + self.latency_timer_ms * 1e-3


@dataclasses.dataclass(frozen=True)
class ServoConfig:
    """Settings written to every servo before it moves."""

    table: ControlTable = dataclasses.field(default_factory=lambda: CONTROL_TABLES["XM430-W350"])
    """Control table (addresses, units, expected model number)."""
    operating_mode: int = 5
    """Operating Mode register (11); only 5 (current-based position), where Goal Current caps
    the tension. In 3 (position) and 4 (extended position) an XM430 ignores Goal Current."""
    current_limit_ma: float = 1000.0
    """Current Limit written to EEPROM (38) [mA]; Goal Current can never exceed it."""
    velocity_limit_rpm: float = 40.0
    """Velocity Limit written to EEPROM (44) and used as Profile Velocity (112) [rev/min]."""
    shutdown: int = 0b0011_0100
    """Shutdown register (63): hardware errors that turn torque off (default: overheat, shock, overload)."""
    return_delay_us: float = 0.0
    """Return Delay Time written to EEPROM (9) [us]; factory default 500 us per reply slows sync reads."""

    def __post_init__(self) -> None:
        if not isinstance(self.table, ControlTable):
            raise TypeError(f"table = {self.table!r}: must be a ControlTable")
        if self.operating_mode != 5:
            name = OPERATING_MODES.get(self.operating_mode, "unknown") if _is_int(self.operating_mode) else "unknown"
            raise ValueError(
                f"operating_mode = {self.operating_mode!r} ({name}): must be 5 (current-based position), the only "
                "mode in which Goal Current caps the string tension; in 3 (position) and 4 (extended position) "
                "the servo ignores Goal Current, so a snag would get its full stall torque")
        if not _is_number(self.current_limit_ma) or self.current_limit_ma <= 0:
            raise ValueError(f"current_limit_ma = {self.current_limit_ma!r}: must be > 0")
        if self.current_limit_units > 0xFFFF:
            raise ValueError(f"current_limit_ma = {self.current_limit_ma!r}: too large for the register")
        if not _is_number(self.velocity_limit_rpm) or self.velocity_limit_rpm <= 0:
            raise ValueError(f"velocity_limit_rpm = {self.velocity_limit_rpm!r}: must be > 0")
        if not _is_int(self.shutdown) or not 0 <= self.shutdown <= 255:
            raise ValueError(f"shutdown = {self.shutdown!r}: must be an integer bit mask in 0..255")
        if not _is_number(self.return_delay_us) or not 0 <= self.return_delay_us <= 508:
            raise ValueError(f"return_delay_us = {self.return_delay_us!r}: must be in [0, 508]")
        missing = [name for bit, name in ((SHUTDOWN_OVERHEAT, "overheating"), (SHUTDOWN_OVERLOAD, "overload"))
                   if not self.shutdown & bit]
        if missing:
            logger.warning("shutdown = %d: torque stays on after %s errors (protection off); the default 52 "
                           "switches it off on overheating, electrical shock and overload", self.shutdown,
                           " and ".join(missing))

    @property
    def current_limit_units(self) -> int:
        """Current Limit in register units (rounded down)."""
        return int(self.current_limit_ma / self.table.current_unit_ma)

    @property
    def velocity_limit_units(self) -> int:
        """Velocity Limit in register units (rounded down, at least 1)."""
        return max(1, int(self.velocity_limit_rpm / self.table.velocity_unit_rpm))


@dataclasses.dataclass(frozen=True)
class MotionConfig:
    """Bounds on the string motion during playback."""

    max_speed_mm_s: float = 40.0
    """Largest string speed [mm/s]; segments are slowed down to respect it."""
    max_accel_mm_s2: float = 200.0
    """Largest string acceleration [mm/s^2] (not enforced by the ``linear`` profile)."""
    profile: str = "minjerk"
    """Interpolation between keyframes: ``linear``, ``trapezoid`` or ``minjerk``."""
    max_tracking_error_mm: float = 10.0
    """Largest distance between a string's goal and its present position during playback
    [mm]; beyond it the servo is not following (stalled at its tension cap, snagged, wrong
    direction) and playback stops."""
    max_approach_mm: float = 10.0
    """Largest move from where the servos are to the rest pose at the start of playback [mm];
    a longer one (servos far from their calibrated zero) is refused unless confirmed."""

    def __post_init__(self) -> None:
        if not _is_number(self.max_speed_mm_s) or self.max_speed_mm_s <= 0:
            raise ValueError(f"max_speed_mm_s = {self.max_speed_mm_s!r}: must be > 0")
        if not _is_number(self.max_accel_mm_s2) or self.max_accel_mm_s2 <= 0:
            raise ValueError(f"max_accel_mm_s2 = {self.max_accel_mm_s2!r}: must be > 0")
        if self.profile not in ("linear", "trapezoid", "minjerk"):
            raise ValueError(f"profile = {self.profile!r}: must be 'linear', 'trapezoid' or 'minjerk'")
        for name in ("max_tracking_error_mm", "max_approach_mm"):
            value = getattr(self, name)
            if not _is_number(value) or value <= 0:
                raise ValueError(f"{name} = {value!r}: must be > 0 [mm]")


@dataclasses.dataclass(frozen=True)
class StringServo:
    """One string and the servo that winds it."""

    servo_id: int
    """Dynamixel ID (1..252)."""
    spool_radius_mm: float
    """Radius of the pulley the string winds on [mm]."""
    zero_offset: int
    """Goal position at the rest pose [ticks]; set by ``servo calibrate``."""
    direction: int
    """+1 if winding the string in increases the position, -1 otherwise."""
    travel_mm: tuple[float, float]
    """Allowed winding relative to rest, (min, max) [mm]; positive = string shorter than at rest."""
    max_tension_n: float
    """Largest string tension [N]; Goal Current is set to the matching current."""
    torque_constant_nm_per_a: float
    """Motor torque per ampere at the output shaft [N m/A] (XM430-W350: about 1.78)."""
    name: str = ""
    """Label used in messages and logs (default: ``string<k>``)."""
    calibrated_rest_length_mm: float | None = None
    """Rest length [mm] of the design the rig was calibrated for (``servo calibrate
    RESULT_DIR`` records it): ``zero_offset`` is this string at that length. A design with
    another rest length is refused (the strings are tied for another design). None: calibrated
    without a design, not checked."""

    def __post_init__(self) -> None:
        if self.calibrated_rest_length_mm is not None and (
                not _is_number(self.calibrated_rest_length_mm)
                or self.calibrated_rest_length_mm <= 0):
            raise ValueError(f"calibrated_rest_length_mm = {self.calibrated_rest_length_mm!r}: "
                             "must be a finite number > 0 [mm]")
        if not _is_int(self.servo_id) or not 0 <= self.servo_id <= 252:
            raise ValueError(f"servo_id = {self.servo_id!r}: must be an integer in 0..252")
        if not _is_number(self.spool_radius_mm) or self.spool_radius_mm <= 0:
            raise ValueError(f"spool_radius_mm = {self.spool_radius_mm!r}: must be > 0")
        if not _is_int(self.zero_offset) or abs(self.zero_offset) > 1_048_575:
            raise ValueError(f"zero_offset = {self.zero_offset!r}: must be an integer tick count")
        if self.direction not in (1, -1) or isinstance(self.direction, bool):
            raise ValueError(f"direction = {self.direction!r}: must be +1 or -1")
        travel = self.travel_mm
        if (not isinstance(travel, tuple) or len(travel) != 2 or not all(_is_number(v) for v in travel)):
            raise ValueError(f"travel_mm = {travel!r}: must be [min, max] in mm")
        if not travel[0] <= 0.0 <= travel[1] or travel[0] == travel[1]:
            raise ValueError(f"travel_mm = {list(travel)!r}: need min <= 0 <= max and min < max "
                             "(the rest pose, winding 0, must be reachable)")
        if not _is_number(self.max_tension_n) or self.max_tension_n <= 0:
            raise ValueError(f"max_tension_n = {self.max_tension_n!r}: must be > 0")
        if not _is_number(self.torque_constant_nm_per_a) or self.torque_constant_nm_per_a <= 0:
            raise ValueError(f"torque_constant_nm_per_a = {self.torque_constant_nm_per_a!r}: must be > 0")

    def current_ma(self, tension_n: float) -> float:
        """Motor current that holds ``tension_n`` [N] on the spool [mA].

        ``torque = tension * spool_radius``; ``current = torque / torque_constant``.
        """
        return tension_n * (self.spool_radius_mm * 1e-3) / self.torque_constant_nm_per_a * 1e3


@dataclasses.dataclass(frozen=True)
class Rig:
    """A complete rig: bus, servo settings, motion bounds and one entry per string."""

    name: str
    """Rig name (e.g. ``toureiffel``)."""
    bus: BusConfig
    """Serial bus settings."""
    servo: ServoConfig
    """Settings shared by every servo."""
    motion: MotionConfig
    """Speed and acceleration bounds of the string motion."""
    strings: tuple[StringServo, ...]
    """One entry per design string, in the design's order."""
    source: str = ""
    """File the rig was read from (for messages)."""
    calibrated: bool = False
    """Whether ``servo calibrate`` took the zero offsets (it writes ``calibrated = true``);
    ``servo play`` refuses a rig that was never calibrated unless told otherwise."""

    def __post_init__(self) -> None:
        if not self.strings:
            raise ValueError("strings: a rig needs at least one [[strings]] entry")
        ids = [s.servo_id for s in self.strings]
        dupes = sorted({i for i in ids if ids.count(i) > 1})
        if dupes:
            raise ValueError(f"strings: servo_id {dupes} used more than once")
        if not isinstance(self.calibrated, bool):
            raise ValueError(f"calibrated = {self.calibrated!r}: must be true or false")
        table = self.servo.table
        for k, s in enumerate(self.strings):
            where = f"strings[{k}] (servo_id {s.servo_id})"
            need = s.current_ma(s.max_tension_n)
            if need > self.servo.current_limit_ma:
                raise ValueError(
                    f"{where}: max_tension_n = {s.max_tension_n} N needs {need:.0f} mA, more than "
                    f"servo.current_limit_ma = {self.servo.current_limit_ma} mA")
            if need < table.current_unit_ma:
                raise ValueError(
                    f"{where}: max_tension_n = {s.max_tension_n} N needs only {need:.2f} mA, below one "
                    f"current unit ({table.current_unit_ma} mA); the tension cap could not be set")
            span = (s.travel_mm[1] - s.travel_mm[0]) * table.ticks_per_mm(s.spool_radius_mm)
            if span >= table.ticks_per_rev:
                raise ValueError(
                    f"{where}: travel_mm = {list(s.travel_mm)} spans {span:.0f} ticks, a full turn or more "
                    f"({table.ticks_per_rev}); the servo loses turns at power-up, so the zero would be ambiguous. "
                    "Use a larger spool or less travel")
            lo, hi = self.tick_limits(k)
            if max(abs(lo), abs(hi)) > table.multi_turn_range:
                raise ValueError(f"{where}: travel reaches ticks [{lo}, {hi}], outside the servo's range")
            max_rpm = self.motion.max_speed_mm_s / s.spool_radius_mm / (2 * math.pi) * 60.0
            if max_rpm > self.servo.velocity_limit_rpm:
                raise ValueError(
                    f"{where}: motion.max_speed_mm_s = {self.motion.max_speed_mm_s} needs {max_rpm:.1f} rpm, "
                    f"more than servo.velocity_limit_rpm = {self.servo.velocity_limit_rpm}")

    @property
    def is_calibrated(self) -> bool:
        """Whether the zero offsets were calibrated: ``calibrated``, or a design's rest lengths
        recorded by ``servo calibrate RESULT_DIR``."""
        return self.calibrated or any(s.calibrated_rest_length_mm is not None for s in self.strings)

    def check_update_rate(self, rate_hz: float) -> None:
        """Raise ValueError if a playback frame does not fit the period at ``rate_hz`` [Hz].

        One frame (sync write + sync read, :meth:`BusConfig.frame_time_s`: wire time plus the USB
        latency timer) must take at most 80 % of the period. Only playback needs this; scan and
        calibrate send a few packets and do not.
        """
        n = len(self.strings)
        wire_s = self.bus.frame_wire_time_s(n)
        frame_s = self.bus.frame_time_s(n)
        if frame_s > 0.8 / rate_hz:
            raise ValueError(
                f"one playback frame for {n} servos takes {wire_s * 1e3:.1f} ms on the wire at bus.baud_rate = "
                f"{self.bus.baud_rate} plus up to {self.bus.latency_timer_ms:g} ms of USB latency "
                f"(bus.latency_timer_ms) = {frame_s * 1e3:.1f} ms, more than 80% of the {1e3 / rate_hz:.0f} ms period "
                f"at {rate_hz:g} Hz; set the adapter's latency timer to 1 ms and bus.latency_timer_ms to match "
                "(hardware/README.md, USB latency), raise the baud rate (e.g. 1000000), or lower the rate")

    @property
    def servo_ids(self) -> tuple[int, ...]:
        """Servo IDs in string order."""
        return tuple(s.servo_id for s in self.strings)

    def label(self, k: int) -> str:
        """``'string 3 (servo 3)'``-style label of string ``k`` (0-based)."""
        s = self.strings[k]
        return f"{s.name or f'string {k + 1}'} (servo {s.servo_id})"

    def winding_to_ticks(self, k: int, winding_mm: float) -> float:
        """Unrounded goal position of string ``k`` for a winding [mm] relative to rest [ticks]."""
        s = self.strings[k]
        return s.zero_offset + s.direction * winding_mm * self.servo.table.ticks_per_mm(s.spool_radius_mm)

    def ticks_to_winding(self, k: int, ticks: float) -> float:
        """Winding [mm] of string ``k`` at a servo position [ticks] (inverse of :meth:`winding_to_ticks`)."""
        s = self.strings[k]
        return (ticks - s.zero_offset) * s.direction / self.servo.table.ticks_per_mm(s.spool_radius_mm)

    def tick_limits(self, k: int) -> tuple[int, int]:
        """Integer goal-position limits (low, high) of string ``k`` from its travel [ticks].

        Rounded the same way as goals, so a pose inside the travel always maps inside these.
        """
        a = round(self.winding_to_ticks(k, self.strings[k].travel_mm[0]))
        b = round(self.winding_to_ticks(k, self.strings[k].travel_mm[1]))
        return (min(a, b), max(a, b))

    def goal_current_units(self, k: int) -> int:
        """Goal Current of string ``k``: the current of its ``max_tension_n`` [register units]."""
        s = self.strings[k]
        # Rounded down (the servo must not pull more), but not below an exact multiple by a
        # rounding error: 13.64637 N needs exactly 57 units at 20 mm and gave 56.
        units = int(s.current_ma(s.max_tension_n) / self.servo.table.current_unit_ma + 1e-9)
        return max(1, min(units, self.servo.current_limit_units))

    def tension_cap_n(self, k: int) -> float:
        """The tension [N] string ``k``'s servo can hold at its written Goal Current
        (:meth:`goal_current_units`, whole units rounded down): at most about
        ``max_tension_n``, and what a design is checked against."""
        s = self.strings[k]
        return self.goal_current_units(k) * self.servo.table.current_unit_ma / s.current_ma(1.0)


# ---------------------------------------------------------------------------------------------
# TOML I/O

_TOP_KEYS = {"name", "description", "calibrated", "bus", "servo", "motion", "strings"}
_SERVO_KEYS = {"table", "table_overrides", "operating_mode", "current_limit_ma", "velocity_limit_rpm",
               "shutdown", "return_delay_us", "torque_constant_nm_per_a"}
_STRING_KEYS = {"servo_id", "name", "spool_radius_mm", "zero_offset", "direction", "travel_mm",
                "max_tension_n", "torque_constant_nm_per_a", "calibrated_rest_length_mm"}


def _check_keys(section: str, data: Mapping[str, Any], allowed: set[str]) -> None:
    if not isinstance(data, Mapping):
        raise ValueError(f"{section}: must be a table, got {data!r}")
    unknown = sorted(set(data) - allowed)
    if unknown:
        raise ValueError(f"{section}: unknown key(s) {unknown}; allowed: {sorted(allowed)}")


def _build(cls, section: str, kwargs: dict[str, Any]):
    try:
        return cls(**kwargs)
    except (TypeError, ValueError) as exc:
        raise ValueError(f"{section}: {exc}") from None


def rig_from_dict(data: Mapping[str, Any], source: str = "") -> Rig:
    """Build a :class:`Rig` from parsed TOML data (see :func:`load_rig`)."""
    prefix = f"{source}: " if source else ""
    try:
        return _rig_from_dict(data, source)
    except ValueError as exc:
        raise ValueError(prefix + str(exc)) from None


def _rig_from_dict(data: Mapping[str, Any], source: str) -> Rig:
    _check_keys("top level", data, _TOP_KEYS)
    name = data.get("name", "rig")
    if not isinstance(name, str):
        raise ValueError(f"name = {name!r}: must be a string")
    bus_data = dict(data.get("bus", {}))
    _check_keys("[bus]", bus_data, {f.name for f in dataclasses.fields(BusConfig)})
    bus = _build(BusConfig, "[bus]", bus_data)

    servo_data = dict(data.get("servo", {}))
    _check_keys("[servo]", servo_data, _SERVO_KEYS)
    table_name = servo_data.pop("table", "XM430-W350")
    if table_name not in CONTROL_TABLES:
        raise ValueError(f"[servo] table = {table_name!r}: unknown; known tables: {sorted(CONTROL_TABLES)}")
    overrides = dict(servo_data.pop("table_overrides", {}))
    allowed = {f.name[5:] for f in dataclasses.fields(ControlTable)
               if f.name.startswith("addr_") and f.name != "addr_model_number"}
    allowed |= {"model_number", "ticks_per_rev", "current_unit_ma", "velocity_unit_rpm", "watchdog_unit_ms"}
    _check_keys("[servo.table_overrides]", overrides, allowed)
    # "model_number" is both an address and the expected value: in overrides it is the expected value
    kw = {("addr_" + k if k in REGISTER_SIZES and k != "model_number" else k): v for k, v in overrides.items()}
    if "model_number" in overrides and not (overrides["model_number"] is None or _is_int(overrides["model_number"])):
        raise ValueError(f"[servo.table_overrides] model_number = {overrides['model_number']!r}: must be an integer")
    base_table = CONTROL_TABLES[table_name]
    table = _build(lambda **k: dataclasses.replace(base_table, **k), "[servo.table_overrides]", kw)
    default_kt = servo_data.pop("torque_constant_nm_per_a", None)
    servo = _build(ServoConfig, "[servo]", {"table": table, **servo_data})

    motion_data = dict(data.get("motion", {}))
    _check_keys("[motion]", motion_data, {f.name for f in dataclasses.fields(MotionConfig)})
    motion = _build(MotionConfig, "[motion]", motion_data)

    raw_strings = data.get("strings")
    if not isinstance(raw_strings, list) or not raw_strings:
        raise ValueError("strings: need at least one [[strings]] table")
    strings = []
    for k, entry in enumerate(raw_strings):
        section = f"[[strings]] #{k + 1}"
        _check_keys(section, entry, _STRING_KEYS)
        kwargs = dict(entry)
        if "servo_id" in kwargs:
            section += f" (servo_id {kwargs['servo_id']})"
        if "torque_constant_nm_per_a" not in kwargs:
            if default_kt is None:
                raise ValueError(f"{section}: torque_constant_nm_per_a missing (give it here or in [servo])")
            kwargs["torque_constant_nm_per_a"] = default_kt
        if "travel_mm" in kwargs and isinstance(kwargs["travel_mm"], list):
            kwargs["travel_mm"] = tuple(kwargs["travel_mm"])
        missing = sorted({"servo_id", "spool_radius_mm", "zero_offset", "direction", "travel_mm",
                          "max_tension_n"} - set(kwargs))
        if missing:
            raise ValueError(f"{section}: missing key(s) {missing}")
        kwargs.setdefault("name", f"string{k + 1}")
        strings.append(_build(StringServo, section, kwargs))
    return Rig(name=name, bus=bus, servo=servo, motion=motion, strings=tuple(strings), source=source,
               calibrated=data.get("calibrated", False))  # checked by Rig


def load_rig(path: str | pathlib.Path) -> Rig:
    """Read and validate a rig TOML file.

    Parameters
    ----------
    path : str or Path
        The rig file, e.g. ``hardware/toureiffel_rig.toml``.

    Raises
    ------
    ValueError
        If the file is not valid TOML or a field is missing or out of range; the message names
        the file, the table and the key.
    """
    path = pathlib.Path(path)
    try:
        with path.open("rb") as fh:
            data = tomllib.load(fh)
    except FileNotFoundError:
        raise ValueError(f"{path}: rig file not found") from None
    except tomllib.TOMLDecodeError as exc:
        raise ValueError(f"{path}: not valid TOML: {exc}") from None
    return rig_from_dict(data, source=str(path))


def with_zero_offsets(rig: Rig, zero_offsets: Mapping[int, int],
                      rest_length_mm: Sequence[float] | None = None) -> Rig:
    """A copy of ``rig`` with new ``zero_offset`` values, keyed by servo ID (validated again),
    and the rest lengths of the design they were taken for (one per string; None: no design,
    the record is cleared); marked ``calibrated``."""
    if rest_length_mm is not None and len(rest_length_mm) != len(rig.strings):
        raise ValueError(f"{len(rest_length_mm)} rest lengths for {len(rig.strings)} strings")
    strings = tuple(
        dataclasses.replace(s, zero_offset=int(zero_offsets.get(s.servo_id, s.zero_offset)),
                            calibrated_rest_length_mm=None if rest_length_mm is None
                            else float(rest_length_mm[k]))
        for k, s in enumerate(rig.strings))
    return dataclasses.replace(rig, strings=strings, calibrated=True)


def _toml_value(value: Any) -> str:
    if isinstance(value, bool):
        return "true" if value else "false"
    if isinstance(value, int):
        return str(value)
    if isinstance(value, float):
        return repr(value)
    if isinstance(value, str):
        return '"' + value.replace("\\", "\\\\").replace('"', '\\"') + '"'
    if isinstance(value, (list, tuple)):
        return "[" + ", ".join(_toml_value(v) for v in value) + "]"
    raise TypeError(f"cannot write {value!r} to TOML")


def rig_to_toml(rig: Rig, header: str = "") -> str:
    """Serialize a rig back to TOML (``load_rig`` of the result gives an equal rig)."""
    lines = [f"# {line}" for line in header.splitlines()]
    lines.append(f"name = {_toml_value(rig.name)}")
    if rig.calibrated:
        lines.append("calibrated = true")
    lines.append("")
    lines.append("[bus]")
    for f in dataclasses.fields(BusConfig):
        lines.append(f"{f.name} = {_toml_value(getattr(rig.bus, f.name))}")
    lines.append("")
    lines.append("[servo]")
    table = rig.servo.table
    base_name = table.name if table.name in CONTROL_TABLES else "X-series"
    lines.append(f"table = {_toml_value(base_name)}")
    for name in ("operating_mode", "current_limit_ma", "velocity_limit_rpm", "shutdown", "return_delay_us"):
        lines.append(f"{name} = {_toml_value(getattr(rig.servo, name))}")
    base = CONTROL_TABLES[base_name]
    overrides = []
    for f in dataclasses.fields(ControlTable):
        if f.name in ("name", "eeprom_end", "multi_turn_range", "addr_model_number"):
            continue
        value = getattr(table, f.name)
        if value != getattr(base, f.name) and value is not None:
            key = f.name[5:] if f.name.startswith("addr_") else f.name
            overrides.append(f"{key} = {_toml_value(value)}")
    if overrides:
        lines.append("")
        lines.append("[servo.table_overrides]")
        lines.extend(overrides)
    lines.append("")
    lines.append("[motion]")
    for f in dataclasses.fields(MotionConfig):
        lines.append(f"{f.name} = {_toml_value(getattr(rig.motion, f.name))}")
    for s in rig.strings:
        lines.append("")
        lines.append("[[strings]]")
        for f in dataclasses.fields(StringServo):
            if getattr(s, f.name) is not None:  # TOML has no null: an unset record is left out
                lines.append(f"{f.name} = {_toml_value(getattr(s, f.name))}")
    return "\n".join(lines) + "\n"
