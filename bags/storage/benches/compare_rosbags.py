#!/usr/bin/env python3
"""lkmrl-bags vs rosbags: write and read throughput on the same data, same job.

    ~/.cache/lkmrl/venv/bin/python bags/storage/benches/compare_rosbags.py [--messages N] [--runs R]

1. runs `cargo bench -p lkmrl-bags --bench bag_throughput` (release), which
   times our writer/reader and leaves the serialized messages in
   payloads.bin;
2. times rosbags 0.11.9 writing the same payloads (rosbag2 MCAP, no
   compression and zstd chunks = CompressionMode.STORAGE) and reading them
   back raw (`Reader.messages()`, no deserialization), best of R runs;
3. prints a markdown table with the ratios (docs/performance.md).
"""

from __future__ import annotations

import argparse
import json
import shutil
import subprocess
import sys
import time
from pathlib import Path

from rosbags.interfaces import Qos, QosDurability, QosHistory, QosLiveliness, QosReliability, QosTime
from rosbags.rosbag2 import CompressionFormat, CompressionMode, Reader, StoragePlugin, Writer
from rosbags.typesys import Stores, get_types_from_msg, get_typestore

REPO = Path(__file__).resolve().parents[3]
T0 = 1_700_000_000_000_000_000
DT = 50_000_000


def typestore():
    store = get_typestore(Stores.ROS2_KILTED)
    store.register(get_types_from_msg((REPO / "msgs/msg/Observation.msg").read_text(), "lkmrl_msgs/msg/Observation"))
    return store


def rosbags_write(path: Path, payloads: list[memoryview], compressed: bool, store) -> float:
    if path.exists():
        shutil.rmtree(path)
    inf = QosTime(9223372036, 854775807)
    qos = Qos(QosHistory.KEEP_LAST, 10, QosReliability.RELIABLE, QosDurability.VOLATILE, inf, inf,
              QosLiveliness.AUTOMATIC, inf, False)
    t = time.perf_counter()
    writer = Writer(path, version=9, storage_plugin=StoragePlugin.MCAP)
    if compressed:
        writer.set_compression(CompressionMode.STORAGE, CompressionFormat.ZSTD)
    with writer:
        conn = writer.add_connection("/lkmrl/observation", "lkmrl_msgs/msg/Observation", typestore=store,
                                     offered_qos_profiles=[qos])
        write = writer.write
        for i, p in enumerate(payloads):
            write(conn, T0 + i * DT, p)
    return time.perf_counter() - t


def rosbags_read(path: Path, n_expected: int) -> float:
    t = time.perf_counter()
    n = 0
    total = 0
    with Reader(path) as reader:
        for _conn, _ts, raw in reader.messages():
            n += 1
            total += len(raw)
    assert n == n_expected, (n, n_expected)
    return time.perf_counter() - t


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--messages", type=int, default=1_000_000)
    ap.add_argument("--runs", type=int, default=3)
    ap.add_argument("--dir", type=Path, default=REPO / "target" / "bag-bench")
    args = ap.parse_args()
    args.dir.mkdir(parents=True, exist_ok=True)
    rust_json = args.dir / "rust.json"
    cmd = ["cargo", "bench", "-q", "-p", "lkmrl-bags", "--bench", "bag_throughput", "--",
           "--messages", str(args.messages), "--runs", str(args.runs), "--dir", str(args.dir), "--json", str(rust_json)]
    print("$", " ".join(cmd), flush=True)
    subprocess.run(cmd, cwd=REPO, check=True)
    rust = {r["compression"]: r for r in map(json.loads, rust_json.read_text().splitlines())}

    blob = (args.dir / "payloads.bin").read_bytes()
    size = rust["none"]["message_bytes"]
    assert len(blob) == size * args.messages
    view = memoryview(blob)
    payloads = [view[i * size:(i + 1) * size] for i in range(args.messages)]
    store = typestore()
    from importlib.metadata import version
    py = {}
    for name, compressed in (("none", False), ("zstd", True)):
        path = args.dir / f"rosbags_{name}"
        w = min(rosbags_write(path, payloads, compressed, store) for _ in range(args.runs))
        r = min(rosbags_read(path, args.messages) for _ in range(args.runs))
        py[name] = {"write_s": w, "read_s": r}
        print(f"rosbags {version('rosbags')} {name:>4}: write {args.messages / w:8.0f} msg/s ({w:.3f} s), "
              f"read {args.messages / r:8.0f} msg/s ({r:.3f} s)", flush=True)

    print()
    print(f"| {args.messages:,} observations ({size} B each) | lkmrl-bags msg/s | rosbags msg/s | ratio |")
    print("|---|---|---|---|")
    ok = True
    for name, label in (("none", "uncompressed"), ("zstd", "zstd chunks")):
        for op, want in (("write", 20), ("read", 10)):
            theirs = args.messages / py[name][f"{op}_s"]
            for variant, note in ((name, "chunk CRCs (default)"), (f"{name}-nocrc", "no chunk CRCs, as rosbags")):
                ours = args.messages / rust[variant][f"{op}_s"]
                ratio = ours / theirs
                if variant == name:
                    ok &= ratio >= want
                print(f"| {op}, {label}, {note} | {ours / 1e6:.2f} M | {theirs / 1e6:.3f} M | "
                      f"**{ratio:.1f}×** (target ≥ {want}×) |")
    return 0 if ok else 1


if __name__ == "__main__":
    sys.exit(main())
