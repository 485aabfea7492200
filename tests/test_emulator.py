"""The protocol 2.0 codec and the emulator, checked against dynamixel-sdk over a real pty."""

from __future__ import annotations

import time

import dynamixel_sdk as dxl
import pytest
import serial
from hypothesis import given, settings
from hypothesis import strategies as st

from characterdesign.hardware import protocol
from characterdesign.hardware.emulator import Emulator, EmulatorConfig, EmulatorProcess, Fault
from test_servo_support import LATENCY_TIMER_MS

SDK = dxl.Protocol2PacketHandler()


# --- codec vs the SDK ---------------------------------------------------------------------------

@given(st.binary(min_size=0, max_size=300))
def test_crc_matches_the_sdk(data):
    assert protocol.crc16(data) == SDK.updateCRC(0, list(data), len(data))


def test_crc_known_value():
    # ROBOTIS e-Manual example: ping to ID 1 is FF FF FD 00 01 03 00 01 19 4E
    assert protocol.build_packet(1, protocol.INST_PING) == bytes.fromhex("FFFFFD0001030001194E")


@settings(max_examples=300)
@given(st.lists(st.sampled_from([0x00, 0x01, 0xFD, 0xFF]), max_size=40), st.integers(0, 252))
def test_stuffing_matches_the_sdk(params, dxl_id):
    """Bytes from {00, 01, FD, FF} make FF FF FD sequences frequent."""
    ours = protocol.build_packet(dxl_id, protocol.INST_WRITE, bytes(params))
    length = len(params) + 3
    tx = [0] * (length + 7 + len(params) + 10)
    tx[4], tx[5], tx[6], tx[7] = dxl_id, length & 0xFF, length >> 8, protocol.INST_WRITE
    tx[8:8 + len(params)] = params
    tx = SDK.addStuffing(tx)
    total = (tx[5] | tx[6] << 8) + 7
    tx[0:4] = [0xFF, 0xFF, 0xFD, 0x00]
    crc = SDK.updateCRC(0, tx, total - 2)
    tx[total - 2], tx[total - 1] = crc & 0xFF, crc >> 8
    assert ours == bytes(tx[:total])
    # and our parser undoes it
    (pkt,) = protocol.PacketParser().feed(ours)
    assert pkt.params == bytes(params) and pkt.id == dxl_id


def test_parser_resyncs_after_garbage_and_flags_bad_crc():
    good = protocol.build_packet(3, protocol.INST_READ, bytes([132, 0, 4, 0]))
    bad = bytearray(good)
    bad[-1] ^= 0xFF
    parser = protocol.PacketParser()
    out = parser.feed(b"\x00\xff\x12" + bytes(bad) + b"\xff\xff" + good[:5])
    assert len(out) == 1 and isinstance(out[0], protocol.CorruptPacket) and out[0].id == 3
    out = parser.feed(good[5:])
    assert len(out) == 1 and out[0].instruction == protocol.INST_READ


def test_describe_errors():
    assert protocol.describe_hardware_error(0x24) == "overheating error, overload error"
    assert protocol.describe_status_error(0x87) == "access error, hardware alert"


# --- the emulator in-process (no pty): behaviour of the control table -------------------------------

def _roundtrip(emu: Emulator, packet: bytes):
    out = protocol.PacketParser().feed(emu.receive(packet))
    return out


def _write(emu, sid, addr, value, size):
    return _roundtrip(emu, protocol.build_packet(sid, protocol.INST_WRITE,
                                                 bytes([addr, 0]) + protocol.to_bytes(value, size)))


def test_emulator_moves_toward_goal_when_torque_is_on():
    t = [0.0]
    emu = Emulator(EmulatorConfig(servo_ids=(1,), positions=(1000,)), clock=lambda: t[0])
    assert _write(emu, 1, 116, 3000, 4)[0].params[0] == 0
    t[0] = 0.5
    emu.tick()
    assert emu.servos[1].get("present_position") == 1000  # torque off: no motion
    _write(emu, 1, 64, 1, 1)
    for k in range(1, 200):
        t[0] = 0.5 + k * 0.005
        emu.tick()
    pos = emu.servos[1].get("present_position")
    assert pos == 3000
    # velocity limited: 200 units * 0.229 rpm = 45.8 rpm = 3127 ticks/s -> 2000 ticks take > 0.6 s
    emu2 = Emulator(EmulatorConfig(servo_ids=(1,), positions=(1000,)), clock=lambda: t[0])
    t[0] = 0.0
    _write(emu2, 1, 116, 3000, 4)
    _write(emu2, 1, 64, 1, 1)
    for k in range(1, 41):
        t[0] = k * 0.005
        emu2.tick()
    moved = emu2.servos[1].get("present_position") - 1000
    assert 0.9 * 0.2 * 3127 < moved < 1.1 * 0.2 * 3127


def test_emulator_status_errors():
    emu = Emulator(EmulatorConfig(servo_ids=(1,)))
    assert _write(emu, 1, 132, 5, 4)[0].params[0] == protocol.ERR_ACCESS  # read-only
    assert _write(emu, 1, 11, 9, 1)[0].params[0] == protocol.ERR_DATA_RANGE  # no mode 9
    assert _write(emu, 1, 116, 5000, 4)[0].params[0] == protocol.ERR_DATA_LIMIT  # mode 3: above max limit
    assert _write(emu, 1, 11, 5, 1)[0].params[0] == 0
    assert _write(emu, 1, 116, 5000, 4)[0].params[0] == 0  # mode 5: multi-turn allowed
    assert _write(emu, 1, 102, 2000, 2)[0].params[0] == protocol.ERR_DATA_LIMIT  # above current limit
    assert _write(emu, 1, 64, 1, 1)[0].params[0] == 0
    assert _write(emu, 1, 38, 500, 2)[0].params[0] == protocol.ERR_ACCESS  # EEPROM locked with torque on
    assert _write(emu, 1, 117, 1, 1)[0].params[0] == protocol.ERR_ACCESS  # middle of a register
    assert _write(emu, 1, 116, 7, 2)[0].params[0] == protocol.ERR_DATA_LENGTH  # half a register
    out = _roundtrip(emu, protocol.build_packet(1, 0x77))
    assert out[0].params[0] == protocol.ERR_INSTRUCTION
    bad = bytearray(protocol.build_packet(1, protocol.INST_PING))
    bad[-2] ^= 1
    assert _roundtrip(emu, bytes(bad))[0].params[0] == protocol.ERR_CRC


def test_emulator_watchdog_stops_and_locks_goals():
    t = [0.0]
    emu = Emulator(EmulatorConfig(servo_ids=(1,), positions=(1000,)), clock=lambda: t[0])
    _write(emu, 1, 11, 5, 1)
    _write(emu, 1, 64, 1, 1)
    _write(emu, 1, 98, 5, 1)  # 100 ms
    _write(emu, 1, 116, 3000, 4)
    t[0] = 0.09
    emu.tick()
    assert not emu.servos[1].watchdog_error
    t[0] = 0.25
    emu.tick()
    s = emu.servos[1]
    assert s.watchdog_error and s.get("bus_watchdog") == -1
    assert s.get("goal_position") == s.get("present_position") < 3000  # stopped where it was
    stopped = s.get("present_position")
    # e-Manual (Bus Watchdog 98): goal values become read-only and a write gets a Data Range Error
    assert _write(emu, 1, 116, 3000, 4)[0].params[0] == protocol.ERR_DATA_RANGE
    assert _write(emu, 1, 102, 10, 2)[0].params[0] == protocol.ERR_DATA_RANGE
    t[0] = 0.5
    emu.tick()
    assert s.get("present_position") == stopped
    assert _write(emu, 1, 98, 0, 1)[0].params[0] == 0  # clears the error
    assert _write(emu, 1, 116, 3000, 4)[0].params[0] == 0


def test_emulator_watchdog_runs_only_with_torque_on():
    """e-Manual: the bus watchdog monitors the communication interval while Torque Enable is 1."""
    t = [0.0]
    emu = Emulator(EmulatorConfig(servo_ids=(1,), positions=(1000,)), clock=lambda: t[0])
    _write(emu, 1, 98, 5, 1)  # 100 ms, torque off
    t[0] = 1.0
    emu.tick()
    s = emu.servos[1]
    assert not s.watchdog_error and s.get("bus_watchdog") == 5
    assert _write(emu, 1, 116, 1500, 4)[0].params[0] == 0  # goals still accepted
    _write(emu, 1, 64, 1, 1)  # torque on at t = 1.0
    t[0] = 1.09
    emu.tick()
    assert not s.watchdog_error
    t[0] = 1.2
    emu.tick()
    assert s.watchdog_error and s.get("bus_watchdog") == -1


def test_lose_fault_also_drops_broadcasts():
    """A lost instruction never arrives, broadcast or not: servo 2 keeps its torque."""
    emu = Emulator(EmulatorConfig(servo_ids=(1, 2, 3)))
    for sid in (1, 2, 3):
        _write(emu, sid, 64, 1, 1)
    emu.add_fault(Fault("lose", servo_id=2))
    torque_off = protocol.build_packet(protocol.BROADCAST_ID, protocol.INST_WRITE, bytes([64, 0, 0]))
    assert emu.receive(torque_off) == b""  # no status packets for a broadcast
    assert [emu.servos[sid].get("torque_enable") for sid in (1, 2, 3)] == [0, 1, 0]
    out = protocol.PacketParser().feed(emu.receive(protocol.build_packet(protocol.BROADCAST_ID, protocol.INST_PING)))
    assert sorted(p.id for p in out) == [1, 3]
    assert emu.lost == 2


def test_emulator_hardware_error_alert_shutdown_and_reboot():
    emu = Emulator(EmulatorConfig(servo_ids=(1, 2)))
    _write(emu, 1, 64, 1, 1)
    emu.add_fault(Fault("hardware_error", servo_id=1, bits=0x20))
    s = emu.servos[1]
    assert s.get("torque_enable") == 0  # overload is in the default shutdown mask
    (reply,) = _roundtrip(emu, protocol.build_packet(1, protocol.INST_READ, bytes([70, 0, 1, 0])))
    assert reply.params[0] == protocol.ERRBIT_ALERT and reply.params[1] == 0x20
    (reply,) = _write(emu, 1, 64, 1, 1)
    assert reply.params[0] & protocol.ERRBIT_ALERT and s.get("torque_enable") == 0  # stays off
    (other,) = _roundtrip(emu, protocol.build_packet(2, protocol.INST_PING))
    assert other.params[0] == 0
    _roundtrip(emu, protocol.build_packet(1, protocol.INST_REBOOT))
    assert s.get("hardware_error_status") == 0
    assert _write(emu, 1, 64, 1, 1)[0].params[0] == 0 and s.get("torque_enable") == 1


def test_hardware_error_after_goal_writes():
    emu = Emulator(EmulatorConfig(servo_ids=(1,), faults=(Fault("hardware_error", servo_id=1, bits=0x04,
                                                                after_goal_writes=3),)))
    for k in range(2):
        _write(emu, 1, 116, 2000 + k, 4)
    assert emu.servos[1].get("hardware_error_status") == 0
    _write(emu, 1, 116, 2100, 4)
    assert emu.servos[1].get("hardware_error_status") == 0x04


# --- over a pseudo-terminal with the real SDK ----------------------------------------------------------

@pytest.fixture(scope="module")
def bus():
    emu = EmulatorProcess(EmulatorConfig(servo_ids=(1, 2, 3), positions=(1000, 2000, 3000))).start()
    dxl.port_handler.LATENCY_TIMER = LATENCY_TIMER_MS  # see test_servo_support
    port = dxl.PortHandler(emu.port)
    assert port.setBaudRate(1000000)
    ph = dxl.PacketHandler(2.0)
    yield emu, port, ph
    port.closePort()
    emu.stop()


@pytest.fixture
def fresh(bus):
    emu, port, ph = bus
    emu.clear_faults()
    emu.clear_logs()
    return bus


def test_sdk_ping_read_write(fresh):
    emu, port, ph = fresh
    assert ph.ping(port, 2) == (1020, dxl.COMM_SUCCESS, 0)
    assert ph.read4ByteTxRx(port, 3, 132) == (3000, dxl.COMM_SUCCESS, 0)
    assert ph.write4ByteTxRx(port, 1, 108, 77) == (dxl.COMM_SUCCESS, 0)
    assert emu.read(1, "profile_acceleration") == 77
    assert ph.ping(port, 9)[1] == dxl.COMM_RX_TIMEOUT  # absent servo: no reply
    found, comm = ph.broadcastPing(port)
    assert comm == dxl.COMM_SUCCESS and sorted(found) == [1, 2, 3] and found[2][0] == 1020


def test_sdk_eeprom_locked_while_torque_on(fresh):
    emu, port, ph = fresh
    assert ph.write1ByteTxRx(port, 2, 64, 1) == (dxl.COMM_SUCCESS, 0)
    assert ph.write1ByteTxRx(port, 2, 11, 5) == (dxl.COMM_SUCCESS, protocol.ERR_ACCESS)
    assert emu.read(2, "operating_mode") == 3
    assert ph.write1ByteTxRx(port, 2, 64, 0) == (dxl.COMM_SUCCESS, 0)
    assert ph.write1ByteTxRx(port, 2, 11, 5) == (dxl.COMM_SUCCESS, 0)
    assert emu.read(2, "operating_mode") == 5


def test_byte_stuffing_through_the_wire(fresh):
    """-131073 is FF FF FD FF little-endian: the write and the read-back both need stuffing."""
    emu, port, ph = fresh
    assert ph.write1ByteTxRx(port, 1, 11, 4) == (dxl.COMM_SUCCESS, 0)  # extended position: negatives allowed
    value = -131073
    assert protocol.to_bytes(value, 4) == b"\xff\xff\xfd\xff"
    assert ph.write4ByteTxRx(port, 1, 116, value & 0xFFFFFFFF) == (dxl.COMM_SUCCESS, 0)
    assert emu.read(1, "goal_position") == value
    data, comm, err = ph.read4ByteTxRx(port, 1, 116)
    assert comm == dxl.COMM_SUCCESS and protocol.from_bytes(protocol.to_bytes(data, 4), True) == value
    ph.write1ByteTxRx(port, 1, 11, 3)
    ph.write4ByteTxRx(port, 1, 116, 1000)


def test_sdk_sync_write_and_sync_read(fresh):
    emu, port, ph = fresh
    for sid in (1, 2, 3):
        ph.write1ByteTxRx(port, sid, 64, 0)
        ph.write1ByteTxRx(port, sid, 11, 5)
    w = dxl.GroupSyncWrite(port, ph, 116, 4)
    for sid, goal in ((1, 1100), (2, 2100), (3, 3100)):
        w.addParam(sid, list(protocol.to_bytes(goal, 4)))
    assert w.txPacket() == dxl.COMM_SUCCESS
    time.sleep(0.05)
    assert [emu.read(sid, "goal_position") for sid in (1, 2, 3)] == [1100, 2100, 3100]
    log = emu.goal_log()
    assert [(e["id"], e["value"], e["instruction"]) for e in log] == [
        (1, 1100, "sync write"), (2, 2100, "sync write"), (3, 3100, "sync write")]
    r = dxl.GroupSyncRead(port, ph, 126, 10)
    for sid in (1, 2, 3):
        r.addParam(sid)
    assert r.txRxPacket() == dxl.COMM_SUCCESS
    assert [r.getData(sid, 132, 4) for sid in (1, 2, 3)] == [1000, 2000, 3000]  # torque off: no motion
    for sid, goal in ((1, 1000), (2, 2000), (3, 3000)):
        ph.write4ByteTxRx(port, sid, 116, goal)


def test_sdk_sees_injected_faults(fresh):
    emu, port, ph = fresh
    emu.inject(kind="drop", servo_id=2, count=1)
    assert ph.ping(port, 2)[1] == dxl.COMM_RX_TIMEOUT
    assert ph.ping(port, 2)[1] == dxl.COMM_SUCCESS  # count=1: only one dropped
    emu.inject(kind="corrupt", servo_id=3, count=1, instruction="read")
    assert ph.ping(port, 3)[1] == dxl.COMM_SUCCESS  # other instructions untouched
    assert ph.read4ByteTxRx(port, 3, 132)[1] == dxl.COMM_RX_CORRUPT
    assert ph.read4ByteTxRx(port, 3, 132)[1] == dxl.COMM_SUCCESS
    stats = emu.stats()
    assert stats["dropped"] == 1 and stats["corrupted"] == 1


def test_corrupt_instruction_gets_a_crc_error_reply(fresh):
    emu, port, ph = fresh
    packet = bytearray(protocol.build_packet(1, protocol.INST_PING))
    packet[-1] ^= 0x33
    with serial.Serial(emu.port, 1000000, timeout=0.5) as s:
        s.write(packet)
        reply = protocol.PacketParser().feed(s.read(11))
    assert reply[0].id == 1 and reply[0].params[0] == protocol.ERR_CRC
    assert emu.stats()["crc_errors"] == 1


def test_sdk_hardware_alert_bit(fresh):
    emu, port, ph = fresh
    emu.inject(kind="hardware_error", servo_id=3, bits=0x20)
    value, comm, err = ph.read1ByteTxRx(port, 3, 70)
    assert comm == dxl.COMM_SUCCESS and err & 0x80 and value == 0x20
    assert ph.reboot(port, 3) == (dxl.COMM_SUCCESS, 0x80)  # status is sent before the reboot clears it
    assert ph.read1ByteTxRx(port, 3, 70) == (0, dxl.COMM_SUCCESS, 0)


def test_emulator_process_reports_bad_config():
    with pytest.raises(ValueError, match="positions"):
        EmulatorProcess(EmulatorConfig(servo_ids=(1, 2), positions=(1,)))
    with pytest.raises(ValueError, match="fault kind"):
        Fault("explode")
