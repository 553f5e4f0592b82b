"""MAVLink 2 encoding and decoding with pymavlink (the ``common`` dialect).

pymavlink speaks MAVLink 1 unless ``MAVLINK20=1`` is set before it is imported; this
module sets it, so import MAVLink through here.

``Codec(sysid, compid)`` packs messages as one component (its own sequence numbers) and
``Parser`` turns arbitrary bytes into messages, counting what it had to drop: bad CRCs,
unknown message ids, garbage between frames.  Neither raises on bad input.
"""

from __future__ import annotations

import os

os.environ.setdefault("MAVLINK20", "1")

from pymavlink.dialects.v20 import common as mavlink  # noqa: E402

__all__ = ["mavlink", "Codec", "Parser", "PX4", "split_packets", "packet_header",
           "SigningError", "load_signing_key", "set_signing", "signing_key",
           "UNSIGNED_ALLOWED"]

# MAVLink 2 signing (https://mavlink.io/en/guide/message_signing.html), as PX4 does it:
# with a key set, unsigned messages are refused on every link except these.
UNSIGNED_ALLOWED = frozenset({mavlink.MAVLINK_MSG_ID_HEARTBEAT, mavlink.MAVLINK_MSG_ID_RADIO_STATUS,
                              mavlink.MAVLINK_MSG_ID_ADSB_VEHICLE, mavlink.MAVLINK_MSG_ID_COLLISION})
_SIGNING: dict = {"key": None}


class SigningError(ValueError):
    pass


def load_signing_key(path) -> bytes:
    """A 32-byte signing key from a file holding the raw 32 bytes or 64 hex characters."""
    from pathlib import Path

    try:
        data = Path(path).read_bytes()
    except OSError as e:
        raise SigningError(f"--signing-key {path}: cannot read it ({e.strerror})") from None
    if len(data) == 32:
        return data
    text = data.strip()
    if len(text) == 64:
        try:
            return bytes.fromhex(text.decode("ascii"))
        except (ValueError, UnicodeDecodeError):
            pass
    raise SigningError(f"--signing-key {path}: not a key (32 raw bytes or 64 hex characters)")


def set_signing(key: bytes | None) -> None:
    """Sign everything this process packs from now on and refuse unsigned input (but
    :data:`UNSIGNED_ALLOWED`) in every :class:`Parser` created after this call."""
    if key is not None and len(key) != 32:
        raise SigningError("a MAVLink signing key has 32 bytes")
    _SIGNING["key"] = key


def signing_key() -> bytes | None:
    return _SIGNING["key"]


def _now_10us() -> int:
    import time

    return int((time.time() - 1420070400) * 100000)  # 10 µs since 2015-01-01, as the spec


class Codec:
    """Packs messages as (sysid, compid)."""

    def __init__(self, sysid: int, compid: int):
        self.mav = mavlink.MAVLink(None, srcSystem=sysid, srcComponent=compid)
        key = _SIGNING["key"]
        if key is not None:
            self.mav.signing.secret_key = key
            self.mav.signing.sign_outgoing = True
            self.mav.signing.timestamp = _now_10us()

    def pack(self, msg) -> bytes:
        return msg.pack(self.mav)


class Parser:
    """Robust MAVLink 2 parser: ``feed(bytes) -> [messages]``; never raises."""

    def __init__(self):
        self.mav = mavlink.MAVLink(None)
        self.mav.robust_parsing = True
        self.received = 0
        self.bad = 0  # frames dropped: bad CRC, bad length, garbage, truncation
        self.unknown = 0  # frames with a message id this dialect does not know (dropped:
        #                   without its CRC_EXTRA the CRC cannot be checked)
        key = _SIGNING["key"]
        if key is not None:
            self.mav.signing.secret_key = key
            self.mav.signing.timestamp = _now_10us()
            self.mav.signing.allow_unsigned_callback = \
                lambda _mav, msg_id: msg_id in UNSIGNED_ALLOWED

    @property
    def rejected_unsigned(self) -> int:
        """Frames refused for a missing or bad signature (counted in ``bad`` too)."""
        return self.mav.signing.reject_count

    def feed(self, data: bytes) -> list:
        """Parse one datagram (a zenoh sample or a UDP packet): whole frames only, so the
        parse state starts fresh and garbage in one sample cannot eat the next."""
        out = []
        self.mav.buf = bytearray()
        self.mav.buf_index = 0
        try:
            msgs = self.mav.parse_buffer(bytes(data)) or []
        except Exception:  # pymavlink raises on some malformed input despite robust mode
            self.bad += 1
            self.mav.buf = bytearray()
            self.mav.buf_index = 0
            return out
        for m in msgs:
            t = m.get_type()
            if t == "BAD_DATA":
                self.bad += 1
            elif t.startswith("UNKNOWN_"):
                self.unknown += 1
            else:
                self.received += 1
                out.append(m)
        if len(self.mav.buf) - self.mav.buf_index > 0:
            self.bad += 1  # a truncated frame at the end of the datagram
        return out


class PX4:
    """PX4's custom_mode layout: main mode in bits 16-23, sub mode in bits 24-31."""

    MAIN_MANUAL, MAIN_ALTCTL, MAIN_POSCTL, MAIN_AUTO, MAIN_ACRO, MAIN_OFFBOARD, \
        MAIN_STABILIZED = 1, 2, 3, 4, 5, 6, 7
    AUTO_READY, AUTO_TAKEOFF, AUTO_LOITER, AUTO_MISSION, AUTO_RTL, AUTO_LAND = 1, 2, 3, 4, 5, 6

    @staticmethod
    def custom_mode(main: int, sub: int = 0) -> int:
        return (main << 16) | (sub << 24)

    @staticmethod
    def decode(custom_mode: int):
        return (custom_mode >> 16) & 0xFF, (custom_mode >> 24) & 0xFF


def packet_header(data: bytes):
    """(msgid, sysid, compid) of a MAVLink 2 (or 1) packet from its header alone, without a
    parse or a CRC check; (-1, 0, 0) if ``data`` does not start like one."""
    if len(data) >= 10 and data[0] == 0xFD:
        return data[7] | data[8] << 8 | data[9] << 16, data[5], data[6]
    if len(data) >= 6 and data[0] == 0xFE:
        return data[5], data[3], data[4]
    return -1, 0, 0


def split_packets(data: bytes) -> list[bytes]:
    """Cut a datagram holding whole MAVLink frames into one bytes object per frame, by the
    length fields alone (no CRC check: that is the parser's).  Whatever does not start a
    frame, or is cut short, comes back as one last chunk, for the parser to reject."""
    out, i, n = [], 0, len(data)
    while i < n:
        b = data[i]
        if b == 0xFD and i + 3 <= n:
            size = 12 + data[i + 1] + (13 if data[i + 2] & 0x01 else 0)
        elif b == 0xFE and i + 2 <= n:
            size = 8 + data[i + 1]
        else:
            size = 0
        if size == 0 or i + size > n:
            out.append(bytes(data[i:]))
            break
        out.append(bytes(data[i:i + size]))
        i += size
    return out


def add_signing_argument(ap) -> None:
    """``--signing-key FILE`` on a command line (every vtrack process takes it)."""
    ap.add_argument("--signing-key", metavar="FILE",
                    help="MAVLink 2 signing: sign what this process sends and refuse unsigned "
                         "input but HEARTBEAT, RADIO_STATUS, ADSB_VEHICLE, COLLISION (a file "
                         "of 32 raw bytes or 64 hex characters)")


def apply_signing_argument(path) -> str | None:
    """Turn signing on from ``--signing-key``; the error line, or None."""
    if not path:
        return None
    try:
        set_signing(load_signing_key(path))
    except SigningError as e:
        return str(e)
    return None
