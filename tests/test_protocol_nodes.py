"""The standard pedestrian protocol through the node suite equals the
offline runner (issue 18, docs/protocol.md).

`launch_scripts/run_demo.sh --protocol` starts the three release node
binaries (loopback-only, a DDS domain of this test's own) once per car,
scenario file and test speed: the simulator plays the scene of that test
speed (`test_speed_kmh`, the same `ScenarioConfig::at_test_speed` scene the
offline runner drives), then the empty road on the same seed; the policy node
decides through `CarController::decide` with the shield on. The offline
`lkmrl-train protocol --speed V --json` drives the same cars on the same
scenes and seeds in one process. Both must give the same outcome, impact
speed, minimum clearance, time to the destination (test and empty road),
steps and shield overrides, compared as the float32 values both compute.

The cars are the deterministic ones (rule car, Autoware-style car): the
learned cars sample their actions from streams seeded differently in the
two runners, so their outcomes are not expected to be equal run by run.
The points cover an avoided crossing (CPNA-75 at 30 km/h), a child hidden
behind parked cars (CPNCO-50 at 40 km/h: the occluders, the shield's
phantom pedestrian; and at 30 km/h without the shield, where the
Autoware-style car hits the child: impact speed compared) and a walker along the lane
(CPLA-25 at 80 km/h). No timing is asserted;
the timeouts are generous for a loaded machine.
"""

from __future__ import annotations

import json
import os
import struct
import subprocess

import pytest
from conftest import REPO_ROOT, next_domain_id, release_binary

# (scenario, test speed km/h, shield on): the unshielded point is where the
# Autoware-style car hits the hidden child (docs/results/protocol.md).
POINTS = [("cpna-75", 30, True), ("cpnco-50", 40, True), ("cpnco-50", 30, False), ("cpla-25", 80, True)]
CARS = {"rule": "rule car", "autoware": "Autoware-style car"}
SEED = 2024


def f32(x: float) -> float:
    """x rounded to float32 (both runners compute in f32; the node's JSON
    writes the f32 widened to f64, the trainer's the shortest f32 form)."""
    return struct.unpack("f", struct.pack("f", x))[0]


@pytest.fixture(scope="module")
def node_rows(tmp_path_factory):
    for b in ("lkmrl-simulator", "lkmrl-inference", "lkmrl-policy"):
        release_binary(b)
    # Already inside test.sh's loopback-only namespace: no nested one.
    env = dict(os.environ, LKMRL_DEMO_INNER="1")
    rows, logs = {}, []
    for stem, kmh, shielded in POINTS:
        tmp = tmp_path_factory.mktemp(f"protocol-{stem}-{kmh}")
        out = tmp / "rows.json"
        cmd = [str(REPO_ROOT / "launch_scripts" / "run_demo.sh"), "--protocol", "--no-build",
               "--protocol-scenario", f"scenarios/{stem}.yaml", "--protocol-speeds", str(kmh),
               "--protocol-cars", ",".join(CARS), "--protocol-seed", str(SEED),
               "--domain-id", str(next_domain_id()), "--out", str(tmp / "demo"), "--protocol-json", str(out)]
        if not shielded:
            cmd.append("--no-shield")
        r = subprocess.run(cmd, cwd=REPO_ROOT, env=env, capture_output=True, text=True, timeout=600)
        assert r.returncode == 0, f"{' '.join(cmd)} failed:\n{r.stdout[-4000:]}\n{r.stderr[-4000:]}"
        logs.append(r.stdout)
        for row in json.loads(out.read_text()):
            rows[(row["scenario"], row["speed_kmh"], row["car"], shielded)] = row
    return rows, "\n".join(logs)


def offline(stem: str, kmh: int) -> dict:
    """`lkmrl-train protocol` at one speed: every car shielded and not."""
    r = subprocess.run([str(release_binary("lkmrl-train")), "--quiet", "protocol",
                        "--scenario", f"scenarios/{stem}.yaml", "--speed", str(kmh), "--cars", ",".join(CARS),
                        "--json", "--repeats", "1", "--eval-seed", str(SEED)],
                       cwd=REPO_ROOT, capture_output=True, text=True, timeout=300)
    assert r.returncode == 0, r.stderr
    return {json.loads(line)["car"]: json.loads(line) for line in r.stdout.splitlines() if line.startswith("{")}


def assert_same_run(node: dict, run: dict, what: str) -> None:
    assert node["outcome"] == run["outcome"].lower(), what
    assert node["steps"] == run["steps"], what
    assert node["missed_deadlines"] == 0, what
    assert node["shield_overrides"] == run["shield_overrides"], what
    impact = node.get("impact_speed_kmh")
    assert (impact is None) == (run["impact_kmh"] is None), what
    if impact is not None:
        assert f32(impact) == f32(run["impact_kmh"]), what
    ttd = node["time_to_destination"]
    assert (ttd is None) == (run["time_s"] is None), what
    if ttd is not None:
        assert f32(ttd) == f32(run["time_s"]), what
    # The clearance (negative after a collision; none on the empty road,
    # which the trainer writes as null: serde_json has no infinity).
    if run["min_clearance"] is None:
        assert "min_clearance" not in node, what
    else:
        assert f32(node["min_clearance"]) == f32(run["min_clearance"]), what
        assert f32(node["min_distance"]) == f32(max(run["min_clearance"], 0.0)), what


@pytest.mark.parametrize("stem,kmh,shielded", POINTS)
def test_node_suite_protocol_equals_offline(node_rows, stem, kmh, shielded):
    rows, _ = node_rows
    expected = offline(stem, kmh)
    for car, label in CARS.items():
        row = rows[(stem, float(kmh), car, shielded)]
        r = expected[label if shielded else f"{label}, no shield"]
        [run], [empty] = r["speeds"][0]["runs"], r["speeds"][0]["empty_road"]
        [node_test], [node_empty] = row["tests"], row["empty_road"]
        assert_same_run(node_test, run, f"{label} on {stem} at {kmh} km/h")
        assert_same_run(node_empty, empty, f"{label} on the empty road of {stem} at {kmh} km/h")


def test_the_points_cover_a_collision_and_an_avoided_test(node_rows):
    """The equality above is only worth something if the points differ:
    at least one collision (impact speed compared) and one avoided test."""
    rows, stdout = node_rows
    outcomes = {e["outcome"] for row in rows.values() for e in row["tests"]}
    assert "collision" in outcomes and "arrived" in outcomes, (outcomes, stdout[-3000:])


@pytest.mark.parametrize("binary", ["lkmrl-simulator", "lkmrl-inference", "lkmrl-policy"])
@pytest.mark.parametrize("args,names", [
    # A speed not on the file's grid: the file and the field named.
    (["scenario_file:=scenarios/cpna-25.yaml", "test_speed_kmh:=12"], ["cpna-25.yaml", "test.speeds_kmh", "12 km/h"]),
    # A file without a test section.
    (["scenario_file:=config/scenes/street.yaml", "test_speed_kmh:=40"], ["street.yaml", "`test` is missing"]),
    # No file at all.
    (["test_speed_kmh:=40"], ["test_speed_kmh is 40", "no scenario_file"]),
    # A negative speed.
    (["scenario_file:=scenarios/cpna-25.yaml", "test_speed_kmh:=-5"], ["test_speed_kmh", "-5"]),
])
def test_a_bad_protocol_input_refuses_to_start_naming_it(binary, args, names):
    """Refused before the node joins the network (no peers needed)."""
    cmd = [str(release_binary(binary)), "--params-file", str(REPO_ROOT / "config" / "nodes.yaml"),
           "--loopback-only", "--domain-id", str(next_domain_id())]
    for a in args + (["episodes:=2"] if binary == "lkmrl-simulator" else []):
        cmd += ["-p", a]
    r = subprocess.run(cmd, cwd=REPO_ROOT, capture_output=True, text=True, timeout=60)
    assert r.returncode != 0, r.stdout + r.stderr
    err = r.stdout + r.stderr
    for name in names:
        assert name in err, err
