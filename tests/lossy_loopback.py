"""A lossy, delayed loopback for the network namespace this runs in: every
packet leaving `lo` is held for `delay_ms` and dropped with probability
`loss` — what `tc qdisc add dev lo root netem loss 5% delay 20ms` does.
This machine's kernel has no netem qdisc (CONFIG_NET_SCH_NETEM unset), so
the packets go to user space through an iptables NFQUEUE rule and this
module gives the kernel its verdicts (accept after the delay, or drop) over
the nfnetlink_queue protocol. Only for a fresh network namespace of a test
(tests/lossy_run.py): the rule makes every loopback packet wait for us.

Run it as a process of its own, never inside one with DDS participants: a
sender whose packets wait in the queue can block in `sendmsg` (its socket
buffer holds them), and if that sender holds Python's GIL (rclpy tearing a
participant down does) the verdicts that would free it never come.

    python tests/lossy_loopback.py --loss 0.05 --delay-ms 20

prints `ready` once the rule is in place, serves until SIGTERM or SIGINT,
then removes the rule and prints `{"packets", "dropped", "overruns"}`.
"""

from __future__ import annotations

import argparse
import errno
import heapq
import json
import random
import signal
import socket
import struct
import subprocess
import threading
import time

NETLINK_NETFILTER = 12
NFNL_SUBSYS_QUEUE = 3
NFQNL_MSG_PACKET, NFQNL_MSG_VERDICT, NFQNL_MSG_CONFIG = 0, 1, 2
NFQA_PACKET_HDR, NFQA_VERDICT_HDR = 1, 2
NFQA_CFG_CMD, NFQA_CFG_PARAMS, NFQA_CFG_QUEUE_MAXLEN = 1, 2, 3
NFQNL_CFG_CMD_BIND = 1
NFQNL_COPY_META = 1
NLM_F_REQUEST, NLM_F_ACK = 1, 4
NLMSG_ERROR = 2
NF_DROP, NF_ACCEPT = 0, 1
QUEUE = 7


def _attr(kind: int, value: bytes) -> bytes:
    raw = struct.pack("=HH", 4 + len(value), kind) + value
    return raw + b"\x00" * (-len(raw) % 4)


def _message(msg_type: int, flags: int, seq: int, body: bytes) -> bytes:
    nfgen = struct.pack("=BBH", socket.AF_UNSPEC, 0, socket.htons(QUEUE))
    payload = nfgen + body
    return struct.pack("=IHHII", 16 + len(payload), (NFNL_SUBSYS_QUEUE << 8) | msg_type, flags, seq, 0) + payload


class LossyLoopback:
    """Installs the NFQUEUE rule on `lo` and serves it from a thread until
    `close()` (which removes the rule). Counts what it saw."""

    def __init__(self, loss: float, delay_ms: float, seed: int = 0):
        self.loss, self.delay = loss, delay_ms / 1000.0
        self.rng = random.Random(seed)
        self.packets = self.dropped = self.overruns = 0
        self.error: BaseException | None = None
        self.sock = socket.socket(socket.AF_NETLINK, socket.SOCK_RAW, NETLINK_NETFILTER)
        self.sock.setsockopt(socket.SOL_SOCKET, socket.SO_RCVBUF, 8 << 20)
        self.sock.bind((0, 0))
        self._seq = 0
        self._config(_attr(NFQA_CFG_CMD, struct.pack("=BBH", NFQNL_CFG_CMD_BIND, 0, socket.htons(socket.AF_INET))))
        self._config(_attr(NFQA_CFG_PARAMS, struct.pack(">IB", 0, NFQNL_COPY_META)))
        self._config(_attr(NFQA_CFG_QUEUE_MAXLEN, struct.pack(">I", 65536)))
        # --queue-bypass: should this process die, packets flow unharmed.
        self.rule = ["OUTPUT", "-o", "lo", "-j", "NFQUEUE", "--queue-num", str(QUEUE), "--queue-bypass"]
        subprocess.run(["iptables", "-A", *self.rule], check=True)
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._run, daemon=True)
        self._thread.start()

    def _config(self, attrs: bytes) -> None:
        self._seq += 1
        self.sock.send(_message(NFQNL_MSG_CONFIG, NLM_F_REQUEST | NLM_F_ACK, self._seq, attrs))
        reply = self.sock.recv(65536)
        if struct.unpack_from("=H", reply, 4)[0] == NLMSG_ERROR:
            err = struct.unpack_from("=i", reply, 16)[0]
            if err != 0:
                raise OSError(-err, f"nfnetlink_queue configuration refused ({err})")

    def _verdict(self, packet_id: int, verdict: int) -> None:
        self._seq += 1
        body = _attr(NFQA_VERDICT_HDR, struct.pack(">II", verdict, packet_id))
        self.sock.send(_message(NFQNL_MSG_VERDICT, NLM_F_REQUEST, self._seq, body))

    def _packet_ids(self, data: bytes):
        i = 0
        while i + 16 <= len(data):
            length, msg_type = struct.unpack_from("=IH", data, i)
            if length < 16:
                break
            if msg_type == (NFNL_SUBSYS_QUEUE << 8) | NFQNL_MSG_PACKET:
                j = i + 20  # nlmsghdr + nfgenmsg
                while j + 4 <= i + length:
                    alen, akind = struct.unpack_from("=HH", data, j)
                    if alen < 4:
                        break
                    if akind & 0x7FFF == NFQA_PACKET_HDR:
                        yield struct.unpack_from(">I", data, j + 4)[0]
                        break
                    j += (alen + 3) & ~3
            i += (length + 3) & ~3

    def _run(self) -> None:
        try:
            self._serve()
        except BaseException as e:  # close() reports it
            self.error = e
            # Unqueued, the senders' packets flow again (nothing hangs).
            subprocess.run(["iptables", "-D", *self.rule], check=False)
            self.sock.close()

    def _serve(self) -> None:
        held: list[tuple[float, int]] = []  # (release time, packet id), a heap
        self.sock.settimeout(0.001)
        while not self._stop.is_set():
            now = time.monotonic()
            while held and held[0][0] <= now:
                self._verdict(heapq.heappop(held)[1], NF_ACCEPT)
            timeout = max(0.0, min(0.05, held[0][0] - now)) if held else 0.05
            self.sock.settimeout(timeout or 0.0005)
            try:
                data = self.sock.recv(1 << 20)
            except (socket.timeout, BlockingIOError):
                continue
            except OSError as e:
                if e.errno != errno.ENOBUFS:
                    raise
                # The kernel could not queue a packet notice for us: that
                # packet is lost (counted), the queue goes on.
                self.overruns += 1
                continue
            now = time.monotonic()
            for packet_id in self._packet_ids(data):
                self.packets += 1
                if self.rng.random() < self.loss:
                    self.dropped += 1
                    self._verdict(packet_id, NF_DROP)
                else:
                    heapq.heappush(held, (now + self.delay, packet_id))
        for _, packet_id in held:
            self._verdict(packet_id, NF_ACCEPT)

    def close(self) -> None:
        self._stop.set()
        self._thread.join(timeout=2)
        if self.error is None:
            subprocess.run(["iptables", "-D", *self.rule], check=False)
            self.sock.close()
        if self.error is not None:
            raise RuntimeError("the lossy loopback stopped serving its queue") from self.error


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--loss", type=float, default=0.05)
    ap.add_argument("--delay-ms", type=float, default=20.0)
    ap.add_argument("--seed", type=int, default=0)
    a = ap.parse_args()
    stop = threading.Event()
    for sig in (signal.SIGTERM, signal.SIGINT):
        signal.signal(sig, lambda *_: stop.set())
    link = LossyLoopback(a.loss, a.delay_ms, a.seed)
    print("ready", flush=True)
    while not stop.wait(0.2) and link.error is None:
        pass
    link.close()
    print(json.dumps({"packets": link.packets, "dropped": link.dropped, "overruns": link.overruns}), flush=True)


if __name__ == "__main__":
    main()
