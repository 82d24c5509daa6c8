"""A street scene through the node suite over DDS, checked from rclpy.

The three release node binaries (loopback-only, a DDS domain of this test's
own) run the lock-step simulator on config/scenes/street.yaml: three
pedestrians (one crossing from the far curb, one stepping out from behind a
van parked on the car's side, one walking along the car's lane) and the
van. Models are the seeded random test models (nodes/examples/
make_test_models.rs): the car's network proposes nonsense, so what keeps it
off the pedestrians is the safety shield over the whole scene
(docs/safety.md). An rclpy echo on scene, pedestrian_beliefs,
control_command and episode_status checks:

- every Scene: the three tracks (ids 0, 1, 2) and the van, the road
  constants, and each `observed` flag equal to the line of sight from the
  car's front past the van (recomputed here from the message's own
  positions), with the van's pedestrian hidden in some steps and seen in
  others;
- one PedestrianBeliefArray per scene, with a belief marked seen for exactly
  the observed tracks;
- one command per scene step, for every step of every episode;
- the episode outcomes on episode_status: no collision;
- the policy's markers (visualization_msgs/MarkerArray on /lkmrl/markers,
  nodes/src/markers.rs): rate limited, each array the car, its command, the
  van, the three pedestrians with their belief texts, the stop point, and
  per member of the shield's set a zone and a box, phantoms while the van
  hides the view.

No timing is asserted; the timeouts are generous for a loaded machine.
"""

from __future__ import annotations

import json
import time

import pytest
from conftest import NS, REPO_ROOT, RUST_SIDE_MATCH_S, T_CMD, T_OBS, T_STATUS, NodeProcess, Rclpy, next_domain_id

from lkmrl_msgs.msg import ControlCommand, EpisodeStatus, Observation, PedestrianBeliefArray, Scene
from visualization_msgs.msg import Marker, MarkerArray

T_SCENE = f"{NS}/scene"
T_BELIEFS = f"{NS}/pedestrian_beliefs"
T_MARKERS = f"{NS}/markers"
STREET = REPO_ROOT / "config" / "scenes" / "street.yaml"
EPISODES = 3
# The van of street.yaml (x_min, x_max, y_min, y_max).
VAN = (23.5, 29.0, -4.9, -3.2)


def segment_hits_box(a, b, box) -> bool:
    """The sim crate's slab test (sim/src/visibility.rs): does the segment
    a -> b pass through the open interior of the box?"""
    t0, t1 = 0.0, 1.0
    for start, delta, lo, hi in ((a[0], b[0] - a[0], box[0], box[1]), (a[1], b[1] - a[1], box[2], box[3])):
        if delta == 0.0:
            if start <= lo or start >= hi:
                return False
            continue
        ta, tb = sorted(((lo - start) / delta, (hi - start) / delta))
        t0, t1 = max(t0, ta), min(t1, tb)
        if t0 >= t1:
            return False
    return True


def line_of_sight(scene, p) -> bool | None:
    """Whether the car's front sees pedestrian `p` past the scene's
    occluders; None when a 1 cm shift of the pedestrian changes the answer
    (float32 rounding may then go either way)."""
    front = (scene.car_x + 0.5 * scene.car_length, scene.lane_center_y)
    boxes = [(o.x_min, o.x_max, o.y_min, o.y_max) for o in scene.occluders]

    def clear(x, y):
        return not any(segment_hits_box(front, (x, y), b) for b in boxes)

    answers = {clear(p.x + dx, p.y + dy) for dx in (-0.01, 0.0, 0.01) for dy in (-0.01, 0.0, 0.01)}
    return answers.pop() if len(answers) == 1 else None


@pytest.fixture(scope="module")
def street_run(node_models, tmp_path_factory):
    domain = next_domain_id()
    tmp = tmp_path_factory.mktemp("street")
    ros = Rclpy(domain, name="lkmrl_scene_echo")
    procs = []
    try:
        # Lock-step outruns a Python callback per message: deep histories on
        # both sides so that the echo gets every sample.
        deep = ("-p", "qos_depth:=4000")
        scene = ("-p", f"scenario_file:={STREET}")
        procs += [NodeProcess("lkmrl-inference", domain, tmp, *deep, *scene, models=node_models),
                  NodeProcess("lkmrl-policy", domain, tmp, *deep, *scene, models=node_models)]
        subs = {t: ros.subscribe(ty, t, qos=4000) for t, ty in
                ((T_SCENE, Scene), (T_BELIEFS, PedestrianBeliefArray), (T_CMD, ControlCommand),
                 (T_STATUS, EpisodeStatus), (T_OBS, Observation), (T_MARKERS, MarkerArray))}
        for t in (T_BELIEFS, T_CMD, T_MARKERS):
            ros.wait_for(lambda t=t: ros.node.count_publishers(t) >= 1, 30, f"a publisher on {t}")
        ros.wait_for(lambda: ros.node.count_subscribers(T_SCENE) >= 3, 30, "the scene readers")
        # ... and the nodes' writers matched this echo on their side too.
        time.sleep(RUST_SIDE_MATCH_S)
        summary = tmp / "summary.json"
        # The simulator starts once the three observation readers matched
        # (inference, policy and this echo, which also reads `observation`:
        # a scene of three has none, so it must stay empty).
        sim = NodeProcess("lkmrl-simulator", domain, tmp, *deep, *scene, "-p", f"episodes:={EPISODES}",
                          "-p", "pedestrian_model:=level0_type1", "-p", "wait_for_subscribers:=3",
                          "--summary-json", str(summary), models=node_models)
        procs.append(sim)
        rc = sim.wait(timeout=120)
        # The last samples may still be on their way to the echo.
        ros.wait_for(lambda: sum(s.outcome != EpisodeStatus.RUNNING for s in ros.messages(T_STATUS)) >= EPISODES,
                     15, "every episode's final status")
        time.sleep(0.5)
        yield {"rc": rc, "log": sim.log(), "procs": procs,
               "summary": json.loads(summary.read_text()) if summary.exists() else None,
               **{t: ros.messages(t) for t in subs}}
    finally:
        for p in procs:
            p.stop()
        ros.close()


def finals(r) -> dict:
    return {s.episode_id: s for s in r[T_STATUS] if s.outcome != EpisodeStatus.RUNNING}


def test_street_episodes_end_without_collision(street_run):
    r = street_run
    assert r["rc"] == 0, r["log"][-3000:]
    f = finals(r)
    assert sorted(f) == list(range(EPISODES))
    for s in f.values():
        assert s.outcome in (EpisodeStatus.ARRIVED, EpisodeStatus.TIMEOUT), (s.episode_id, s.outcome)
        assert s.min_distance > 0.0
        assert s.missed_deadlines == 0
        # Each pedestrian's model in track order (track 0 the episode's).
        assert s.pedestrian_model == "level0_type1,level0_type2,level0_type2"
    total = r["summary"]["total"]
    assert total["episodes"] == EPISODES and total["collisions"] == 0, total
    assert "scene" in r["log"] and "3 pedestrian(s), 1 occluder(s)" in r["log"]


def test_every_scene_has_the_three_tracks_and_line_of_sight_flags(street_run):
    r = street_run
    f = finals(r)
    scenes = {(m.episode_id, m.step): m for m in r[T_SCENE]}
    hidden_then_seen = 0
    judged = 0
    for ep, final in f.items():
        steps = sorted(s for e, s in scenes if e == ep)
        assert steps == list(range(final.step)), f"scenes of episode {ep}"
        van_ped = []
        for step in steps:
            m = scenes[(ep, step)]
            assert m.header.frame_id == "road"
            assert (m.destination_x, m.lane_center_y, m.near_curb_y, m.far_curb_y) == (60.0, -1.75, -5.0, 5.0)
            assert [p.track_id for p in m.pedestrians] == [0, 1, 2]
            assert [p.motion for p in m.pedestrians] == [1, 0, 2]  # far, near, along with traffic
            assert [(o.x_min, o.x_max, o.y_min, o.y_max) for o in m.occluders] == [
                pytest.approx(VAN, abs=1e-6)]
            for p in m.pedestrians:
                sight = line_of_sight(m, p)
                if sight is not None:
                    judged += 1
                    assert p.observed == sight, (ep, step, p)
            van_ped.append(m.pedestrians[1].observed)
        # The van hides its pedestrian at first; the car sees it later.
        if not van_ped[0] and any(van_ped):
            hidden_then_seen += 1
    assert judged > 0
    assert hidden_then_seen == len(f), "in every episode the van's pedestrian is hidden, then seen"


def test_one_belief_per_observed_track_and_a_command_per_step(street_run):
    r = street_run
    f = finals(r)
    scenes = {(m.episode_id, m.step): m for m in r[T_SCENE]}
    arrays = {(b.episode_id, b.step): b for b in r[T_BELIEFS]}
    cmds = {(c.episode_id, c.step): c for c in r[T_CMD]}
    keys = {(ep, s) for ep, final in f.items() for s in range(final.step)}
    assert set(scenes) == keys
    assert set(cmds) == keys, "a command for every step"
    assert set(arrays) == keys, "a belief array for every scene"
    assert r[T_OBS] == [], "no observation for a scene of three"
    unseen_kept = 0
    for k in keys:
        scene, arr = scenes[k], arrays[k]
        observed = {p.track_id for p in scene.pedestrians if p.observed}
        seen = [b.track_id for b in arr.beliefs if b.seen]
        assert sorted(seen) == sorted(observed), (k, seen, observed)
        assert len({b.track_id for b in arr.beliefs}) == len(arr.beliefs), "one belief per track"
        assert arr.refused_tracks == 0 and arr.max_tracks >= 3
        assert arr.header.stamp == scene.header.stamp
        for b in arr.beliefs:
            assert sum(b.probabilities) == pytest.approx(1.0, abs=1e-4)
            assert len(b.hypotheses) == len(b.probabilities)
        unseen_kept += sum(not b.seen for b in arr.beliefs)
        c = cmds[k]
        assert c.action in (-1, 0, 1)
        assert c.brake == (1.0 if c.action == -1 else 0.0)
    # Lock-step: the command of step s-1 is the car action seen at step s.
    for (ep, s), scene in scenes.items():
        if s > 0:
            assert scene.car_action == cmds[(ep, s - 1)].action, (ep, s)
    shield = sum(c.override_kind == ControlCommand.OVERRIDE_SHIELD for c in cmds.values())
    print(f"street over DDS: {len(keys)} steps in {len(f)} episodes, {shield} shield overrides, "
          f"{unseen_kept} kept beliefs of unseen tracks")
    assert shield > 0, "the random test car must have needed the shield"


def test_markers_show_the_scene_and_the_shield(street_run):
    r = street_run
    arrays = r[T_MARKERS]
    # At most one per markers.period_ms (100 ms); lock-step runs far faster.
    assert 0 < len(arrays) < len(r[T_SCENE]) / 2, (len(arrays), len(r[T_SCENE]))
    actions = {ControlCommand.ACCELERATE: "ACCELERATE", ControlCommand.CRUISE: "CRUISE", ControlCommand.BRAKE: "BRAKE"}
    phantom_counts = []
    for a in arrays:
        first, rest = a.markers[0], a.markers[1:]
        assert first.action == Marker.DELETEALL
        assert all(m.header.frame_id == "road" for m in a.markers)
        by_ns = {}
        for m in rest:
            by_ns.setdefault(m.ns, []).append(m)
        count = {ns: len(ms) for ns, ms in by_ns.items()}
        assert count["ego"] == count["command"] == count["occluders"] == count["stop_point"] == count["road"] == 1, count
        assert sorted(m.id for m in by_ns["pedestrians"]) == [0, 1, 2]
        assert sorted(m.id for m in by_ns["beliefs"]) == [0, 1, 2]
        assert all(m.text.startswith(f"#{m.id} ") for m in by_ns["beliefs"])
        van = by_ns["occluders"][0]
        assert (van.pose.position.x, van.scale.x) == pytest.approx((26.25, 5.5))
        # The car is coloured by the command its text names.
        text = by_ns["command"][0].text
        assert text.split(" ")[0] in actions.values(), text
        brake = text.startswith("BRAKE")
        ego = by_ns["ego"][0].color
        assert (ego.r > 0.7 and ego.g < 0.1) == brake, (text, ego)
        assert count.get("conflict_zones", 0) == count.get("reach", 0)
        assert count.get("phantom_zones", 0) == count.get("phantoms", 0)
        phantom_counts.append(count.get("phantoms", 0))
    # Phantoms while the van hides the crossing behind it, none once the car is past.
    assert max(phantom_counts) > 0 and min(phantom_counts) == 0, phantom_counts
