"""Measures lkmrl_cluster on this machine (docs/performance.md, "Cluster"):

1. Ray's overhead per task: a no-op Ray task, and one `execute` task that
   runs /bin/true, against the same subprocess run serially (medians of
   repeated batches);
2. fleet-eval throughput: N synthetic bags, `lkmrl-bag eval --json` in a
   serial loop vs `python -m lkmrl_cluster fleet-eval` on a local Ray;
3. the multi-seed pipeline: `lkmrl-train all` per seed + `experiments`,
   serial vs `python -m lkmrl_cluster sweep` on a local Ray.

Run inside a loopback-only network namespace (launch_scripts/bench_cluster.sh
does). Prints markdown rows and one JSON line of every figure.
"""

from __future__ import annotations

import argparse
import json
import os
import secrets
import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path

REPO = Path(__file__).resolve().parents[2]
sys.path.insert(0, str(REPO / "cluster"))
from lkmrl_cluster import engine, fleet, sweep  # noqa: E402

RELEASE = REPO / "target" / "release"


def sh(cmd, env=None) -> subprocess.CompletedProcess:
    p = subprocess.run([str(c) for c in cmd], capture_output=True, text=True, env=env)
    if p.returncode != 0:
        raise SystemExit(f"{' '.join(map(str, cmd))} failed:\n{p.stderr[-3000:]}")
    return p


def overhead(cpus: int, n: int, repeats: int) -> dict:
    import ray

    engine.connect(None, cpus)

    @ray.remote(num_cpus=1)
    def noop() -> None:
        return None

    ray.get([noop.remote() for _ in range(cpus * 4)])  # warm the worker pool
    execute = engine._remote_execute()
    task = {"id": "t", "commands": [["/bin/true"]], "result_stdout_json": False, "result_file": None, "attempts_dir": None}
    ray.get([execute.options(num_cpus=1).remote(task) for _ in range(cpus * 4)])
    out = {"noop_us": [], "true_task_us": [], "serial_true_us": []}
    for _ in range(repeats):
        t = time.perf_counter()
        ray.get([noop.remote() for _ in range(n)])
        out["noop_us"].append((time.perf_counter() - t) / n * 1e6)
        t = time.perf_counter()
        ray.get([execute.options(num_cpus=1).remote(task) for _ in range(n)])
        out["true_task_us"].append((time.perf_counter() - t) / n * 1e6)
        t = time.perf_counter()
        for _ in range(n):
            subprocess.run(["/bin/true"], check=True)
        out["serial_true_us"].append((time.perf_counter() - t) / n * 1e6)
    ray.shutdown()
    return {k: statistics.median(v) for k, v in out.items()} | {"tasks_per_batch": n, "repeats": repeats, "cpus": cpus}


def cli(args, env) -> float:
    t = time.monotonic()
    sh([sys.executable, "-m", "lkmrl_cluster", *args, "--bin-dir", RELEASE, "--quiet"], env)
    return time.monotonic() - t


def fleet_bench(bags: int, cpus: int, env, work: Path) -> dict:
    d = work / "bags"
    d.mkdir()
    for i in range(bags):
        sh([RELEASE / "lkmrl-bag", "synth", d / f"drive_{i:04d}", "--episodes", str(1 + i % 2), "--seed", str(100 + i)])
    models = REPO / "models"
    args = ["--policy", models / "level1_car", "--pedestrian-model", models / "level1_pedestrian",
            "--cola-buffer", models / "cola_buffer.safetensors", "--max-plots", "0"]
    t = time.monotonic()
    messages = 0
    for bag in fleet.discover(d):
        p = sh(fleet.eval_command(RELEASE / "lkmrl-bag", bag, work / "serial" / bag.name, [str(a) for a in args]))
        messages += json.loads(p.stdout.splitlines()[-1])["messages"]
    serial = time.monotonic() - t
    ray_s = cli(["fleet-eval", d, "--storage", work / "fleet", "--models", models, "--num-cpus", str(cpus)], env)
    rep = json.loads((work / "fleet" / "fleet_report.json").read_text())
    return {
        "bags": bags, "messages": messages, "cpus": cpus,
        "serial_s": serial, "serial_bags_per_s": bags / serial, "serial_messages_per_s": messages / serial,
        "ray_cli_s": ray_s, "ray_tasks_s": rep["run"]["wall_s"],
        "ray_bags_per_s": rep["run"]["bags_per_s"], "ray_messages_per_s": rep["run"]["messages_per_s"],
    }


def pipeline_bench(config: Path, seeds: list[int], cpus: int, exp_args: list[str], env, work: Path) -> dict:
    train = RELEASE / "lkmrl-train"
    t = time.monotonic()
    d = work / "serial"
    for s in seeds:
        sh(sweep.train_command(train, config, s, d / f"seed{s}"))
    train_s = time.monotonic() - t
    ex = sweep.ExperimentOptions(*map(int, exp_args[:4]), exp_args[4], exp_args[5])
    sh(sweep.experiments_command(train, config, seeds, d, d / "experiments", ex))
    serial = time.monotonic() - t
    args = ["sweep", "--storage", work / "ray", "--config", config, "--seeds", ",".join(map(str, seeds)),
            "--episodes", exp_args[0], "--validation-episodes", exp_args[1], "--test-seed", exp_args[2],
            "--validation-seed", exp_args[3], "--alphas", exp_args[4], "--rule-speeds", exp_args[5], "--num-cpus", str(cpus)]
    ray_s = cli(args, env)
    same = (d / "experiments" / "results.json").read_bytes() == (work / "ray" / "sweep" / config.stem / "experiments" / "results.json").read_bytes()
    return {"config": str(config), "seeds": seeds, "cpus": cpus, "serial_train_s": train_s, "serial_s": serial,
            "ray_s": ray_s, "ratio_serial_over_ray": serial / ray_s, "results_identical": same}


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--cpus", type=int, default=2)
    p.add_argument("--overhead-tasks", type=int, default=200)
    p.add_argument("--repeats", type=int, default=5)
    p.add_argument("--bags", type=int, default=200)
    p.add_argument("--config", type=Path, default=REPO / "tests" / "data" / "cluster_tiny_train.yaml")
    p.add_argument("--seeds", default="1,2,3")
    p.add_argument("--experiments", default="40,20,2024,1013,0.01|0.1,12|13",
                   help="episodes,validation episodes,test seed,validation seed,alphas (| separated),rule speeds")
    p.add_argument("--skip", default="", help="comma list of overhead,fleet,pipeline to skip")
    a = p.parse_args()
    skip = set(a.skip.split(","))
    out = {"load_average_start": os.getloadavg()[0]}
    with tempfile.TemporaryDirectory(prefix="lkmrl-cluster-bench-") as tmp:
        work = Path(tmp)
        # Ray's token of this run, not ~/.ray/auth_token.
        (work / "token").write_text(secrets.token_hex(32))
        # The workers of the local instances import lkmrl_cluster from this checkout.
        os.environ.update(RAY_USAGE_STATS_ENABLED="0", RAY_AUTH_MODE="token", RAY_AUTH_TOKEN_PATH=str(work / "token"),
                          PYTHONPATH=str(REPO / "cluster"))
        env = dict(os.environ)
        if "overhead" not in skip:
            o = out["overhead"] = overhead(a.cpus, a.overhead_tasks, a.repeats)
            print(f"| Ray no-op task, {o['cpus']} CPUs | {o['noop_us']:.0f} µs/task |")
            print(f"| Ray task running /bin/true (engine.execute) | {o['true_task_us']:.0f} µs/task |")
            print(f"| serial subprocess /bin/true | {o['serial_true_us']:.0f} µs/run |")
        if "fleet" not in skip:
            (work / "f").mkdir()
            f = out["fleet"] = fleet_bench(a.bags, a.cpus, env, work / "f")
            print(f"| fleet {f['bags']} bags, {f['messages']} messages: serial loop | {f['serial_s']:.1f} s, "
                  f"{f['serial_bags_per_s']:.1f} bags/s, {f['serial_messages_per_s']:.0f} msg/s |")
            print(f"| fleet-eval on Ray ({f['cpus']} CPUs) | tasks {f['ray_tasks_s']:.1f} s ({f['ray_bags_per_s']:.1f} bags/s, "
                  f"{f['ray_messages_per_s']:.0f} msg/s); whole command {f['ray_cli_s']:.1f} s |")
        if "pipeline" not in skip:
            (work / "p").mkdir()
            e = [x.replace("|", ",") for x in a.experiments.split(",")]
            s = out["pipeline"] = pipeline_bench(a.config, [int(x) for x in a.seeds.split(",")], a.cpus, e, env, work / "p")
            print(f"| pipeline {s['config']} seeds {s['seeds']}: serial | {s['serial_s']:.1f} s (training {s['serial_train_s']:.1f} s) |")
            print(f"| sweep on Ray ({s['cpus']} CPUs) | {s['ray_s']:.1f} s, serial/Ray {s['ratio_serial_over_ray']:.2f}, "
                  f"results identical: {s['results_identical']} |")
    out["load_average_end"] = os.getloadavg()[0]
    print(f"load average (1 min) at the start {out['load_average_start']:.1f}, at the end {out['load_average_end']:.1f}")
    print(json.dumps(out))


if __name__ == "__main__":
    main()
