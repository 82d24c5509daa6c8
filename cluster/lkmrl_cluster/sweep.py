"""`sweep`: seeds × configurations → one `lkmrl-train … all` task per
(configuration, seed), then one `lkmrl-train experiments --json` task per
configuration over its seeds, and the experiments' cells aggregated over
the seeds (stats.py conventions).

Layout under the storage path:

    sweep/<config>/train.yaml          the configuration the tasks ran
    sweep/<config>/seed<N>/            one training task's models (lkmrl-train --models)
    sweep/<config>/experiments/        lkmrl-train experiments --out (mode1.md, mode2.md, results.json)
    attempts/<task>/                   one marker per try (node, pid, start)
    manifest.jsonl, results/           finished tasks (resume)
    sweep_report.md, sweep_report.json the aggregate
"""

from __future__ import annotations

import copy
import json
import re
from collections import defaultdict
from dataclasses import dataclass
from pathlib import Path

import yaml

from . import stats
from .engine import Task, content_hash, file_identity

STAGES_WITH_WORKERS = ("pedestrian", "car", "level2")
# A3cConfig::default().workers (trainer/src/a3c.rs), for stages a file omits.
DEFAULT_WORKERS = 2
# lkmrl_trainer::eval::run_cell plays every cell on two threads.
EVALUATION_THREADS = 2


@dataclass
class Configuration:
    name: str
    source: Path
    # Dotted-key overrides applied on top of the file.
    overrides: dict

    def effective(self) -> dict:
        doc = yaml.safe_load(self.source.read_text()) or {}
        for key, value in self.overrides.items():
            set_dotted(doc, key, value)
        scenario = doc.get("scenario")
        if scenario and not Path(scenario).is_absolute():
            # TrainConfig resolves it against the file's folder: keep that
            # folder when the file is written elsewhere.
            doc["scenario"] = str((self.source.parent / scenario).resolve())
        return doc

    def write(self, path: Path) -> None:
        """The configuration the tasks use: the file itself when nothing is
        overridden (byte for byte what the serial command reads)."""
        path.parent.mkdir(parents=True, exist_ok=True)
        if not self.overrides and "scenario" not in (yaml.safe_load(self.source.read_text()) or {}):
            text = self.source.read_text()
        else:
            text = f"# {self.source} with {self.overrides}\n" + yaml.safe_dump(
                self.effective(), sort_keys=False
            )
        if not path.exists() or path.read_text() != text:
            path.write_text(text)

    def workers(self) -> int:
        doc = self.effective()
        return max(int((doc.get(s) or {}).get("workers", DEFAULT_WORKERS)) for s in STAGES_WITH_WORKERS)


def set_dotted(doc: dict, key: str, value) -> None:
    parts = key.split(".")
    node = doc
    for p in parts[:-1]:
        if not isinstance(node.get(p), dict):
            node[p] = {}
        node = node[p]
    node[parts[-1]] = copy.deepcopy(value)


def parse_assignment(text: str) -> tuple[str, object]:
    key, sep, value = text.partition("=")
    if not sep or not key:
        raise ValueError(f"expected KEY=VALUE, got {text!r}")
    return key.strip(), yaml.safe_load(value)


def safe_name(text: str) -> str:
    return re.sub(r"[^A-Za-z0-9._=+-]", "_", text)


def configurations(files: list[Path], sets: list[str], grids: list[str]) -> list[Configuration]:
    """One configuration per file × every combination of the grids' values,
    each with the `--set` overrides."""
    fixed = dict(parse_assignment(s) for s in sets)
    axes: list[tuple[str, list]] = []
    for g in grids:
        key, values = parse_assignment(g)
        if not isinstance(values, list) or not values:
            raise ValueError(f"--grid {g!r}: the value must be a YAML list, e.g. {key}=[0.01, 0.02]")
        axes.append((key, values))
    combos: list[list[tuple[str, object]]] = [[]]
    for key, values in axes:
        combos = [c + [(key, v)] for c in combos for v in values]
    out = []
    for f in files:
        if not f.is_file():
            raise FileNotFoundError(f"configuration {f} does not exist")
        for combo in combos:
            name = f.stem + "".join(f"__{k.split('.')[-1]}={json.dumps(v)}" for k, v in combo)
            out.append(Configuration(safe_name(name), f.resolve(), {**fixed, **dict(combo)}))
    names = [c.name for c in out]
    dupes = {n for n in names if names.count(n) > 1}
    if dupes:
        raise ValueError(f"two configurations are named {sorted(dupes)[0]} (same file stem twice?)")
    return out


@dataclass
class ExperimentOptions:
    episodes: int
    validation_episodes: int
    test_seed: int
    validation_seed: int
    alphas: str | None
    rule_speeds: str | None

    def args(self) -> list[str]:
        a = [
            "--episodes", str(self.episodes),
            "--validation-episodes", str(self.validation_episodes),
            "--test-seed", str(self.test_seed),
            "--validation-seed", str(self.validation_seed),
        ]
        if self.alphas:
            a += ["--alphas", self.alphas]
        if self.rule_speeds:
            a += ["--rule-speeds", self.rule_speeds]
        return a


def train_command(train: Path, config: Path, seed: int, models: Path) -> list[str]:
    """The serial command of one training task."""
    return [str(train), "--quiet", "--config", str(config), "--seed", str(seed), "--models", str(models), "all"]


def experiments_command(
    train: Path, config: Path, seeds: list[int], seeds_dir: Path, out: Path, opts: ExperimentOptions
) -> list[str]:
    return [
        str(train), "--quiet", "--config", str(config), "experiments",
        "--seeds", ",".join(map(str, seeds)),
        "--seeds-dir", str(seeds_dir),
        "--out", str(out),
        "--json", str(out / "results.json"),
    ] + opts.args()


def build_tasks(
    storage: Path,
    train: Path,
    configs: list[Configuration],
    seeds: list[int],
    experiments: ExperimentOptions | None,
) -> list[Task]:
    tasks: list[Task] = []
    binary = file_identity(train)
    for c in configs:
        root = storage / "sweep" / c.name
        cfg = root / "train.yaml"
        c.write(cfg)
        cfg_hash = content_hash(cfg)
        workers = c.workers()
        train_ids = []
        for seed in seeds:
            tid = f"{c.name}/seed{seed}"
            cmd = train_command(train, cfg, seed, root / f"seed{seed}")
            tasks.append(
                Task(
                    id=tid,
                    kind="train",
                    commands=[cmd],
                    num_cpus=workers,
                    spec={"command": cmd, "config_sha256": cfg_hash, "binary": binary},
                    attempts_dir=str(storage / "attempts" / safe_name(tid)),
                    output_dir=str(root / f"seed{seed}"),
                )
            )
            train_ids.append(tid)
        if experiments is not None:
            out = root / "experiments"
            cmd = experiments_command(train, cfg, seeds, root, out, experiments)
            tid = f"{c.name}/experiments"
            tasks.append(
                Task(
                    id=tid,
                    kind="experiments",
                    commands=[cmd],
                    num_cpus=EVALUATION_THREADS,
                    spec={"command": cmd, "config_sha256": cfg_hash, "binary": binary},
                    deps=train_ids,
                    result_file=str(out / "results.json"),
                    attempts_dir=str(storage / "attempts" / safe_name(tid)),
                    output_dir=str(out),
                )
            )
    return tasks


# ---------------------------------------------------------- aggregate


def _car_label(cells: list[dict]) -> str:
    return cells[0]["stats"]["car"]


def aggregate_cells(results: dict) -> list[dict]:
    """The experiments' cells of one configuration, grouped over the
    training seeds: every cell with the same key but for its seed is one
    row (a seedless reference cell is a row of its own, n = 1)."""
    groups: dict[str, list[dict]] = defaultdict(list)
    for cell in results["cells"]:
        key = dict(cell["key"])
        key.pop("seed", None)
        groups[json.dumps(key, sort_keys=True)].append(cell)
    rows = []
    for key, cells in sorted(groups.items()):
        st = [c["stats"] for c in cells]
        episodes = sum(s["episodes"] for s in st)
        collisions = sum(s["collisions"] for s in st)
        times = [s["time_to_destination"] for s in st if s["time_to_destination"] is not None]
        rows.append(
            {
                "key": json.loads(key),
                "car": _car_label(cells),
                "pedestrian": st[0]["pedestrian"],
                "seeds": sorted(c["key"].get("seed") for c in cells if c["key"].get("seed") is not None),
                "mean_reward": stats.mean_t_interval([s["mean_reward"] for s in st]).as_dict(),
                "time_to_destination": stats.mean_t_interval(times).as_dict(),
                "override_rate": stats.mean_t_interval([s["override_rate"] for s in st]).as_dict(),
                "episodes": episodes,
                "collisions": collisions,
                "collision_rate": collisions / episodes if episodes else float("nan"),
                "collision_wilson95": stats.wilson(collisions, episodes),
            }
        )
    return rows


def _fmt_mean(m: dict, digits: int = 2) -> str:
    if m["n"] == 0:
        return "—"
    if m["n"] < 2:
        return f"{m['mean']:.{digits}f} (1 seed)"
    return f"{m['mean']:.{digits}f} ± {m['ci95_half_width']:.{digits}f} [{m['min']:.{digits}f}, {m['max']:.{digits}f}]"


def report(storage: Path, configs: list[Configuration], seeds: list[int], outcomes: dict, wall_s: float) -> dict:
    """Writes sweep_report.{json,md}; returns the JSON document."""
    doc: dict = {"seeds": seeds, "wall_s": wall_s, "configurations": [], "failed_tasks": []}
    for tid, o in sorted(outcomes.items()):
        if not o.ok:
            doc["failed_tasks"].append({"task": tid, "error": o.error})
    for c in configs:
        exp = outcomes.get(f"{c.name}/experiments")
        entry = {
            "name": c.name,
            "file": str(c.source),
            "overrides": c.overrides,
            "trained_seeds": [s for s in seeds if outcomes[f"{c.name}/seed{s}"].ok],
            "rows": None,
        }
        if exp is not None and exp.ok:
            results = exp.value["result"]
            entry["tuning"] = {k: results["tuning"][k] for k in ("alpha_level1", "alpha_level2", "greedy", "shipped_seed")}
            entry["rows"] = aggregate_cells(results)
        doc["configurations"].append(entry)
    (storage / "sweep_report.json").write_text(json.dumps(doc, indent=1) + "\n")
    md = [
        "# Sweep report",
        "",
        f"Seeds {', '.join(map(str, seeds))}; {len(configs)} configuration(s); wall time {wall_s:.1f} s.",
        "",
        "Over the training seeds: mean of the seeds' mean returns ± the 95 % Student t half-width "
        "[min, max over seeds]; collisions pooled over all episodes of all seeds with the 95 % "
        "Wilson interval (lkmrl_cluster/stats.py).",
        "",
    ]
    for e in doc["configurations"]:
        md += [f"## {e['name']}", "", f"`{e['file']}` overrides {e['overrides'] or 'none'}; trained seeds {e['trained_seeds']}", ""]
        if e["rows"] is None:
            md += ["No experiments results (see the failed tasks).", ""]
            continue
        t = e["tuning"]
        md += [
            f"Validation choices: α {t['alpha_level1']:g} (level 1) / {t['alpha_level2']:g} (level 2), "
            f"{'greedy' if t['greedy'] else 'sampled'} actions, shipped seed {t['shipped_seed']}.",
            "",
            "| car | pedestrian | shield | actions | seeds | mean return over seeds | collisions [95% Wilson] | time to destination s | overrides |",
            "| --- | --- | --- | --- | --- | --- | --- | --- | --- |",
        ]
        for r in e["rows"]:
            lo, hi = r["collision_wilson95"]
            md.append(
                f"| {r['car']} | {r['pedestrian']} | {'on' if r['key']['shield'] else 'off'} | "
                f"{'greedy' if r['key']['greedy'] else 'sampled'} | {len(r['seeds']) or '—'} | {_fmt_mean(r['mean_reward'])} | "
                f"{r['collisions']} / {r['episodes']} = {100 * r['collision_rate']:.2f}% [{100 * lo:.2f}, {100 * hi:.2f}] | "
                f"{_fmt_mean(r['time_to_destination'])} | {100 * r['override_rate']['mean']:.1f}% |"
            )
        md.append("")
    if doc["failed_tasks"]:
        md += ["## Failed tasks", ""] + [f"- `{f['task']}`: {f['error']}" for f in doc["failed_tasks"]] + [""]
    (storage / "sweep_report.md").write_text("\n".join(md))
    return doc
