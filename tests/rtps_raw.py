"""A minimal RTPS participant written from the RTPS 2.3 wire format, with
one reliable reader per topic that a well-behaved DDS reader would never
be: it matches our nodes' writers through ordinary discovery (SPDP, then
SEDP subscriptions), receives their DATA and HEARTBEATs, and then

- `silent`: never acknowledges anything (a reader whose process hangs, a
  subscriber behind a dead link), or
- `nack`: answers every HEARTBEAT with an ACKNACK that acknowledges nothing
  and asks for sequence numbers 1..256 again (a reader that keeps asking
  for samples the writer no longer holds).

Loopback only: it announces and listens on 127.0.0.1 and the loopback
multicast route of the test's network namespace. Used by
tests/test_load.py.
"""

from __future__ import annotations

import os
import selectors
import socket
import struct
import threading
import time
from dataclasses import dataclass, field

SPDP_GROUP = "239.255.0.1"
VENDOR = b"\x01\xee"  # not a registered vendor: nobody special-cases it
PROTOCOL = b"RTPS\x02\x03" + VENDOR

# Submessage ids.
ACKNACK, HEARTBEAT, INFO_DST, INFO_TS, DATA, DATA_FRAG, GAP = 0x06, 0x07, 0x0E, 0x09, 0x15, 0x16, 0x08
# Built-in entity ids.
SPDP_WRITER, SPDP_READER = b"\x00\x01\x00\xc2", b"\x00\x01\x00\xc7"
SEDP_SUB_WRITER, SEDP_SUB_READER = b"\x00\x00\x04\xc2", b"\x00\x00\x04\xc7"
# Parameter ids.
PID_SENTINEL, PID_PARTICIPANT_LEASE_DURATION, PID_TOPIC_NAME, PID_TYPE_NAME = 0x0001, 0x0002, 0x0005, 0x0007
PID_DOMAIN_ID, PID_PROTOCOL_VERSION, PID_VENDOR_ID, PID_RELIABILITY = 0x000F, 0x0015, 0x0016, 0x001A
PID_DURABILITY, PID_UNICAST_LOCATOR, PID_DEFAULT_UNICAST_LOCATOR = 0x001D, 0x002F, 0x0031
PID_METATRAFFIC_UNICAST_LOCATOR, PID_HISTORY, PID_PARTICIPANT_GUID = 0x0032, 0x0040, 0x0050
PID_BUILTIN_ENDPOINT_SET, PID_ENDPOINT_GUID = 0x0058, 0x005A
# Our participant announces and detects participants and announces
# subscriptions (1 << 4). rustdds 0.15 takes a participant's subscriptions
# announcer for granted only with the publications announcer bit (1 << 2) set
# too (its STANDARD_BUILTIN_WRITERS_INIT_LIST), which every other DDS sets.
BUILTIN_ENDPOINTS = (1 << 0) | (1 << 1) | (1 << 2) | (1 << 4)
RELIABLE, VOLATILE, KEEP_LAST = 2, 0, 0
USER_READER_NO_KEY = 0x07


def spdp_port(domain: int) -> int:
    return 7400 + 250 * domain


def dds_topic(ros_topic: str) -> str:
    """`/lkmrl/observation` → `rt/lkmrl/observation`."""
    return "rt" + ros_topic


def dds_type(ros_type: str) -> str:
    """`lkmrl_msgs/msg/Observation` → `lkmrl_msgs::msg::dds_::Observation_`."""
    pkg, kind, name = ros_type.split("/")
    return f"{pkg}::{kind}::dds_::{name}_"


def _param(pid: int, value: bytes) -> bytes:
    value += b"\x00" * (-len(value) % 4)
    return struct.pack("<HH", pid, len(value)) + value


def _string(s: str) -> bytes:
    raw = s.encode() + b"\x00"
    return struct.pack("<I", len(raw)) + raw


def _locator(port: int) -> bytes:
    return struct.pack("<iI", 1, port) + b"\x00" * 12 + socket.inet_aton("127.0.0.1")


def _submessage(sub_id: int, flags: int, body: bytes) -> bytes:
    return struct.pack("<BBH", sub_id, flags | 0x01, len(body)) + body


def _data(reader: bytes, writer: bytes, sn: int, params: bytes) -> bytes:
    payload = b"\x00\x03\x00\x00" + params + _param(PID_SENTINEL, b"")[:4]  # PL_CDR_LE
    body = struct.pack("<HH", 0, 16) + reader + writer + struct.pack("<iI", sn >> 32, sn & 0xFFFFFFFF) + payload
    return _submessage(DATA, 0x04, body)


def _parameters(payload: bytes) -> dict[int, list[bytes]]:
    """A PL_CDR_LE parameter list (the first value per id first)."""
    out: dict[int, list[bytes]] = {}
    if payload[:2] != b"\x00\x03":
        return out
    i = 4
    while i + 4 <= len(payload):
        pid, length = struct.unpack_from("<HH", payload, i)
        if pid == PID_SENTINEL:
            break
        out.setdefault(pid & 0x3FFF, []).append(payload[i + 4:i + 4 + length])
        i += 4 + length
    return out


def _submessages(datagram: bytes):
    """(id, flags, body) of each submessage of a little- or big-endian message."""
    if len(datagram) < 20 or datagram[:4] != b"RTPS":
        return
    i = 20
    while i + 4 <= len(datagram):
        sub_id, flags = datagram[i], datagram[i + 1]
        length = struct.unpack_from("<H" if flags & 1 else ">H", datagram, i + 2)[0]
        body = datagram[i + 4:i + 4 + length] if length else datagram[i + 4:]
        yield sub_id, flags, body
        if length == 0:
            break
        i += 4 + length


@dataclass
class TopicStats:
    """What one raw reader heard: DATA / DATA_FRAG submessages, HEARTBEATs,
    ACKNACKs it sent, and the highest sequence number each writer announced."""

    data: int = 0
    heartbeats: int = 0
    acknacks_sent: int = 0
    last_sn: dict[bytes, int] = field(default_factory=dict)


class RawReader:
    """One participant on `domain`, a reader per `(dds_topic, dds_type)` (each
    with a UDP port of its own, so every datagram names its topic), in
    `mode` `silent` or `nack`. Runs a thread until `close()`."""

    def __init__(self, domain: int, topics: list[tuple[str, str]], mode: str):
        assert mode in ("silent", "nack"), mode
        self.domain, self.mode = domain, mode
        self.prefix = os.urandom(12)
        self.lock = threading.Lock()
        self.stats = {t: TopicStats() for t, _ in topics}
        self.participants: dict[bytes, tuple[str, int]] = {}  # prefix -> default unicast (ip, port)
        self.metatraffic: dict[bytes, tuple[str, int]] = {}
        self._sel = selectors.DefaultSelector()
        self._meta = self._udp()
        self._sel.register(self._meta, selectors.EVENT_READ, None)
        self._spdp = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        self._spdp.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)
        self._spdp.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEPORT, 1)
        self._spdp.bind(("", spdp_port(domain)))
        self._spdp.setsockopt(socket.IPPROTO_IP, socket.IP_ADD_MEMBERSHIP,
                              socket.inet_aton(SPDP_GROUP) + socket.inet_aton("127.0.0.1"))
        self._sel.register(self._spdp, selectors.EVENT_READ, None)
        self._send = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        self._send.setsockopt(socket.IPPROTO_IP, socket.IP_MULTICAST_IF, socket.inet_aton("127.0.0.1"))
        self._send.setsockopt(socket.IPPROTO_IP, socket.IP_MULTICAST_LOOP, 1)
        self.readers = []  # (entity id, topic, type, socket)
        for k, (topic, type_name) in enumerate(topics):
            entity = struct.pack(">I", k + 1)[1:] + bytes([USER_READER_NO_KEY])
            s = self._udp()
            self._sel.register(s, selectors.EVENT_READ, topic)
            self.readers.append((entity, topic, type_name, s))
        self._acknack_count = 0
        self._wake_announce = False
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._run, daemon=True)
        self._thread.start()

    @staticmethod
    def _udp() -> socket.socket:
        s = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        s.setsockopt(socket.SOL_SOCKET, socket.SO_RCVBUF, 4 << 20)
        s.bind(("127.0.0.1", 0))
        return s

    def _header(self) -> bytes:
        return PROTOCOL + self.prefix

    # ------------------------------------------------------------ discovery

    def _spdp_data(self) -> bytes:
        meta_port = self._meta.getsockname()[1]
        params = b"".join([
            _param(PID_PROTOCOL_VERSION, b"\x02\x03"),
            _param(PID_VENDOR_ID, VENDOR),
            _param(PID_DOMAIN_ID, struct.pack("<I", self.domain)),
            _param(PID_PARTICIPANT_GUID, self.prefix + b"\x00\x00\x01\xc1"),
            _param(PID_METATRAFFIC_UNICAST_LOCATOR, _locator(meta_port)),
            _param(PID_DEFAULT_UNICAST_LOCATOR, _locator(meta_port)),
            _param(PID_BUILTIN_ENDPOINT_SET, struct.pack("<I", BUILTIN_ENDPOINTS)),
            _param(PID_PARTICIPANT_LEASE_DURATION, struct.pack("<iI", 60, 0)),
        ])
        return self._header() + _data(SPDP_READER, SPDP_WRITER, 1, params)

    def _sedp_data(self, sn: int, entity: bytes, topic: str, type_name: str, port: int) -> bytes:
        params = b"".join([
            _param(PID_ENDPOINT_GUID, self.prefix + entity),
            _param(PID_PARTICIPANT_GUID, self.prefix + b"\x00\x00\x01\xc1"),
            _param(PID_TOPIC_NAME, _string(topic)),
            _param(PID_TYPE_NAME, _string(type_name)),
            _param(PID_RELIABILITY, struct.pack("<IiI", RELIABLE, 0, 100_000_000)),
            _param(PID_DURABILITY, struct.pack("<I", VOLATILE)),
            _param(PID_HISTORY, struct.pack("<Ii", KEEP_LAST, 10)),
            _param(PID_UNICAST_LOCATOR, _locator(port)),
        ])
        return self._header() + _data(SEDP_SUB_READER, SEDP_SUB_WRITER, sn, params)

    def _announce(self) -> None:
        self._send.sendto(self._spdp_data(), (SPDP_GROUP, spdp_port(self.domain)))
        with self.lock:
            targets = list(self.metatraffic.values())
        sedp = [self._sedp_data(sn, e, t, ty, s.getsockname()[1])
                for sn, (e, t, ty, s) in enumerate(self.readers, start=1)]
        for addr in targets:
            for d in sedp:
                self._send.sendto(d, addr)

    def _on_spdp(self, datagram: bytes) -> None:
        prefix = datagram[8:20]
        if prefix == self.prefix:
            return
        for sub_id, _flags, body in _submessages(datagram):
            if sub_id != DATA or body[8:12] != SPDP_WRITER:
                continue
            to_inline = struct.unpack_from("<H", body, 2)[0]
            params = _parameters(body[4 + to_inline:])

            def locator(pid):
                for v in params.get(pid, []):
                    kind, port = struct.unpack_from("<iI", v)
                    if kind == 1:
                        return socket.inet_ntoa(v[20:24]), port
                return None

            default, meta = locator(PID_DEFAULT_UNICAST_LOCATOR), locator(PID_METATRAFFIC_UNICAST_LOCATOR)
            with self.lock:
                if default:
                    self.participants[prefix] = default
                if meta and prefix not in self.metatraffic:
                    self.metatraffic[prefix] = meta
                    self._wake_announce = True

    # ---------------------------------------------------------- user data

    def _on_user(self, topic: str, entity: bytes, datagram: bytes) -> None:
        prefix = datagram[8:20]
        st = self.stats[topic]
        for sub_id, flags, body in _submessages(datagram):
            if sub_id in (DATA, DATA_FRAG):
                writer = prefix + body[8:12]
                high, low = struct.unpack_from("<iI" if flags & 1 else ">iI", body, 12)
                with self.lock:
                    st.data += 1
                    st.last_sn[writer] = max(st.last_sn.get(writer, 0), (high << 32) | low)
            elif sub_id == HEARTBEAT:
                writer_id = body[4:8]
                high, low = struct.unpack_from("<iI" if flags & 1 else ">iI", body, 16)
                with self.lock:
                    st.heartbeats += 1
                    key = prefix + writer_id
                    st.last_sn[key] = max(st.last_sn.get(key, 0), (high << 32) | low)
                    to = self.participants.get(prefix)
                if self.mode == "nack" and to is not None:
                    self._acknack_count += 1
                    body = (entity + writer_id + struct.pack("<iII", 0, 1, 256) + b"\xff" * 32
                            + struct.pack("<i", self._acknack_count))
                    msg = self._header() + _submessage(INFO_DST, 0, prefix) + _submessage(ACKNACK, 0, body)
                    self._send.sendto(msg, to)
                    with self.lock:
                        st.acknacks_sent += 1

    def _run(self) -> None:
        next_announce = 0.0
        entity_of = {t: e for e, t, _ty, _s in self.readers}
        while not self._stop.is_set():
            now = time.monotonic()
            if now >= next_announce or self._wake_announce:
                self._wake_announce = False
                self._announce()
                next_announce = now + 0.5
            for key, _ in self._sel.select(timeout=0.1):
                sock = key.fileobj
                for _ in range(256):
                    try:
                        datagram = sock.recv(65536, socket.MSG_DONTWAIT)
                    except BlockingIOError:
                        break
                    if key.data is None:  # SPDP, by multicast or to our metatraffic port
                        self._on_spdp(datagram)
                    else:
                        self._on_user(key.data, entity_of[key.data], datagram)

    def snapshot(self) -> dict[str, TopicStats]:
        with self.lock:
            return {t: TopicStats(s.data, s.heartbeats, s.acknacks_sent, dict(s.last_sn))
                    for t, s in self.stats.items()}

    def close(self) -> None:
        self._stop.set()
        self._thread.join(timeout=2)
        for s in [self._meta, self._spdp, self._send] + [r[3] for r in self.readers]:
            s.close()
