"""A simulated Dynamixel X-series servo on a pseudo-terminal, for driver tests without hardware.

The servo speaks Protocol 2.0 (PING, READ, WRITE) on the master side of a pty; the driver under
test opens the slave path (`SimulatedServo.port`) with the real Dynamixel SDK and pyserial, so the
whole stack down to the bytes on the wire is exercised. The packet parser is written here from the
protocol spec; only the CRC table is borrowed from the SDK.

The motor moves towards Goal Position at Profile Velocity (0.229 rev/min units; 0 means the
Velocity Limit) in real time, without modelling acceleration. Test controls: `stall_at`,
`go_silent`, `inject_hardware_error`, and the constructor's `model_number`.

    with SimulatedServo() as servo:
        table = DynamixelTurntable(DynamixelConfig(port=servo.port))
"""

from __future__ import annotations

import os
import select
import struct
import threading
import time
import tty
from types import TracebackType

from dynamixel_sdk.protocol2_packet_handler import Protocol2PacketHandler

from enroll.devices.dynamixel import control_table as ct

HEADER = b"\xff\xff\xfd\x00"
BROADCAST_ID = 0xFE
INST_PING, INST_READ, INST_WRITE, INST_STATUS = 0x01, 0x02, 0x03, 0x55
ERR_INSTRUCTION, ERR_CRC, ERR_DATA_RANGE, ERR_DATA_LENGTH, ERR_ACCESS = 2, 3, 4, 5, 7
VALID_OPERATING_MODES = {0, 1, 3, 4, 5, 16}

# Registers the host may not write (read-only in the e-Manual).
_READ_ONLY = set(range(0, 7)) | {ct.HARDWARE_ERROR_STATUS.address} | set(range(120, ct.TABLE_SIZE))

_crc = Protocol2PacketHandler().updateCRC


def crc16(data: bytes) -> int:
    return _crc(0, data, len(data))


def stuff(body: bytes) -> bytes:
    """Byte stuffing: after every FF FF FD inside the packet body insert an extra FD."""
    out = bytearray()
    for i, b in enumerate(body):
        out.append(b)
        if b == 0xFD and i >= 2 and body[i - 1] == 0xFF and body[i - 2] == 0xFF:
            out.append(0xFD)
    return bytes(out)


def unstuff(body: bytes) -> bytes:
    """Undo `stuff`: FF FF FD FD -> FF FF FD."""
    out = bytearray()
    i = 0
    while i < len(body):
        out.append(body[i])
        if (
            body[i] == 0xFD
            and i >= 2
            and body[i - 1] == 0xFF
            and body[i - 2] == 0xFF
            and i + 1 < len(body)
            and body[i + 1] == 0xFD
        ):
            i += 1  # drop the stuffed FD
        i += 1
    return bytes(out)


def build_packet(servo_id: int, body: bytes) -> bytes:
    """A Protocol 2.0 packet: header, id, length, stuffed body (from the instruction), CRC."""
    stuffed = stuff(body)
    head = HEADER + bytes([servo_id]) + struct.pack("<H", len(stuffed) + 2)
    packet = head + stuffed
    return packet + struct.pack("<H", crc16(packet))


class SimulatedServo:
    """One simulated XM430-W350 (by default) behind a pty; a context manager, or start()/stop()."""

    def __init__(
        self,
        servo_id: int = 1,
        model_number: int = 1020,
        firmware: int = 46,
        position_ticks: int = 0,
        velocity_limit: int = 1023,
        drive_mode: int = 0,
    ) -> None:
        self.servo_id = servo_id
        self._master, self._slave = os.openpty()
        tty.setraw(self._slave)
        self.port = os.ttyname(self._slave)

        self._lock = threading.Lock()
        self._table = bytearray(ct.TABLE_SIZE)
        self._set(ct.MODEL_NUMBER, model_number)
        self._set(ct.FIRMWARE_VERSION, firmware)
        self._set(ct.ID, servo_id)
        self._set(ct.BAUD_RATE, 1)  # 57600
        self._set(ct.DRIVE_MODE, drive_mode)
        self._set(ct.OPERATING_MODE, ct.OPERATING_MODE_POSITION)  # factory default
        self._set(ct.VELOCITY_LIMIT, velocity_limit)
        self._position = float(position_ticks)
        self._set(ct.GOAL_POSITION, position_ticks)
        self._last_update = time.monotonic()

        self._stall_ticks: int | None = None
        self._error_at: tuple[int, int] | None = None  # (ticks, bits)
        self._silent_from: float | None = None
        self._stray_replies = 0
        self.writes: list[tuple[int, int]] = []  # (address, value) of every accepted WRITE
        self.packets_received = 0

        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._serve, name="servo-sim", daemon=True)
        self._started = False
        self._closed = False

    # -- lifecycle --------------------------------------------------------------------------

    def start(self) -> SimulatedServo:
        self._thread.start()
        self._started = True
        return self

    def stop(self) -> None:
        """Stop the thread and close both ends of the pty; idempotent."""
        if self._closed:
            return
        self._closed = True
        self._stop.set()
        if self._started:
            self._thread.join(timeout=5.0)
            if self._thread.is_alive():
                raise RuntimeError("servo simulator thread did not stop")
        os.close(self._master)
        os.close(self._slave)

    @property
    def running(self) -> bool:
        return self._thread.is_alive()

    def __enter__(self) -> SimulatedServo:
        return self.start()

    def __exit__(
        self,
        exc_type: type[BaseException] | None,
        exc: BaseException | None,
        tb: TracebackType | None,
    ) -> None:
        self.stop()

    # -- test controls ------------------------------------------------------------------------

    def stall_at(self, ticks: int | None) -> None:
        """The motor cannot pass `ticks` (an obstruction); Moving stays 1. None lifts it."""
        with self._lock:
            self._advance()
            self._stall_ticks = ticks

    def go_silent(self, after_s: float = 0.0) -> None:
        """Stop answering packets `after_s` seconds from now (a cut bus or dead power)."""
        with self._lock:
            self._silent_from = time.monotonic() + after_s

    def speak_again(self) -> None:
        with self._lock:
            self._silent_from = None

    def send_stray_replies(self, count: int = 1) -> None:
        """Precede each of the next `count` replies with an empty status packet.

        That is what the host sees when a reply to an earlier packet arrives late.
        """
        with self._lock:
            self._stray_replies = count

    def inject_hardware_error(self, bits: int, at_ticks: int | None = None) -> None:
        """Raise Hardware Error Status `bits` now, or when the motor passes `at_ticks`.

        As on the real servo, the fault switches torque off and flags every status packet.
        """
        with self._lock:
            self._advance()
            if at_ticks is None:
                self._fault(bits)
            else:
                self._error_at = (at_ticks, bits)

    # -- state for assertions ---------------------------------------------------------------

    @property
    def position_ticks(self) -> int:
        with self._lock:
            self._advance()
            return round(self._position)

    @property
    def torque_enabled(self) -> bool:
        with self._lock:
            return bool(self._get(ct.TORQUE_ENABLE))

    @property
    def operating_mode(self) -> int:
        with self._lock:
            return self._get(ct.OPERATING_MODE)

    @property
    def goal_ticks(self) -> int:
        with self._lock:
            return ct.to_signed32(self._get(ct.GOAL_POSITION))

    def register(self, item: ct.Item) -> int:
        with self._lock:
            self._advance()
            return self._get(item)

    # -- control table ------------------------------------------------------------------------

    def _get(self, item: ct.Item) -> int:
        return int.from_bytes(self._table[item.address : item.address + item.size], "little")

    def _set(self, item: ct.Item, value: int) -> None:
        mask = (1 << (8 * item.size)) - 1
        self._table[item.address : item.address + item.size] = (value & mask).to_bytes(
            item.size, "little"
        )

    def _fault(self, bits: int) -> None:
        self._set(ct.HARDWARE_ERROR_STATUS, bits)
        self._set(ct.TORQUE_ENABLE, 0)

    def _speed_ticks_per_s(self) -> float:
        units = self._get(ct.PROFILE_VELOCITY) or self._get(ct.VELOCITY_LIMIT)
        return ct.velocity_units_to_ticks_per_s(units)

    def _advance(self) -> None:
        """Move the motor for the real time elapsed since the last call (caller holds the lock)."""
        now = time.monotonic()
        dt, self._last_update = now - self._last_update, now
        goal = ct.to_signed32(self._get(ct.GOAL_POSITION))
        running = self._get(ct.TORQUE_ENABLE) == 1
        velocity = 0.0
        if running and self._position != goal:
            target = float(goal)
            if self._stall_ticks is not None and _between(self._stall_ticks, self._position, goal):
                target = float(self._stall_ticks)
            if self._error_at is not None and _between(self._error_at[0], self._position, goal):
                fault_at = float(self._error_at[0])
                target = min(target, fault_at, key=lambda t: abs(t - self._position))
            step = self._speed_ticks_per_s() * dt
            delta = target - self._position
            if abs(delta) <= step:
                self._position = target
            else:
                self._position += step if delta > 0 else -step
            velocity = self._speed_ticks_per_s() * (1 if delta > 0 else -1) if delta else 0.0
            if self._error_at is not None and round(self._position) == self._error_at[0]:
                self._fault(self._error_at[1])
                self._error_at = None
                running = False
                velocity = 0.0
        self._set(ct.MOVING, int(running and abs(goal - self._position) >= 0.5))
        self._set(ct.PRESENT_POSITION, round(self._position))
        self._set(ct.PRESENT_VELOCITY, round(velocity / ct.velocity_units_to_ticks_per_s(1.0)))

    # -- wire ---------------------------------------------------------------------------------

    def _serve(self) -> None:
        buf = bytearray()
        while not self._stop.is_set():
            ready, _, _ = select.select([self._master], [], [], 0.02)
            if not ready:
                continue
            try:
                chunk = os.read(self._master, 4096)
            except OSError:  # EIO while no slave is open; keep listening
                time.sleep(0.01)
                continue
            buf.extend(chunk)
            for packet_id, body, crc_ok in _split_packets(buf):
                reply = self._handle(packet_id, body, crc_ok)
                if reply is not None:
                    with self._lock:
                        if self._stray_replies > 0:
                            self._stray_replies -= 1
                            reply = self._status(0) + reply
                    os.write(self._master, reply)

    def _handle(self, packet_id: int, body: bytes, crc_ok: bool) -> bytes | None:
        with self._lock:
            self.packets_received += 1
            if self._silent_from is not None and time.monotonic() >= self._silent_from:
                return None
            if packet_id not in (self.servo_id, BROADCAST_ID):
                return None
            self._advance()
            if not crc_ok:
                return self._status(ERR_CRC)
            instruction, params = body[0], body[1:]
            if instruction == INST_PING:
                model = self._get(ct.MODEL_NUMBER)
                return self._status(0, struct.pack("<HB", model, self._get(ct.FIRMWARE_VERSION)))
            if packet_id == BROADCAST_ID:
                return None  # only PING is answered on broadcast
            if instruction == INST_READ:
                if len(params) != 4:
                    return self._status(ERR_DATA_LENGTH)
                address, length = struct.unpack("<HH", params)
                if address + length > ct.TABLE_SIZE:
                    return self._status(ERR_ACCESS)
                return self._status(0, bytes(self._table[address : address + length]))
            if instruction == INST_WRITE:
                if len(params) < 3:
                    return self._status(ERR_DATA_LENGTH)
                address = params[0] | params[1] << 8
                return self._status(self._write(address, bytes(params[2:])))
            return self._status(ERR_INSTRUCTION)

    def _write(self, address: int, data: bytes) -> int:
        """Apply a WRITE; returns the protocol error number (0 = accepted)."""
        end = address + len(data)
        if end > ct.TABLE_SIZE or any(a in _READ_ONLY for a in range(address, end)):
            return ERR_ACCESS
        torque_on = self._get(ct.TORQUE_ENABLE) == 1
        if address < ct.EEPROM_END and torque_on:
            return ERR_ACCESS  # EEPROM is locked while torque is on
        value = int.from_bytes(data, "little")
        if address == ct.OPERATING_MODE.address and data[0] not in VALID_OPERATING_MODES:
            return ERR_DATA_RANGE
        if address == ct.TORQUE_ENABLE.address:
            if data[0] > 1:
                return ERR_DATA_RANGE
            if data[0] == 1 and self._get(ct.HARDWARE_ERROR_STATUS):
                return 0  # refused silently; the alert bit tells the host why
        if address == ct.GOAL_POSITION.address and len(data) == 4:
            goal = ct.to_signed32(value)
            if self._get(ct.OPERATING_MODE) == ct.OPERATING_MODE_EXTENDED_POSITION:
                if abs(goal) > ct.EXTENDED_GOAL_LIMIT:
                    return ERR_DATA_RANGE
            elif not 0 <= goal < ct.TICKS_PER_REV:
                return ERR_DATA_RANGE
        if address == ct.TORQUE_ENABLE.address and data[0] == 1 and not torque_on:
            # Torque on latches the present position as the goal, as the real servo does.
            self._set(ct.GOAL_POSITION, round(self._position))
        self._table[address:end] = data
        self.writes.append((address, value))
        return 0

    def _status(self, error: int, params: bytes = b"") -> bytes:
        if self._get(ct.HARDWARE_ERROR_STATUS):
            error |= ct.ERRBIT_ALERT
        return build_packet(self.servo_id, bytes([INST_STATUS, error]) + params)


def _between(x: float, a: float, b: float) -> bool:
    return min(a, b) <= x <= max(a, b)


def _split_packets(buf: bytearray) -> list[tuple[int, bytes, bool]]:
    """Take every complete instruction packet off the front of `buf`.

    Returns (id, unstuffed body from the instruction byte on, CRC valid) per packet; garbage
    before a header is dropped, an incomplete packet stays in `buf`.
    """
    packets = []
    while True:
        start = buf.find(HEADER)
        if start < 0:
            del buf[: max(0, len(buf) - 3)]  # keep a possible partial header
            return packets
        del buf[:start]
        if len(buf) < 7:
            return packets
        length = buf[5] | buf[6] << 8
        total = 7 + length
        if length < 3:
            del buf[:4]
            continue
        if len(buf) < total:
            return packets
        raw = bytes(buf[:total])
        del buf[:total]
        crc_ok = crc16(raw[:-2]) == struct.unpack("<H", raw[-2:])[0]
        packets.append((raw[4], unstuff(raw[7:-2]), crc_ok))
