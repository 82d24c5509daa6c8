"""`fleet-eval`: a folder (or a list file) of bags → one `lkmrl-bag eval
--json` task per bag, and one report over the fleet: collision rate, safety
overrides, near misses, assumption violations, the worst bags with the
reason, PNG plots. A bag that cannot be read is listed with its error.

Layout under the storage path:

    fleet/<bag id>/             that bag's `lkmrl-bag eval -o` folder (report.md, summary.json)
    attempts/, manifest.jsonl, results/   as for the sweep
    fleet_report.md, fleet_report.json, fleet_*.png
"""

from __future__ import annotations

import hashlib
import json
from dataclasses import dataclass
from pathlib import Path

from . import stats
from .engine import Task, file_identity

BAG_SUFFIXES = (".mcap", ".db3")


def discover(source: Path) -> list[Path]:
    """The bags of a folder (each bag directory, .mcap or .db3 file in it,
    sorted; the folder itself if it is one bag) or of a list file (one path
    a line, relative to the file's folder; `#` comments)."""
    if source.is_dir():
        if (source / "metadata.yaml").exists():
            return [source.resolve()]
        bags = []
        for p in sorted(source.iterdir()):
            if p.is_dir() and ((p / "metadata.yaml").exists() or any(p.glob("*.mcap")) or any(p.glob("*.db3"))):
                bags.append(p.resolve())
            elif p.is_file() and p.suffix in BAG_SUFFIXES:
                bags.append(p.resolve())
        return bags
    if source.is_file() and source.suffix in BAG_SUFFIXES:
        return [source.resolve()]
    if source.is_file():
        out = []
        for line in source.read_text().splitlines():
            line = line.split("#", 1)[0].strip()
            if line:
                p = Path(line)
                out.append((p if p.is_absolute() else source.parent / p).resolve())
        return out
    raise FileNotFoundError(f"{source}: neither a folder of bags, a bag nor a list file")


def bag_id(bag: Path) -> str:
    return f"{bag.name[:40]}-{hashlib.sha1(str(bag).encode()).hexdigest()[:10]}"


def bag_identity(bag: Path) -> list[dict]:
    """The bag's files (path, size, mtime): a changed bag is evaluated again."""
    if bag.is_dir():
        return [file_identity(p) for p in sorted(bag.iterdir()) if p.is_file()]
    if bag.exists():
        return [file_identity(bag)]
    return [{"path": str(bag), "missing": True}]


def eval_options(models: Path, max_plots: int, extra: list[str]) -> list[str]:
    """The options of every bag's `lkmrl-bag eval`: absolute model paths
    (a task's working folder is Ray's, on any node) and --max-plots, each
    unless `extra` (the options after `--`) gives it, since clap refuses an
    option twice; then `extra`."""
    defaults = {
        "--policy": str(models / "level1_car"),
        "--pedestrian-model": str(models / "level1_pedestrian"),
        "--cola-buffer": str(models / "cola_buffer.safetensors"),
        "--max-plots": str(max_plots),
    }
    given = {arg.split("=", 1)[0] for arg in extra if arg.startswith("--")}
    return [x for opt, v in defaults.items() if opt not in given for x in (opt, v)] + list(extra)


def eval_command(binary: Path, bag: Path, out: Path, eval_args: list[str]) -> list[str]:
    """The serial command of one bag's task."""
    return [str(binary), "eval", str(bag), "--json", "-o", str(out)] + eval_args


def build_tasks(storage: Path, binary: Path, bags: list[Path], eval_args: list[str]) -> list[Task]:
    ident = file_identity(binary)
    tasks = []
    for bag in bags:
        bid = bag_id(bag)
        out = storage / "fleet" / bid
        cmd = eval_command(binary, bag, out, eval_args)
        tasks.append(
            Task(
                id=f"eval/{bid}",
                kind="eval",
                commands=[cmd],
                num_cpus=1,  # the replay is one thread
                spec={"command": cmd, "bag": bag_identity(bag), "binary": ident},
                result_stdout_json=True,
                attempts_dir=str(storage / "attempts" / f"eval__{bid}"),
                output_dir=str(out),
            )
        )
    return tasks


# ---------------------------------------------------------- aggregate


@dataclass
class NearMiss:
    """An episode without a collision whose minimum clearance or minimum
    time to collision fell below these."""

    clearance_m: float
    ttc_s: float

    def of(self, ep: dict) -> bool:
        if ep["outcome"] == "collision":
            return False
        ttc = ep.get("min_ttc_s")
        return ep["min_clearance_m"] < self.clearance_m or (ttc is not None and ttc < self.ttc_s)


def comparable(report: dict) -> dict:
    """A bag's report without what names this run's output folder."""
    return {k: v for k, v in report.items() if k not in ("output", "plots")}


def bag_summary(report: dict, near: NearMiss) -> dict:
    eps = report["episodes"]
    collided = [e["episode_id"] for e in eps if e["outcome"] == "collision"]
    near_eps = [e["episode_id"] for e in eps if near.of(e)]
    decisions = sum(e["steps"] for e in eps)
    overrides = sum(e["safety_overrides"] for e in eps)
    violations = sum(e["assumption_violations"] for e in eps)
    worst = min(eps, key=lambda e: e["min_clearance_m"]) if eps else None
    why = []
    if collided:
        why.append(f"{len(collided)} collision(s) (episode {', '.join(map(str, collided[:5]))})")
    if violations:
        vep = [e["episode_id"] for e in eps if e["assumption_violations"]]
        why.append(f"{violations} assumption violation(s) (episode {', '.join(map(str, vep[:5]))})")
    if near_eps:
        why.append(f"{len(near_eps)} near miss(es) (episode {', '.join(map(str, near_eps[:5]))})")
    if worst is not None:
        why.append(f"min clearance {worst['min_clearance_m']:.2f} m (episode {worst['episode_id']})")
    if decisions:
        why.append(f"overrides {100 * overrides / decisions:.1f}% of {decisions} decisions")
    return {
        "bag": report["bag"],
        "episodes": len(eps),
        "observations": report["observations"],
        "messages": report["messages"],
        "collisions": len(collided),
        "near_misses": len(near_eps),
        "assumption_violations": violations,
        "overrides": overrides,
        "recorded_overrides": sum(e["safety_overrides_recorded"] for e in eps),
        "decisions": decisions,
        "min_clearance_m": worst["min_clearance_m"] if worst else None,
        "min_ttc_s": report.get("min_ttc_s"),
        "agreement": report.get("overall_agreement"),
        "why": "; ".join(why),
    }


def severity(b: dict) -> tuple:
    """Worst first: collisions, assumption violations, near misses, then
    the smallest clearance and the most overrides."""
    clearance = b["min_clearance_m"] if b["min_clearance_m"] is not None else float("inf")
    rate = b["overrides"] / b["decisions"] if b["decisions"] else 0.0
    return (-b["collisions"], -b["assumption_violations"], -b["near_misses"], clearance, -rate, b["bag"])


def aggregate(reports: dict[str, dict], failures: dict[str, str], near: NearMiss, worst_n: int) -> dict:
    """The fleet report from every bag's `lkmrl-bag eval --json` report
    (`reports`: bag path → report) and the bags that failed (path → error).
    A pure function of its inputs: the serial loop and Ray give the same."""
    bags = [bag_summary(reports[b], near) for b in sorted(reports)]
    episodes = sum(b["episodes"] for b in bags)
    decisions = sum(b["decisions"] for b in bags)
    total = {k: sum(b[k] for b in bags) for k in ("collisions", "near_misses", "assumption_violations", "overrides", "recorded_overrides", "observations", "messages")}
    violation_eps = sum(1 for r in reports.values() for e in r["episodes"] if e["assumption_violations"])
    agreement_n = sum(e["commands_compared"] for r in reports.values() for e in r["episodes"])
    agreement_k = sum(
        (e["agreement"] or 0.0) * e["commands_compared"] for r in reports.values() for e in r["episodes"]
    )
    return {
        "bags": len(reports) + len(failures),
        "bags_evaluated": len(reports),
        "bags_failed": len(failures),
        "episodes": episodes,
        "decisions": decisions,
        **total,
        "collision_rate": total["collisions"] / episodes if episodes else None,
        "collision_wilson95": stats.wilson(total["collisions"], episodes),
        "near_miss_rate": total["near_misses"] / episodes if episodes else None,
        "near_miss_wilson95": stats.wilson(total["near_misses"], episodes),
        "near_miss_definition": {"clearance_below_m": near.clearance_m, "ttc_below_s": near.ttc_s},
        "episodes_with_assumption_violations": violation_eps,
        "override_rate": total["overrides"] / decisions if decisions else None,
        "override_wilson95": stats.wilson(total["overrides"], decisions),
        "agreement_with_recorded": agreement_k / agreement_n if agreement_n else None,
        "worst_bags": sorted(bags, key=severity)[:worst_n],
        "failed": [{"bag": b, "error": failures[b]} for b in sorted(failures)],
        "per_bag": bags,
    }


def plots(storage: Path, reports: dict[str, dict], fleet: dict) -> list[str]:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    out = []
    clearance = [e["min_clearance_m"] for r in reports.values() for e in r["episodes"]]
    ttc = [e["min_ttc_s"] for r in reports.values() for e in r["episodes"] if e["min_ttc_s"] is not None]
    fig, axes = plt.subplots(1, 2, figsize=(11, 4))
    axes[0].hist(clearance, bins=40, color="tab:blue")
    axes[0].axvline(fleet["near_miss_definition"]["clearance_below_m"], color="tab:red", ls="--", label="near-miss threshold")
    axes[0].set(title=f"minimum clearance per episode ({len(clearance)} episodes)", xlabel="m", ylabel="episodes")
    axes[0].legend()
    axes[1].hist(ttc, bins=40, color="tab:orange")
    axes[1].axvline(fleet["near_miss_definition"]["ttc_below_s"], color="tab:red", ls="--", label="near-miss threshold")
    axes[1].set(title=f"minimum time to collision per episode ({len(ttc)} with a conflict)", xlabel="s", ylabel="episodes")
    axes[1].legend()
    fig.tight_layout()
    p = storage / "fleet_margins.png"
    fig.savefig(p, dpi=100)
    plt.close(fig)
    out.append(str(p))

    per_bag = fleet["per_bag"]
    fig, axes = plt.subplots(1, 2, figsize=(11, 4))
    rates = [100 * b["overrides"] / b["decisions"] for b in per_bag if b["decisions"]]
    axes[0].hist(rates, bins=30, color="tab:green")
    axes[0].set(title=f"safety overrides per bag ({len(rates)} bags)", xlabel="% of decisions", ylabel="bags")
    worst = fleet["worst_bags"]
    names = [Path(b["bag"]).name for b in worst][::-1]
    axes[1].barh(names, [b["min_clearance_m"] or 0 for b in worst][::-1], color="tab:red")
    axes[1].set(title="worst bags: minimum clearance", xlabel="m")
    axes[1].tick_params(axis="y", labelsize=7)
    fig.tight_layout()
    p = storage / "fleet_bags.png"
    fig.savefig(p, dpi=100)
    plt.close(fig)
    out.append(str(p))
    return out


def _pct(x, ci=None) -> str:
    if x is None:
        return "n/a"
    s = f"{100 * x:.2f}%"
    return s + (f" [{100 * ci[0]:.2f}, {100 * ci[1]:.2f}]" if ci else "")


def write_report(storage: Path, fleet: dict, run: dict) -> None:
    doc = {**fleet, "run": run}
    (storage / "fleet_report.json").write_text(json.dumps(doc, indent=1) + "\n")
    nm = fleet["near_miss_definition"]
    md = [
        "# Fleet evaluation",
        "",
        f"{fleet['bags']} bags: {fleet['bags_evaluated']} evaluated, {fleet['bags_failed']} failed to read; "
        f"{fleet['episodes']} episodes, {fleet['decisions']} decisions, {fleet['messages']} messages.",
        f"Run: {run['wall_s']:.1f} s wall, {run['bags_per_s']:.2f} bags/s, {run['messages_per_s']:.0f} messages/s "
        f"({run['evaluated_now']} bags evaluated in this run, {run['resumed']} kept from the manifest); {run['cluster']}.",
        "",
        "| figure | value [95% Wilson] |",
        "| --- | --- |",
        f"| collision rate (recorded outcome, per episode) | {fleet['collisions']} / {fleet['episodes']} = {_pct(fleet['collision_rate'], fleet['collision_wilson95'])} |",
        f"| near misses (no collision; clearance < {nm['clearance_below_m']} m or TTC < {nm['ttc_below_s']} s) | {fleet['near_misses']} = {_pct(fleet['near_miss_rate'], fleet['near_miss_wilson95'])} |",
        f"| safety overrides of the replayed policy (per decision) | {fleet['overrides']} = {_pct(fleet['override_rate'], fleet['override_wilson95'])} |",
        f"| safety overrides recorded in the bags | {fleet['recorded_overrides']} |",
        f"| assumption violations (decisions; episodes with any) | {fleet['assumption_violations']}; {fleet['episodes_with_assumption_violations']} |",
        f"| agreement of the replay with the recorded commands | {_pct(fleet['agreement_with_recorded'])} |",
        "",
        "## Worst bags",
        "",
        "Ranked by collisions, assumption violations, near misses, then minimum clearance and override rate.",
        "",
        "| # | bag | why |",
        "| --- | --- | --- |",
    ]
    md += [f"| {i + 1} | `{b['bag']}` | {b['why']} |" for i, b in enumerate(fleet["worst_bags"])]
    md += ["", "## Bags that failed", ""]
    md += [f"- `{f['bag']}`: {f['error']}" for f in fleet["failed"]] or ["none"]
    md += ["", "Plots: " + ", ".join(f"`{Path(p).name}`" for p in run.get("plots", [])), ""]
    (storage / "fleet_report.md").write_text("\n".join(md))
