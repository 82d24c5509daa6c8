//! The nodes' logic without DDS: the policy's safety gate, stale-belief
//! fallback and COLA reset; the simulator's lock-step / real-time command
//! bookkeeping and records; the inference core; the summary.

use lkmrl_agent::layout::{slot, ACTOR_LAYOUT, ACTOR_PARAMS, CRITIC_PARAMS};
use lkmrl_agent::{
    ActionSelection, BeliefConfig, CarController, CarPolicy, ColaAdapter, ColaConfig,
    ControllerConfig, GradientBufferWriter, GradientDtype, Normalization, Override, PolicyNet,
    ShieldReason,
};
use lkmrl_msgs::{ControlCommand, Header, Observation as ObsMsg, PedestrianBelief, Time};
use lkmrl_nodes::config::MixOrder;
use lkmrl_nodes::inference_core::{build_filter, InferenceCore, InferenceEvent};
use lkmrl_nodes::policy_core::{
    BeliefError, BeliefUse, PolicyCore, PolicyCoreConfig, PolicyEvent, Staleness,
};
use lkmrl_nodes::report::{percentile, Summary};
use lkmrl_nodes::sim_core::{
    classify_command, pedestrian_agent, CommandMatch, HeldCommand, ModelSchedule, SimCore,
};
use lkmrl_sim::{Action, Env, ScenarioConfig};
use std::time::Duration;

const HYPS: [&str; 4] = ["level0_type1", "level0_type2", "level0_type3", "level1"];

/// An actor that prefers `bias` (BRAKE, CRUISE, ACCELERATE) everywhere.
fn net(bias: [f32; 3]) -> PolicyNet {
    let mut actor = vec![0.0; ACTOR_PARAMS];
    ACTOR_LAYOUT[slot::OUT_BIAS]
        .of_mut(&mut actor)
        .copy_from_slice(&bias);
    PolicyNet::new(actor, vec![0.0; CRITIC_PARAMS], Normalization::identity()).unwrap()
}

fn hyps() -> Vec<String> {
    HYPS.iter().map(|s| s.to_string()).collect()
}

fn core(cola: Option<ColaAdapter>) -> PolicyCore {
    let controller = CarController::new(
        CarPolicy::Network {
            net: net([0.0, 0.0, 3.0]),
            cola,
        },
        &ScenarioConfig::default(),
        ControllerConfig {
            selection: ActionSelection::Greedy,
            seed: 1,
            cola_seed: 2,
            ..ControllerConfig::default()
        },
    )
    .unwrap();
    PolicyCore::new(
        controller,
        hyps(),
        PolicyCoreConfig {
            belief_timeout: Duration::from_millis(100),
            max_belief_lag_steps: 3,
        },
    )
}

fn reason(d: &lkmrl_nodes::policy_core::PolicyDecision, o: &ObsMsg) -> String {
    d.to_command(o).override_reason
}

fn obs(episode: u32, step: u32) -> ObsMsg {
    let env = Env::new(&ScenarioConfig::default());
    let mut e = env.clone();
    let v = e.reset(episode as u64);
    ObsMsg::from_values(
        Header::new(Time::from_nanos(step as i64 * 50_000_000), "road"),
        episode,
        step,
        &v,
    )
}

fn belief(episode: u32, step: u32, probs: [f32; 4]) -> PedestrianBelief {
    PedestrianBelief {
        episode_id: episode,
        step,
        hypotheses: hyps(),
        probabilities: probs.to_vec(),
        most_likely: "level0_type2".into(),
        ..Default::default()
    }
}

#[test]
fn nan_and_out_of_range_observations_brake_with_a_reason() {
    let mut c = core(None);
    let t = Duration::ZERO;
    let mut o = obs(0, 0);
    o.car_speed = f32::NAN;
    let d = c.decide(&o, t);
    assert_eq!(d.action(), Action::Decelerate);
    assert!(d.safety_override());
    assert!(reason(&d, &o).contains("car_speed"), "{}", reason(&d, &o));
    assert_eq!(d.decision.probs, [1.0, 0.0, 0.0]);
    let cmd = d.to_command(&o);
    assert_eq!(
        (cmd.action, cmd.brake, cmd.throttle),
        (ControlCommand::BRAKE, 1.0, 0.0)
    );
    assert_eq!(
        cmd.override_kind,
        ControlCommand::OVERRIDE_INVALID_OBSERVATION
    );
    assert!(matches!(
        c.drain_events().collect::<Vec<_>>().as_slice(),
        [PolicyEvent::FirstOverride {
            step: 0,
            reason: Override::InvalidObservation(_),
            ..
        }]
    ));

    let mut o = obs(0, 1);
    o.car_speed = 17.0; // beyond the car's 15 m/s
    let d = c.decide(&o, t);
    assert!(d.safety_override() && reason(&d, &o).contains("outside"));
    let mut o = obs(0, 2);
    o.ped_action = 0.5; // not an action code... but within [-1, 1]: allowed
    assert!(!c.decide(&o, t).safety_override());
    let mut o = obs(0, 3);
    o.car_action = f32::INFINITY;
    assert!(c.decide(&o, t).safety_override());
    // A pedestrian beyond its bounds is the shield's: an assumption violation.
    let mut o = obs(0, 3);
    o.prev_ped_speed = 7.0;
    let d = c.decide(&o, t);
    assert_eq!(d.action(), Action::Decelerate);
    assert!(matches!(
        d.decision.override_reason,
        Some(Override::Shield(ShieldReason::AssumptionViolation(_)))
    ));
    assert_eq!(
        d.to_command(&o).override_kind,
        ControlCommand::OVERRIDE_ASSUMPTION_VIOLATION
    );
    assert!(matches!(
        c.drain_events().next_back(),
        Some(PolicyEvent::FirstOverride {
            reason: Override::Shield(ShieldReason::AssumptionViolation(_)),
            ..
        })
    ));
    assert_eq!(c.counts().assumption_violations, 1);
    // Counted, logged once per kind and episode.
    let events: Vec<PolicyEvent> = c.drain_events().collect();
    assert!(
        !events
            .iter()
            .any(|e| matches!(e, PolicyEvent::FirstOverride { .. })),
        "{events:?}"
    );
    assert_eq!(c.counts().safety_overrides, 4);
    assert_eq!(c.counts().shield_overrides, 1);

    // A good observation afterwards is decided normally.
    let d = c.decide(&obs(0, 4), t);
    assert!(!d.safety_override());
    assert_eq!(d.action(), Action::Accelerate);
    let cmd = d.to_command(&obs(0, 4));
    assert_eq!((cmd.throttle, cmd.brake), (1.0, 0.0));
    assert_eq!(cmd.override_kind, ControlCommand::OVERRIDE_NONE);
    assert_eq!(cmd.proposed_action, ControlCommand::ACCELERATE);
    assert!((cmd.action_probabilities.iter().sum::<f32>() - 1.0).abs() < 1e-6);
}

/// The policy wants to accelerate; on a collision course the shield brakes
/// and the command says so.
#[test]
fn the_shield_overrides_on_a_collision_course() {
    let mut c = core(None);
    let cfg = ScenarioConfig::default();
    let mut env = Env::new(&cfg);
    env.set_state(lkmrl_sim::WorldState {
        step: 0,
        car_x: 17.4,
        car_speed: 10.0,
        car_action: Action::Cruise,
        ped_y: cfg.car.lane_center_y,
        ped_speed: 0.0,
        ped_action: Action::Cruise,
        ped_wait_steps: 0,
        ped_crossed: false,
    });
    let o = ObsMsg::from_values(Header::default(), 0, 40, &env.observation());
    let d = c.decide(&o, Duration::ZERO);
    assert_eq!(d.action(), Action::Decelerate);
    assert!(matches!(
        d.decision.override_reason,
        Some(Override::Shield(ShieldReason::Envelope { .. }))
    ));
    let cmd = d.to_command(&o);
    assert!(cmd.safety_override);
    assert_eq!(cmd.override_kind, ControlCommand::OVERRIDE_SHIELD);
    assert_eq!(cmd.proposed_action, ControlCommand::ACCELERATE);
    assert!(
        cmd.override_reason.starts_with("shield: "),
        "{}",
        cmd.override_reason
    );
    assert_eq!(c.counts().shield_overrides, 1);
}

#[test]
fn stale_belief_falls_back_to_the_prior_once_per_episode_and_recovers() {
    let mut c = core(None);
    let t0 = Duration::from_secs(5);
    // Early steps without a belief: the prior, silently.
    for step in 0..3 {
        assert_eq!(c.decide(&obs(0, step), t0).belief, BeliefUse::Prior);
    }
    assert!(c.drain_events().next().is_none());
    // Fresh.
    c.on_belief(&belief(0, 3, [0.1, 0.7, 0.1, 0.1]), t0)
        .unwrap();
    assert_eq!(
        c.decide(&obs(0, 4), t0).belief,
        BeliefUse::Fresh { step: 3 }
    );
    // Too old (timeout 100 ms).
    let later = t0 + Duration::from_millis(150);
    let d = c.decide(&obs(0, 5), later);
    assert!(matches!(
        d.belief,
        BeliefUse::Fallback(Staleness::TooOld { .. })
    ));
    assert!(!d.safety_override() && reason(&d, &obs(0, 5)).contains("stale belief"));
    assert!(d.to_command(&obs(0, 5)).belief_fallback);
    // Behind by more than 3 steps (but recent).
    c.on_belief(&belief(0, 5, [0.1, 0.7, 0.1, 0.1]), later)
        .unwrap();
    assert!(matches!(
        c.decide(&obs(0, 9), later).belief,
        BeliefUse::Fallback(Staleness::Behind {
            belief_step: 5,
            step: 9
        })
    ));
    let events: Vec<PolicyEvent> = c.drain_events().collect();
    assert_eq!(
        events
            .iter()
            .filter(|e| matches!(e, PolicyEvent::FallbackStarted { .. }))
            .count(),
        1,
        "warned once: {events:?}"
    );
    // Recovery, reported once.
    c.on_belief(&belief(0, 9, [0.1, 0.7, 0.1, 0.1]), later)
        .unwrap();
    assert!(matches!(
        c.decide(&obs(0, 10), later).belief,
        BeliefUse::Fresh { .. }
    ));
    assert!(matches!(
        c.drain_events().collect::<Vec<_>>().as_slice(),
        [PolicyEvent::BeliefRecovered { step: 10, .. }]
    ));
    // A belief of another episode is stale for this one (past the early steps).
    let d = c.decide(&obs(1, 7), later);
    assert!(matches!(
        d.belief,
        BeliefUse::Fallback(Staleness::OtherEpisode { belief_episode: 0 })
    ));
    assert!(d.new_episode);
    assert_eq!(c.counts().fallback_steps, 3);
}

#[test]
fn malformed_beliefs_are_refused() {
    let mut c = core(None);
    let t = Duration::ZERO;
    let mut b = belief(0, 0, [0.25; 4]);
    b.probabilities.pop();
    assert!(matches!(
        c.on_belief(&b, t),
        Err(BeliefError::Lengths { .. })
    ));
    let mut b = belief(0, 0, [0.25; 4]);
    b.probabilities[1] = f32::NAN;
    assert!(matches!(
        c.on_belief(&b, t),
        Err(BeliefError::BadProbability { .. })
    ));
    let mut b = belief(0, 0, [0.25; 4]);
    b.hypotheses = vec!["a".into(), "b".into(), "c".into(), "d".into()];
    let e = c.on_belief(&b, t).unwrap_err();
    assert!(e.to_string().contains("no weight to any hypothesis"), "{e}");
    // Other order and extra names: mapped by name.
    let b = PedestrianBelief {
        hypotheses: vec!["level1".into(), "other".into(), "level0_type2".into()],
        probabilities: vec![0.5, 0.3, 0.2],
        ..Default::default()
    };
    assert!(c.on_belief(&b, t).is_ok());
}

fn tiny_cola() -> ColaAdapter {
    let mut w = GradientBufferWriter::new(2, GradientDtype::F32, "test").unwrap();
    for h in HYPS {
        w.add_episode(h, &vec![vec![0.5; ACTOR_PARAMS]; 5]).unwrap();
    }
    let base = net([0.0, 0.0, 3.0]);
    ColaAdapter::new(
        base.actor_params(),
        w.finish().unwrap(),
        &HYPS,
        ColaConfig {
            alpha: 0.1,
            window_length: 2,
            draws: 4,
            ..ColaConfig::default()
        },
    )
    .unwrap()
}

#[test]
fn cola_updates_every_window_and_resets_per_episode() {
    let mut c = core(Some(tiny_cola()));
    let t = Duration::ZERO;
    let mut updates = vec![];
    for step in 0..7 {
        updates.push(c.decide(&obs(0, step), t).decision.cola_updates);
    }
    assert_eq!(updates, vec![0, 0, 1, 1, 2, 2, 3]);
    // The adapted actor moved (theta - alpha * 0.5 on every weight).
    let before = c.decide(&obs(0, 7), t).decision.probs;
    let d = c.decide(&obs(1, 0), t);
    assert!(d.new_episode);
    assert_eq!(d.decision.cola_updates, 0, "reset at the new episode");
    assert_ne!(before, d.decision.probs);
    // A restarted simulator (same id, back to step 0) is a new episode too.
    c.decide(&obs(1, 1), t);
    c.decide(&obs(1, 2), t);
    assert!(c.decide(&obs(1, 0), t).new_episode);
}

#[test]
fn lockstep_command_classification() {
    let cmd = |e, s| ControlCommand {
        episode_id: e,
        step: s,
        ..Default::default()
    };
    assert_eq!(classify_command(&cmd(2, 5), 2, 5), CommandMatch::Current);
    assert_eq!(classify_command(&cmd(2, 4), 2, 5), CommandMatch::Late);
    assert_eq!(classify_command(&cmd(2, 6), 2, 5), CommandMatch::Early);
    assert_eq!(
        classify_command(&cmd(1, 5), 2, 5),
        CommandMatch::OtherEpisode
    );
}

#[test]
fn realtime_holds_the_latest_command() {
    let cmd = |e, s, a| ControlCommand {
        episode_id: e,
        step: s,
        action: a,
        ..Default::default()
    };
    let mut h = HeldCommand::default();
    // Nothing yet: the default, a missed deadline.
    assert_eq!(
        h.at_tick(0, 0, Action::Decelerate),
        (Action::Decelerate, false)
    );
    assert!(h.offer(&cmd(0, 0, 1), 0));
    assert_eq!(
        h.at_tick(0, 0, Action::Decelerate),
        (Action::Accelerate, true)
    );
    // The next tick without a command for step 1: held, but missed.
    assert_eq!(
        h.at_tick(0, 1, Action::Decelerate),
        (Action::Accelerate, false)
    );
    assert!(!h.offer(&cmd(1, 1, 0), 0), "other episode");
    assert!(!h.offer(&cmd(0, 1, 7), 0), "unknown action code");
    assert!(h.offer(&cmd(0, 2, -1), 0));
    assert!(!h.offer(&cmd(0, 1, 0), 0), "older than the one held");
    assert_eq!(h.at_tick(0, 2, Action::Cruise), (Action::Decelerate, true));
    assert_eq!(h.at_tick(1, 0, Action::Cruise), (Action::Cruise, false));
}

#[test]
fn model_schedule_cycles_or_draws() {
    let models: Vec<String> = HYPS.iter().map(|s| s.to_string()).collect();
    let s = ModelSchedule::new("mix", &models, MixOrder::Cycle, 0);
    assert_eq!(
        (0..5).map(|k| s.model(k)).collect::<Vec<_>>(),
        vec![HYPS[0], HYPS[1], HYPS[2], HYPS[3], HYPS[0]]
    );
    let r = ModelSchedule::new("mix", &models, MixOrder::Random, 3);
    let drawn: Vec<&str> = (0..40).map(|k| r.model(k)).collect();
    assert_eq!(
        drawn,
        (0..40).map(|k| r.model(k)).collect::<Vec<_>>(),
        "seeded"
    );
    for h in HYPS {
        assert!(drawn.contains(&h), "{h} never drawn in 40 episodes");
    }
    let one = ModelSchedule::new("level0_type3", &models, MixOrder::Random, 3);
    assert!((0..5).all(|k| one.model(k) == "level0_type3"));
}

#[test]
fn sim_core_runs_an_episode_and_reports_it() {
    let cfg = ScenarioConfig::default();
    let mut sim = SimCore::new(&cfg);
    let ped = pedestrian_agent("level0_type2", &cfg, None).unwrap();
    assert!(pedestrian_agent("level1", &cfg, None).is_err());
    sim.begin(3, 42, "level0_type2", ped);
    let first = sim.observation_msg();
    assert_eq!((first.episode_id, first.step), (3, 0));
    assert_eq!(first.values()[..6], first.values()[6..]);
    let status = sim.status_msg();
    assert_eq!(status.outcome, lkmrl_msgs::EpisodeStatus::RUNNING);
    let mut n = 0;
    while sim.step(Action::Accelerate).is_none() {
        n += 1;
        assert!(n < 1000);
    }
    let status = sim.status_msg();
    assert_ne!(status.outcome, lkmrl_msgs::EpisodeStatus::RUNNING);
    assert_eq!(status.pedestrian_model, "level0_type2");
    let record = sim.finish_record();
    assert_eq!(record.steps, status.step);
    assert_eq!(record.episode_id, 3);
    assert!(["collision", "arrived", "timeout"].contains(&record.outcome.as_str()));
    // Seeded: the same episode again gives the same record.
    let ped = pedestrian_agent("level0_type2", &cfg, None).unwrap();
    sim.begin(3, 42, "level0_type2", ped);
    while sim.step(Action::Accelerate).is_none() {}
    assert_eq!(sim.finish_record(), record);
}

#[test]
fn inference_core_resets_per_episode_and_notes_skips() {
    let cfg = ScenarioConfig::default();
    let names: Vec<String> = HYPS[..3].iter().map(|s| s.to_string()).collect();
    assert!(build_filter(&hyps(), None, BeliefConfig::default(), &cfg).is_err());
    let filter = build_filter(&names, None, BeliefConfig::default(), &cfg).unwrap();
    let mut core = InferenceCore::new(filter);
    let (b, events) = core.on_observation(&obs(0, 0));
    assert_eq!(events, vec![InferenceEvent::NewEpisode { episode: 0 }]);
    assert_eq!(b.hypotheses, names);
    assert!((b.entropy - 3f32.ln()).abs() < 1e-5);
    assert!(b.note.contains("first observation"), "{}", b.note);
    let mut bad = obs(0, 1);
    bad.ped_speed = f32::NAN;
    let (b, events) = core.on_observation(&bad);
    assert!(matches!(
        events.as_slice(),
        [InferenceEvent::NonFinite { step: 1, .. }]
    ));
    assert!(b.note.contains("skipped"));
    let (_, events) = core.on_observation(&obs(1, 0));
    assert_eq!(events, vec![InferenceEvent::NewEpisode { episode: 1 }]);
}

#[test]
fn percentiles_and_summary() {
    assert_eq!(percentile(&[], 0.5), None);
    let v: Vec<f64> = (1..=100).map(f64::from).collect();
    assert_eq!(percentile(&v, 0.5), Some(50.0));
    assert_eq!(percentile(&v, 0.99), Some(99.0));
    assert_eq!(percentile(&v, 1.0), Some(100.0));
    assert_eq!(percentile(&[f64::NAN, 3.0], 0.5), Some(3.0));

    let rec = |id, model: &str, outcome: &str, t: Option<f64>| lkmrl_nodes::report::EpisodeRecord {
        episode_id: id,
        pedestrian_model: model.into(),
        outcome: outcome.into(),
        steps: 100,
        time_to_destination: t,
        beliefs: 10,
        beliefs_correct: 5,
        final_belief: Some(model.into()),
        decision_latency_us: vec![10.0, 20.0],
        ..Default::default()
    };
    let s = Summary::new(
        "lockstep",
        2.0,
        vec![
            rec(0, "level0_type1", "collision", None),
            rec(1, "level0_type1", "arrived", Some(5.0)),
            rec(2, "level1", "arrived", Some(7.0)),
        ],
    );
    assert_eq!(s.rows.len(), 2);
    assert!((s.total.collision_rate - 1.0 / 3.0).abs() < 1e-12);
    assert_eq!(s.total.mean_time_to_destination, Some(6.0));
    assert_eq!(s.total.belief_accuracy, Some(0.5));
    assert_eq!(s.total.final_belief_accuracy, Some(1.0));
    assert_eq!(s.steps_per_second, 150.0);
    let table = s.table();
    assert!(
        table.contains("level0_type1") && table.contains("collision rate 33.3%"),
        "{table}"
    );
    let line = s.episodes[0].line();
    assert!(
        line.contains("COLLISION") && line.contains("acc  50%"),
        "{line}"
    );
}
