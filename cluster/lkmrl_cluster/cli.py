"""`python -m lkmrl_cluster {sweep,fleet-eval}`: see --help and docs/cluster.md."""

from __future__ import annotations

import argparse
import json
import os
import sys
import time
from pathlib import Path

from . import engine, fleet, sweep


def seed_list(text: str) -> list[int]:
    """`1,2,5` or `1-50` or a mix (`1-3,7`)."""
    out: list[int] = []
    for part in text.split(","):
        part = part.strip()
        if "-" in part:
            a, b = part.split("-", 1)
            out.extend(range(int(a), int(b) + 1))
        elif part:
            out.append(int(part))
    if not out or len(set(out)) != len(out):
        raise argparse.ArgumentTypeError(f"seeds {text!r}: a non-empty list without repeats")
    return out


def common(p: argparse.ArgumentParser) -> None:
    p.add_argument("--storage", type=Path, required=True,
                   help="output folder of every task, the manifest and the report; on a cluster, "
                        "shared storage mounted at the same path on every node")
    p.add_argument("--address", default=None,
                   help="Ray cluster to join (host:port of its head, or `auto` for the latest `ray start` "
                        "on this machine); default $RAY_ADDRESS; with neither, a local Ray instance is started")
    p.add_argument("--num-cpus", type=int, default=None,
                   help="CPUs of the local Ray instance (default: all); ignored when joining a cluster")
    p.add_argument("--bin-dir", type=Path, default=Path("target/release"),
                   help="folder of lkmrl-train / lkmrl-bag, the same path on every node (default target/release)")
    p.add_argument("--max-retries", type=int, default=3,
                   help="retries of a task after a system failure (worker or node lost); a non-zero exit is never retried")
    p.add_argument("--fresh", action="store_true",
                   help="ignore the manifest and the tasks' earlier outputs: run every task again from scratch")
    p.add_argument("--quiet", action="store_true", help="no progress bar")


def parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(
        prog="python -m lkmrl_cluster",
        description="lkmrl training sweeps and fleet bag evaluation as Ray Core tasks over the release binaries.",
    )
    sub = p.add_subparsers(dest="command", required=True)
    s = sub.add_parser("sweep", help="seeds × configurations: lkmrl-train all per task, experiments per configuration, aggregated over seeds")
    common(s)
    s.add_argument("--config", type=Path, action="append", default=None,
                   help="training configuration (repeatable, e.g. config/ablation/*.yaml); default config/train.yaml")
    s.add_argument("--set", dest="sets", action="append", default=[], metavar="KEY=VALUE",
                   help="override in every configuration, dotted key, YAML value (e.g. car.max_env_steps=4000)")
    s.add_argument("--grid", action="append", default=[], metavar="KEY=[V1, V2]",
                   help="one configuration per value (YAML list), combined with every --config and other --grid")
    s.add_argument("--seeds", type=seed_list, default=seed_list("1,2,3"), help="training seeds, e.g. 1-50 (default 1,2,3)")
    s.add_argument("--no-experiments", action="store_true", help="train only")
    s.add_argument("--episodes", type=int, default=10_000, help="experiments: episodes per test cell")
    s.add_argument("--validation-episodes", type=int, default=4000, help="experiments: episodes per validation cell")
    s.add_argument("--test-seed", type=int, default=2024)
    s.add_argument("--validation-seed", type=int, default=1013)
    s.add_argument("--alphas", default=None, help="experiments: COLA α grid tried on the validation seeds (default the trainer's)")
    s.add_argument("--rule-speeds", default=None, help="experiments: rule-car target speeds tried (default the trainer's)")

    f = sub.add_parser("fleet-eval", help="one lkmrl-bag eval --json per bag, one report over the fleet")
    common(f)
    f.add_argument("bags", type=Path, help="folder of bags (directories, .mcap or .db3) or a list file, one path a line")
    f.add_argument("--models", type=Path, default=Path("models"),
                   help="folder of level1_car, level1_pedestrian and cola_buffer.safetensors (default models/)")
    f.add_argument("--near-miss-clearance", type=float, default=1.0, help="near miss: minimum clearance below this, m (default 1.0)")
    f.add_argument("--near-miss-ttc", type=float, default=1.0, help="near miss: minimum time to collision below this, s (default 1.0)")
    f.add_argument("--worst", type=int, default=10, help="worst bags listed (default 10)")
    f.add_argument("--max-plots", type=int, default=0, help="per-episode plots of each bag's own report (default 0)")
    f.add_argument("eval_args", nargs="*", metavar="-- EVAL_ARG",
                   help="after `--`: more lkmrl-bag eval options (e.g. -- --no-cola --policy rule)")
    return p


def binary(bin_dir: Path, name: str) -> Path:
    path = (bin_dir / name).resolve()
    if not path.is_file():
        sys.exit(f"lkmrl_cluster: {path} not found (cargo build --release, or --bin-dir)")
    return path


def cmd_sweep(a: argparse.Namespace) -> int:
    train = binary(a.bin_dir, "lkmrl-train")
    files = a.config or [Path("config/train.yaml")]
    try:
        configs = sweep.configurations(files, a.sets, a.grid)
    except (ValueError, FileNotFoundError) as e:
        sys.exit(f"lkmrl_cluster sweep: {e}")
    storage = a.storage.resolve()
    storage.mkdir(parents=True, exist_ok=True)
    opts = None if a.no_experiments else sweep.ExperimentOptions(
        a.episodes, a.validation_episodes, a.test_seed, a.validation_seed, a.alphas, a.rule_speeds
    )
    tasks = sweep.build_tasks(storage, train, configs, a.seeds, opts)
    cluster = engine.connect(a.address, a.num_cpus)
    print(f"lkmrl_cluster: {cluster}; {len(tasks)} tasks ({len(configs)} configurations × {len(a.seeds)} seeds"
          f"{'' if opts is None else ' + experiments'})", file=sys.stderr)
    t = time.monotonic()
    outcomes = engine.run_tasks(tasks, engine.Manifest(storage, a.fresh), a.max_retries, not a.quiet, "sweep")
    doc = sweep.report(storage, configs, a.seeds, outcomes, time.monotonic() - t)
    failed = doc["failed_tasks"]
    print(f"sweep: {len(tasks) - len(failed)} / {len(tasks)} tasks done "
          f"({sum(o.resumed for o in outcomes.values())} kept from the manifest); report {storage / 'sweep_report.md'}")
    for fail in failed:
        print(f"  FAILED {fail['task']}: {fail['error']}")
    return 1 if failed else 0


def cmd_fleet(a: argparse.Namespace) -> int:
    bag_bin = binary(a.bin_dir, "lkmrl-bag")
    try:
        bags = fleet.discover(a.bags)
    except FileNotFoundError as e:
        sys.exit(f"lkmrl_cluster fleet-eval: {e}")
    if not bags:
        sys.exit(f"lkmrl_cluster fleet-eval: no bags in {a.bags}")
    storage = a.storage.resolve()
    storage.mkdir(parents=True, exist_ok=True)
    eval_args = fleet.eval_options(a.models.resolve(), a.max_plots, a.eval_args)
    tasks = fleet.build_tasks(storage, bag_bin, bags, eval_args)
    cluster = engine.connect(a.address, a.num_cpus)
    print(f"lkmrl_cluster: {cluster}; {len(tasks)} bags", file=sys.stderr)
    t = time.monotonic()
    outcomes = engine.run_tasks(tasks, engine.Manifest(storage, a.fresh), a.max_retries, not a.quiet, "fleet-eval")
    wall = time.monotonic() - t
    reports, failures = {}, {}
    for task, bag in zip(tasks, bags):
        o = outcomes[task.id]
        if o.ok:
            reports[str(bag)] = fleet.comparable(o.value["result"])
        else:
            failures[str(bag)] = o.error
    near = fleet.NearMiss(a.near_miss_clearance, a.near_miss_ttc)
    doc = fleet.aggregate(reports, failures, near, a.worst)
    fresh = [outcomes[t.id] for t in tasks if outcomes[t.id].ok and not outcomes[t.id].resumed]
    msgs_now = sum(o.value["result"]["messages"] for o in fresh)
    run = {
        "wall_s": wall,
        "evaluated_now": len(fresh),
        "resumed": sum(o.resumed for o in outcomes.values()),
        "bags_per_s": len(fresh) / wall if wall > 0 else 0.0,
        "messages_per_s": msgs_now / wall if wall > 0 else 0.0,
        "task_seconds": sum(o.value["seconds"] for o in fresh),
        "cluster": cluster,
    }
    run["plots"] = fleet.plots(storage, reports, doc) if reports else []
    fleet.write_report(storage, doc, run)
    print(f"fleet-eval: {doc['bags_evaluated']} bags evaluated, {doc['bags_failed']} failed to read; "
          f"{doc['collisions']} collisions in {doc['episodes']} episodes; {run['bags_per_s']:.2f} bags/s; "
          f"report {storage / 'fleet_report.md'}")
    for fail in doc["failed"]:
        print(f"  UNREADABLE {fail['bag']}: {fail['error']}")
    return 0


def main(argv: list[str] | None = None) -> int:
    a = parser().parse_args(argv)
    os.environ.setdefault("RAY_USAGE_STATS_ENABLED", "0")  # Ray sends nothing home
    return cmd_sweep(a) if a.command == "sweep" else cmd_fleet(a)
