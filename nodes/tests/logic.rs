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
use lkmrl_nodes::config::{MixOrder, PedModel};
use lkmrl_nodes::inference_core::{build_filter, InferenceCore, InferenceEvent};
use lkmrl_nodes::policy_core::{
    BeliefError, BeliefUse, PolicyCore, PolicyCoreConfig, PolicyEvent, Source, Staleness,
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
    core_waiting(cola, BELIEF_WAIT)
}

fn core_waiting(cola: Option<ColaAdapter>, belief_wait: Duration) -> PolicyCore {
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
            belief_wait,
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
    let mut o = obs(0, 4);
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
    let d = c.decide(&obs(0, 5), t);
    assert!(!d.safety_override());
    assert_eq!(d.action(), Action::Accelerate);
    let cmd = d.to_command(&obs(0, 5));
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

/// Duplicates are answered again without a second COLA step; older steps
/// and steps of an episode already left brake and change nothing.
#[test]
fn duplicate_and_out_of_order_observations_change_nothing() {
    let mut c = core(Some(tiny_cola()));
    let t = Duration::ZERO;
    for step in 0..3 {
        c.decide(&obs(5, step), t);
    }
    assert_eq!(c.controller().cola_updates(), 1);
    // Step 2 again, ten times: the same command, still one update.
    let first = c.decide(&obs(5, 2), t);
    for _ in 0..10 {
        let again = c.decide(&obs(5, 2), t);
        assert_eq!(again, first);
        assert!(!again.new_episode);
    }
    assert_eq!(c.controller().cola_updates(), 1);
    assert_eq!(c.counts().duplicates, 11);
    // An earlier step: BRAKE with the reason, no state change.
    let old = c.decide(&obs(5, 1), t);
    assert_eq!(old.action(), Action::Decelerate);
    assert_eq!(
        old.to_command(&obs(5, 1)).override_kind,
        ControlCommand::OVERRIDE_OUT_OF_ORDER
    );
    assert!(matches!(
        old.decision.override_reason,
        Some(Override::OutOfOrder {
            episode: 5,
            step: 1,
            latest_episode: 5,
            latest_step: 2
        })
    ));
    assert_eq!(c.controller().cola_updates(), 1);
    // The next step continues the episode: the update count goes on.
    assert_eq!(c.decide(&obs(5, 3), t).decision.cola_updates, 1);
    assert_eq!(c.decide(&obs(5, 4), t).decision.cola_updates, 2);
    // A far-future step of the same episode is the next one it sees.
    assert!(!c.decide(&obs(5, 400), t).new_episode);

    // Episode 6 starts; late steps of 5 interleaved with it brake and do
    // not reset 6's adapter.
    assert!(c.decide(&obs(6, 0), t).new_episode);
    c.decide(&obs(6, 1), t);
    c.decide(&obs(6, 2), t);
    assert_eq!(c.controller().cola_updates(), 1);
    for late in [401, 402, 403] {
        let d = c.decide(&obs(5, late), t);
        assert!(!d.new_episode);
        assert_eq!(d.action(), Action::Decelerate);
    }
    assert_eq!(c.controller().cola_updates(), 1, "episode 6 was not reset");
    assert_eq!(c.decide(&obs(6, 3), t).decision.cola_updates, 1);
    assert_eq!(c.decide(&obs(6, 4), t).decision.cola_updates, 2);
    assert_eq!(c.counts().out_of_order, 4);
    // A restart at step 0 of an id seen before is a new episode, not stale.
    assert!(c.decide(&obs(5, 0), t).new_episode);
}

const BELIEF_WAIT: Duration = Duration::from_millis(5);

#[test]
fn a_belief_is_waited_for_by_step() {
    let mut c = core(None);
    let t = Duration::from_millis(700);
    // Until when an observation received at t waits (None: decide now).
    let deadline =
        |c: &PolicyCore, episode, step| c.belief_deadline(Source::Observation, episode, step, t);
    let waits = Some(t + BELIEF_WAIT);
    assert_eq!(deadline(&c, 0, 0), waits);
    c.on_belief(&belief(0, 3, [0.25; 4]), t).unwrap();
    assert_eq!((deadline(&c, 0, 3), deadline(&c, 0, 2)), (None, None));
    assert_eq!((deadline(&c, 0, 4), deadline(&c, 1, 0)), (waits, waits));
    // The scene topic waits for the per-track beliefs, not for this one.
    assert_eq!(c.belief_deadline(Source::Scene, 0, 3, t), waits);
    // An array of step 0 is not the array of step 3.
    c.on_beliefs(
        &lkmrl_msgs::PedestrianBeliefArray {
            episode_id: 0,
            step: 0,
            ..Default::default()
        },
        t,
    )
    .unwrap();
    assert_eq!(c.belief_deadline(Source::Scene, 0, 3, t), waits);
    // A simulator restarted with the same episode id: the old run's belief
    // of step 3 is not the new run's belief of step 0.
    for step in 0..4 {
        c.decide(&obs(0, step), t);
    }
    assert_eq!(deadline(&c, 0, 0), waits);
    let d = c.decide(&obs(0, 0), t);
    assert!(d.new_episode);
    assert_eq!(d.belief, BeliefUse::Prior);
    c.on_belief(&belief(0, 0, [0.25; 4]), t).unwrap();
    assert_eq!(deadline(&c, 0, 0), None);
    // The scene of a step decided from its observation is a copy: no
    // decision is coming, nothing to wait for.
    assert_eq!(c.belief_deadline(Source::Scene, 0, 1, t), waits);
    c.decide(&obs(0, 1), t);
    assert_eq!(c.belief_deadline(Source::Scene, 0, 1, t), None);
    assert_eq!(c.belief_deadline(Source::Scene, 0, 2, t), waits);
    // No wait configured: every input is decided at once.
    let mut c = core_waiting(None, Duration::ZERO);
    c.on_belief(&belief(0, 3, [0.25; 4]), t).unwrap();
    assert_eq!(deadline(&c, 0, 4), None);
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
fn realtime_holds_a_command_for_its_steps_then_its_plan() {
    // ACCELERATE verified under the stop plan, covering 1 step (latency 1).
    let cmd = |e, s, a, plan, hold| ControlCommand {
        episode_id: e,
        step: s,
        action: a,
        plan_action: plan,
        hold_steps: hold,
        ..Default::default()
    };
    let mut h = HeldCommand::default();
    // Nothing yet: the default, a missed deadline.
    assert_eq!(
        h.at_tick(0, 0, Action::Decelerate),
        (Action::Decelerate, false)
    );
    assert!(h.offer(&cmd(0, 0, 1, -1, 1), 0));
    assert_eq!(
        h.at_tick(0, 0, Action::Decelerate),
        (Action::Accelerate, true)
    );
    // The next ticks without a fresh command: the stop plan's BRAKE, not
    // the stale ACCELERATE (the 2026-12-17 real-time collision), missed.
    for step in 1..5 {
        assert_eq!(
            h.at_tick(0, step, Action::Cruise),
            (Action::Decelerate, false),
            "step {step}"
        );
    }
    // The clear plan continues with ACCELERATE; a command covering 2 steps
    // (latency 2) holds for one more first.
    assert!(h.offer(&cmd(0, 5, 0, 1, 2), 0));
    assert_eq!(h.at_tick(0, 5, Action::Decelerate), (Action::Cruise, true));
    assert_eq!(h.at_tick(0, 6, Action::Decelerate), (Action::Cruise, false));
    assert_eq!(
        h.at_tick(0, 7, Action::Decelerate),
        (Action::Accelerate, false)
    );
    assert!(!h.offer(&cmd(1, 8, 0, -1, 1), 0), "other episode");
    assert!(!h.offer(&cmd(0, 8, 7, -1, 1), 0), "unknown action code");
    assert!(h.offer(&cmd(0, 9, 1, 5, 0), 0));
    assert!(!h.offer(&cmd(0, 8, 0, -1, 1), 0), "older than the one held");
    assert_eq!(h.at_tick(0, 9, Action::Cruise), (Action::Accelerate, true));
    // An unknown plan code brakes; hold_steps 0 (a sender that filled
    // neither field) is 1 step, then BRAKE, not its plan_action 0 (CRUISE).
    assert_eq!(
        h.at_tick(0, 10, Action::Cruise),
        (Action::Decelerate, false)
    );
    assert!(h.offer(&cmd(0, 11, 1, 0, 0), 0));
    assert_eq!(h.at_tick(0, 11, Action::Cruise), (Action::Accelerate, true));
    assert_eq!(
        h.at_tick(0, 12, Action::Cruise),
        (Action::Decelerate, false)
    );
    assert_eq!(h.at_tick(1, 0, Action::Cruise), (Action::Cruise, false));
}

#[test]
fn model_schedule_cycles_or_draws() {
    let models = PedModel::ALL.to_vec();
    let s = ModelSchedule::new(models.clone(), MixOrder::Cycle, 0);
    assert_eq!(
        (0..5).map(|k| s.model(k).name()).collect::<Vec<_>>(),
        vec![HYPS[0], HYPS[1], HYPS[2], HYPS[3], HYPS[0]]
    );
    let r = ModelSchedule::new(models, MixOrder::Random, 3);
    let drawn: Vec<&str> = (0..40).map(|k| r.model(k).name()).collect();
    assert_eq!(
        drawn,
        (0..40).map(|k| r.model(k).name()).collect::<Vec<_>>(),
        "seeded"
    );
    for h in HYPS {
        assert!(drawn.contains(&h), "{h} never drawn in 40 episodes");
    }
    let one = ModelSchedule::new(vec![PedModel::Level0Type3], MixOrder::Random, 3);
    assert!((0..5).all(|k| one.model(k) == PedModel::Level0Type3));
}

#[test]
fn sim_core_runs_an_episode_and_reports_it() {
    let cfg = ScenarioConfig::default();
    let mut sim = SimCore::new(&cfg);
    let model = PedModel::Level0Type2.sim_model();
    let ped = pedestrian_agent(model, &cfg, None).unwrap();
    assert!(pedestrian_agent(PedModel::Level1.sim_model(), &cfg, None).is_err());
    sim.begin(3, 42, PedModel::Level0Type2, vec![(model, ped)]);
    let first = sim
        .observation_msg()
        .expect("one pedestrian: an observation");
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
    // The record's outcome is the final status's.
    let outcome = match status.outcome {
        lkmrl_msgs::EpisodeStatus::COLLISION => "collision",
        lkmrl_msgs::EpisodeStatus::ARRIVED => "arrived",
        lkmrl_msgs::EpisodeStatus::TIMEOUT => "timeout",
        other => panic!("final status {other}"),
    };
    assert_eq!(record.outcome.name(), outcome);
    // Seeded: the same episode again gives the same record.
    let ped = pedestrian_agent(model, &cfg, None).unwrap();
    sim.begin(3, 42, PedModel::Level0Type2, vec![(model, ped)]);
    while sim.step(Action::Accelerate).is_none() {}
    assert_eq!(sim.finish_record(), record);
}

#[test]
fn inference_core_resets_per_episode_and_notes_skips() {
    let cfg = ScenarioConfig::default();
    let names: Vec<String> = HYPS[..3].iter().map(|s| s.to_string()).collect();
    assert!(build_filter(&PedModel::ALL, None, BeliefConfig::default(), &cfg).is_err());
    let filter = build_filter(&PedModel::ALL[..3], None, BeliefConfig::default(), &cfg).unwrap();
    let mut core = InferenceCore::new(filter);
    let (b, events) = core.on_observation(&obs(0, 0));
    let b = b.unwrap();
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
    assert!(b.unwrap().note.contains("skipped"));
    let (_, events) = core.on_observation(&obs(1, 0));
    assert_eq!(events, vec![InferenceEvent::NewEpisode { episode: 1 }]);
    // Duplicates: the same belief, no second update; older steps: none.
    core.on_observation(&obs(1, 1));
    let (once, _) = core.on_observation(&obs(1, 2));
    let updates = core.filter().update_count();
    let (again, events) = core.on_observation(&obs(1, 2));
    let (once, again) = (once.unwrap(), again.unwrap());
    assert!(events.is_empty());
    assert_eq!(core.filter().update_count(), updates);
    assert_eq!(again.probabilities, once.probabilities);
    assert!(again.note.contains("duplicate"), "{}", again.note);
    let (none, events) = core.on_observation(&obs(1, 1));
    assert!(none.is_none());
    assert_eq!(
        events,
        vec![InferenceEvent::OutOfOrder {
            episode: 1,
            step: 1,
            latest: (1, 2)
        }]
    );
    // An interleaved step of episode 0 (left) does not reset episode 1.
    let (none, events) = core.on_observation(&obs(0, 9));
    assert!(none.is_none() && matches!(events[..], [InferenceEvent::OutOfOrder { .. }]));
    assert_eq!(core.filter().update_count(), updates);
}

/// A superseded observation still updates the filter (`absorb`): the belief
/// of the newest one is the belief a node answering every step publishes.
#[test]
fn absorbed_observations_keep_the_belief_exact() {
    let cfg = ScenarioConfig::default();
    let filter = || build_filter(&PedModel::ALL[..3], None, BeliefConfig::default(), &cfg).unwrap();
    let mut env = Env::new(&cfg);
    let mut stream = vec![env.reset(5)];
    for _ in 0..30 {
        env.step(Action::Cruise, Action::Accelerate);
        stream.push(env.observation());
    }
    let msgs: Vec<ObsMsg> = stream
        .iter()
        .enumerate()
        .map(|(k, v)| ObsMsg::from_values(Header::new(Time::from_nanos(0), "road"), 3, k as u32, v))
        .collect();
    let (mut every, mut newest) = (InferenceCore::new(filter()), InferenceCore::new(filter()));
    let answered: Vec<PedestrianBelief> = msgs
        .iter()
        .map(|o| every.on_observation(o).0.unwrap())
        .collect();
    let (last, superseded) = msgs.split_last().unwrap();
    for o in superseded {
        newest.absorb(o);
    }
    let belief = newest.on_observation(last).0.unwrap();
    let want = answered.last().unwrap();
    assert_eq!(belief.probabilities, want.probabilities);
    assert_eq!((belief.updates, belief.step), (want.updates, want.step));
    assert!(
        belief.updates >= 10,
        "the stream was informative: {}",
        belief.updates
    );
    assert_eq!(newest.counts(), every.counts());
}

#[test]
fn percentiles_and_summary() {
    assert_eq!(percentile(&[], 0.5), None);
    let v: Vec<f64> = (1..=100).map(f64::from).collect();
    assert_eq!(percentile(&v, 0.5), Some(50.0));
    assert_eq!(percentile(&v, 0.99), Some(99.0));
    assert_eq!(percentile(&v, 1.0), Some(100.0));
    assert_eq!(percentile(&[f64::NAN, 3.0], 0.5), Some(3.0));

    use lkmrl_nodes::report::EpisodeOutcome;
    let rec = |id, model: &str, outcome, t: Option<f64>| lkmrl_nodes::report::EpisodeRecord {
        episode_id: id,
        pedestrian_model: model.into(),
        outcome,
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
            rec(0, "level0_type1", EpisodeOutcome::Collision, None),
            rec(1, "level0_type1", EpisodeOutcome::Arrived, Some(5.0)),
            rec(2, "level1", EpisodeOutcome::Arrived, Some(7.0)),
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

/// The simulator run as a state machine, driven without DDS.
mod sim_run {
    use super::*;
    use lkmrl_msgs::EpisodeStatus;
    use lkmrl_nodes::config::{PedestrianChoice, SimulatorParams};
    use lkmrl_nodes::report::EpisodeOutcome;
    use lkmrl_nodes::sim_core::{Output, SimRun};

    fn params(mode: SimMode) -> SimulatorParams {
        SimulatorParams {
            mode,
            episodes: 2,
            pedestrian_model: PedestrianChoice::Model(PedModel::Level0Type3),
            step_timeout_ms: 100,
            rate_hz: 20.0,
            status_period_steps: 0,
            final_drain_ms: 0,
            ..SimulatorParams::default()
        }
    }

    fn observations(out: &[Output]) -> Vec<(u32, u32)> {
        out.iter()
            .filter_map(|o| match o {
                Output::Observation(m) => Some((m.episode_id, m.step)),
                _ => None,
            })
            .collect()
    }

    fn answer(o: &(u32, u32), action: i8) -> ControlCommand {
        ControlCommand {
            episode_id: o.0,
            step: o.1,
            action,
            ..Default::default()
        }
    }

    use lkmrl_nodes::config::SimMode;

    #[test]
    fn lockstep_steps_on_each_command_and_brakes_on_a_missed_deadline() {
        let mut run =
            SimRun::new(&params(SimMode::Lockstep), ScenarioConfig::default(), None).unwrap();
        let mut out = Vec::new();
        let ms = Duration::from_millis;
        run.start(ms(0), &mut out);
        assert!(matches!(out[0], Output::Status(ref s) if s.outcome == EpisodeStatus::RUNNING));
        assert_eq!(observations(&out), vec![(0, 0)]);
        assert_eq!(run.deadline(), Some(ms(100)));
        out.clear();
        // A command of another step or episode is not the one waited for.
        run.on_command(&answer(&(0, 5), 1), ms(1), &mut out);
        run.on_command(&answer(&(7, 0), 1), ms(1), &mut out);
        assert!(out.is_empty());
        assert_eq!(run.other_episode_commands(), 1);
        run.on_command(&answer(&(0, 0), 1), ms(2), &mut out);
        assert_eq!(observations(&out), vec![(0, 1)]);
        assert_eq!(run.deadline(), Some(ms(102)));
        out.clear();
        // Nothing by the deadline: a missed deadline, the default (brake).
        run.on_deadline(ms(102), &mut out);
        assert_eq!(observations(&out), vec![(0, 2)]);
        assert!(out.iter().any(
            |o| matches!(o, Output::Log(l, m) if *l == tracing::Level::WARN && m.contains("missed deadline"))
        ));
        // An unknown action code is applied as the default and counted.
        out.clear();
        run.on_command(&answer(&(0, 2), 5), ms(103), &mut out);
        assert!(out
            .iter()
            .any(|o| matches!(o, Output::Log(_, m) if m.contains("unknown action code"))));
        // Drive both episodes to their ends with ACCELERATE.
        let mut t = 104;
        let mut done = Vec::new();
        while !run.is_done() {
            let last = *observations(&out).last().unwrap();
            out.clear();
            run.on_command(&answer(&last, 1), ms(t), &mut out);
            t += 1;
            done.extend(out.iter().filter_map(|o| match o {
                Output::EpisodeDone(r) => Some(r.clone()),
                _ => None,
            }));
            if run.is_done() {
                break;
            }
        }
        assert_eq!(done.len(), 2);
        assert_eq!(done[0].missed_deadlines, 2);
        assert_eq!(done[1].missed_deadlines, 0);
        assert!(done
            .iter()
            .all(|r| r.outcome != EpisodeOutcome::Interrupted));
        let summary = run.summary(1.0);
        assert_eq!(summary.total.episodes, 2);
        assert_eq!(summary.total.missed_deadlines, 2);
    }

    #[test]
    fn realtime_holds_the_latest_command_and_reports_lag() {
        let mut run =
            SimRun::new(&params(SimMode::Realtime), ScenarioConfig::default(), None).unwrap();
        let mut out = Vec::new();
        let ms = Duration::from_millis;
        run.start(ms(0), &mut out);
        assert_eq!(run.deadline(), Some(ms(50)));
        run.on_command(&answer(&(0, 0), 1), ms(3), &mut out);
        out.clear();
        run.on_deadline(ms(50), &mut out);
        assert_eq!(observations(&out), vec![(0, 1)]);
        assert_eq!(run.deadline(), Some(ms(100)));
        // No command for step 1: the held one applies, a missed deadline;
        // the loop 300 ms late skips ahead and says so.
        out.clear();
        run.on_deadline(ms(400), &mut out);
        assert!(out.iter().any(
            |o| matches!(o, Output::Log(l, m) if *l == tracing::Level::WARN && m.contains("behind"))
        ));
        assert_eq!(run.deadline(), Some(ms(450)));
        out.clear();
        run.stop(ms(401), &mut out);
        let record = out
            .iter()
            .find_map(|o| match o {
                Output::EpisodeDone(r) => Some(r.clone()),
                _ => None,
            })
            .unwrap();
        assert_eq!(record.outcome, EpisodeOutcome::Interrupted);
        assert_eq!(record.missed_deadlines, 1);
        assert!(run.is_done());
    }

    #[test]
    fn gaps_and_drain_are_deadlines_too() {
        let mut p = params(SimMode::Lockstep);
        p.episode_gap_ms = 30;
        p.final_drain_ms = 20;
        p.episodes = 2;
        let mut run = SimRun::new(&p, ScenarioConfig::default(), None).unwrap();
        let mut out = Vec::new();
        let ms = Duration::from_millis;
        run.start(ms(0), &mut out);
        let mut t = 0u64;
        let mut gaps = 0;
        while !run.is_done() {
            let deadline = run.deadline().unwrap();
            let before = observations(&out).last().copied();
            out.clear();
            match before {
                Some(o) => run.on_command(&answer(&o, 1), ms(t), &mut out),
                None => {
                    // In a pause: only its end moves the run on.
                    gaps += 1;
                    t = deadline.as_millis() as u64;
                    run.on_deadline(deadline, &mut out);
                }
            }
            t += 1;
        }
        assert_eq!(
            gaps, 2,
            "one gap between the episodes, one drain after them"
        );
        // A belief for a finished episode still counts (late delivery).
        run.on_belief(&belief(1, 3, [0.1, 0.1, 0.7, 0.1]));
        let s = run.summary(1.0);
        assert_eq!(s.episodes.len(), 2);
        assert_eq!(s.episodes[1].beliefs, 1);
    }

    /// `episodes: 0` runs for ever: what the run holds must not grow with
    /// the episodes (the rows aggregate, the list keeps the latest, late
    /// beliefs are taken for two episodes). 3000 episodes of about 110
    /// steps, each answered with a command carrying a latency and a belief.
    #[test]
    fn endless_runs_hold_bounded_memory() {
        use lkmrl_nodes::report::{LATENCY_SAMPLES, LISTED_EPISODES};
        let mut p = params(SimMode::Lockstep);
        p.episodes = 0;
        p.pedestrian_model = PedestrianChoice::Mix;
        p.mix_models = vec![
            PedModel::Level0Type1,
            PedModel::Level0Type2,
            PedModel::Level0Type3,
        ];
        let mut run = SimRun::new(&p, ScenarioConfig::default(), None).unwrap();
        let mut out = Vec::new();
        let us = Duration::from_micros;
        let mut t = 0u64;
        run.start(us(t), &mut out);
        let (mut episodes, mut steps, mut episode_steps) = (0u64, 0u64, 0u64);
        let mut retained_at_1000 = 0;
        while episodes < 3000 {
            let last = *observations(&out).last().unwrap();
            for o in &out {
                if let Output::EpisodeDone(r) = o {
                    episodes += 1;
                    episode_steps += r.steps as u64;
                }
            }
            if episodes == 1000 && retained_at_1000 == 0 {
                retained_at_1000 = run.retained();
            }
            out.clear();
            run.on_belief(&belief(last.0, last.1, [0.1, 0.1, 0.7, 0.1]));
            let mut cmd = answer(&last, 1);
            cmd.decision_latency_us = 10.0 + (steps % 7) as f32;
            t += 100;
            steps += 1;
            run.on_command(&cmd, us(t), &mut out);
        }
        let held = run.retained();
        // Two latency reservoirs per row (3 models + all), the listed
        // records, and a few episodes still taking beliefs.
        let bound = 2 * 4 * LATENCY_SAMPLES + LISTED_EPISODES + 16;
        lkmrl_agent::test_support::report_totals(
            "endless_run_memory",
            &format!("endless run: {episodes} episodes, {steps} steps, held {retained_at_1000} entries at 1000 episodes, {held} at 3000 (bound {bound})"),
        );
        assert!(held <= bound, "{held} > {bound}");
        let s = run.summary(1.0);
        assert_eq!(s.total.episodes as u64, episodes);
        assert_eq!(s.steps, episode_steps);
        assert_eq!(s.episodes.len(), LISTED_EPISODES);
        assert_eq!(
            s.earlier_episodes_omitted,
            episodes - LISTED_EPISODES as u64
        );
        assert_eq!(s.episodes.last().unwrap().episode_id as u64, episodes - 1);
        // Every belief names level0_type2, one of the 3 models in the cycle.
        let acc = s.total.final_belief_accuracy.unwrap();
        assert!((acc - 1.0 / 3.0).abs() < 1e-9, "{acc}");
        let row = s
            .rows
            .iter()
            .find(|r| r.pedestrian_model == "level0_type2")
            .unwrap();
        assert_eq!(row.belief_accuracy, Some(1.0));
        let p50 = s.total.decision_latency_p50_us.unwrap();
        assert!((10.0..=16.0).contains(&p50), "{p50}");
    }
}

/// The `/diagnostics` reporters fed from the cores (no DDS).
mod diagnostics {
    use super::*;
    use lkmrl_msgs::{DiagnosticArray, DiagnosticStatus};
    use lkmrl_nodes::config::{DiagnosticsParams, PolicyDiagnosticsParams};
    use lkmrl_nodes::diagnostics::{
        render_statuses, InferenceDiagnostics, LatencyWindow, ManagedView, PeerReports,
        PolicyDiagnostics, Reporter, SimView, SimulatorDiagnostics, ERROR, OK, STALE, WARN,
    };
    use lkmrl_nodes::lifecycle::{ModelFile, StateId};
    use lkmrl_nodes::sim_core::SimProgress;

    fn view(state: StateId) -> ManagedView<'static> {
        ManagedView {
            state,
            configured: !matches!(state, StateId::Unconfigured | StateId::Finalized),
            autostart: true,
            last_failure: None,
            models: &[],
            ignored_total: 0,
            output: "commands",
        }
    }

    fn find<'a>(statuses: &'a [DiagnosticStatus], name: &str) -> &'a DiagnosticStatus {
        statuses
            .iter()
            .find(|s| s.name == name)
            .unwrap_or_else(|| panic!("no status {name}: {statuses:?}"))
    }

    fn value<'a>(s: &'a DiagnosticStatus, key: &str) -> &'a str {
        s.values
            .iter()
            .find(|kv| kv.key == key)
            .map(|kv| kv.value.as_str())
            .unwrap_or_else(|| panic!("{}: no key {key}: {:?}", s.name, s.values))
    }

    /// An observation of a car at `x` (m) doing `v` m/s and a pedestrian at
    /// `y` walking at `ped_v` (t-1 half consistent).
    fn scene(episode: u32, step: u32, x: f32, v: f32, y: f32, ped_v: f32) -> ObsMsg {
        let (px, py) = (x - v * 0.05, y - ped_v * 0.05);
        let values = [
            60.0 - x,
            5.0 - y,
            v,
            ped_v,
            0.0,
            0.0,
            60.0 - px,
            5.0 - py,
            v,
            ped_v,
            0.0,
            0.0,
        ];
        ObsMsg::from_values(Header::default(), episode, step, &values)
    }

    fn policy_reporter() -> PolicyDiagnostics {
        PolicyDiagnostics::new("/lkmrl/policy", &PolicyDiagnosticsParams::default())
    }

    #[test]
    fn policy_statuses_names_levels_and_keys() {
        let mut c = core(None);
        let mut r = policy_reporter();
        let t0 = Duration::from_secs(10);
        // Fresh belief, two decisions far from the crossing.
        c.on_belief(&belief(0, 0, [0.1, 0.7, 0.1, 0.1]), t0)
            .unwrap();
        for step in 0..2 {
            let at = t0 + Duration::from_millis(10);
            c.decide(&scene(0, step, 2.0, 8.0, -5.0, 0.0), at);
            r.record_decision(100.0 + step as f64 * 100.0, at);
        }
        let s = r.report(
            &view(StateId::Active),
            Some(&c),
            t0 + Duration::from_millis(20),
        );
        let names: Vec<&str> = s.iter().map(|s| s.name.as_str()).collect();
        // The names are the interface (docs/nodes.md): spelled out here.
        assert_eq!(
            names,
            [
                "lkmrl_policy: lifecycle",
                "lkmrl_policy: models",
                "lkmrl_policy: belief",
                "lkmrl_policy: safety shield",
                "lkmrl_policy: deadlines",
                "lkmrl_policy: decision latency",
                "lkmrl_policy: cola",
                "lkmrl_policy: load",
            ]
        );
        assert!(s.iter().all(|s| s.hardware_id == "/lkmrl/policy"));
        assert!(s.iter().all(|s| s.level == OK), "{}", render_statuses(&s));
        let b = find(&s, "lkmrl_policy: belief");
        assert_eq!(value(b, "decisions"), "2");
        assert_eq!(value(b, "fallback_steps"), "0");
        assert_eq!(value(b, "belief_age_ms"), "20");
        assert_eq!(value(b, "belief_age_at_last_decision_ms"), "10");
        assert_eq!(b.message, "fresh: 10 ms old at the last decision");
        assert_eq!(value(b, "belief_episode"), "0");
        let l = find(&s, "lkmrl_policy: decision latency");
        assert_eq!(value(l, "samples"), "2");
        assert_eq!(value(l, "p50_us"), "100.0");
        assert_eq!(value(l, "p99_us"), "200.0");
        // An empty next period: idle, totals kept, latency window emptied.
        let s = r.report(
            &view(StateId::Active),
            Some(&c),
            t0 + Duration::from_secs(1),
        );
        let b = find(&s, "lkmrl_policy: belief");
        assert_eq!((b.level, value(b, "decisions")), (OK, "0"));
        assert!(b.message.starts_with("idle"));
        assert_eq!(
            value(find(&s, "lkmrl_policy: decision latency"), "samples"),
            "0"
        );
    }

    #[test]
    fn stale_belief_warns() {
        let mut c = core(None);
        let mut r = PolicyDiagnostics::new(
            "/lkmrl/policy",
            &PolicyDiagnosticsParams {
                belief_stale_warn_ms: 50,
                ..PolicyDiagnosticsParams::default()
            },
        );
        let t0 = Duration::from_secs(10);
        // No inference node: past max_belief_lag_steps (3) on the fallback.
        for step in 0..6 {
            c.decide(&scene(0, step, 2.0, 8.0, -5.0, 0.0), t0);
        }
        let s = r.report(&view(StateId::Active), Some(&c), t0);
        let b = find(&s, "lkmrl_policy: belief");
        assert_eq!(b.level, WARN);
        assert_eq!(value(b, "fallback_steps"), "3");
        assert_eq!(value(b, "fallback_steps_total"), "3");
        assert_eq!(value(b, "belief_age_ms"), "none");
        assert_eq!(
            b.message,
            "stale belief: 3 of 6 decisions on the uniform prior"
        );
        // Judged at the last decision: a belief 80 ms old then is stale for
        // belief_stale_warn_ms 50 (though fresh for the core's 100 ms
        // timeout); an idle tail of the period changes nothing.
        c.on_belief(&belief(0, 6, [0.1, 0.7, 0.1, 0.1]), t0)
            .unwrap();
        let at = t0 + Duration::from_millis(80);
        c.decide(&scene(0, 7, 2.0, 8.0, -5.0, 0.0), at);
        r.record_decision(100.0, at);
        let s = r.report(
            &view(StateId::Active),
            Some(&c),
            t0 + Duration::from_millis(900),
        );
        let b = find(&s, "lkmrl_policy: belief");
        assert_eq!((b.level, value(b, "fallback_steps")), (WARN, "0"));
        assert_eq!(b.message, "stale belief: 80 ms old at the last decision");
        assert_eq!(value(b, "belief_age_ms"), "900");
        c.on_belief(&belief(0, 8, [0.1, 0.7, 0.1, 0.1]), at)
            .unwrap();
        c.decide(
            &scene(0, 8, 2.0, 8.0, -5.0, 0.0),
            at + Duration::from_millis(20),
        );
        r.record_decision(100.0, at + Duration::from_millis(20));
        let s = r.report(
            &view(StateId::Active),
            Some(&c),
            t0 + Duration::from_secs(5),
        );
        let b = find(&s, "lkmrl_policy: belief");
        assert_eq!(b.level, OK, "{}", b.message);
    }

    #[test]
    fn shield_overrides_are_counted_and_assumption_violations_warn() {
        let mut c = core(None);
        let mut r = policy_reporter();
        let cfg = ScenarioConfig::default();
        let lane = cfg.car.lane_center_y;
        // A pedestrian standing in the lane 12.6 m ahead at 10 m/s: the shield brakes.
        let o = scene(0, 0, 17.4, 10.0, lane, 0.0);
        let d = c.decide(&o, Duration::ZERO);
        assert!(
            matches!(
                d.decision.override_reason,
                Some(Override::Shield(ShieldReason::Envelope { .. }))
            ),
            "{:?}",
            d.decision.override_reason.map(|r| r.to_string())
        );
        let s = r.report(&view(StateId::Active), Some(&c), Duration::ZERO);
        let sh = find(&s, "lkmrl_policy: safety shield");
        assert_eq!(sh.level, OK, "{}", sh.message);
        assert_eq!(value(sh, "shield_overrides"), "1");
        assert_eq!(value(sh, "shield_overrides_total"), "1");
        assert_eq!(value(sh, "assumption_violations"), "0");
        assert_eq!(value(sh, "enabled"), "true");
        assert_eq!(sh.message, "1 shield overrides in the last period");
        // A pedestrian faster than the assumed 2.5 m/s.
        c.decide(&scene(1, 0, 1.0, 8.0, -4.0, 3.0), Duration::ZERO);
        let s = r.report(&view(StateId::Active), Some(&c), Duration::ZERO);
        let sh = find(&s, "lkmrl_policy: safety shield");
        assert_eq!(sh.level, WARN);
        assert!(
            sh.message.starts_with("assumption violated: 1 commands"),
            "{}",
            sh.message
        );
        assert_eq!(value(sh, "assumption_violations"), "1");
        assert_eq!(value(sh, "shield_overrides"), "1");
        assert_eq!(value(sh, "shield_overrides_total"), "2");
        // A NaN observation: invalid input, WARN too.
        let mut bad = scene(1, 1, 0.4, 8.0, -4.0, 0.0);
        bad.car_speed = f32::NAN;
        c.decide(&bad, Duration::ZERO);
        let s = r.report(&view(StateId::Active), Some(&c), Duration::ZERO);
        let sh = find(&s, "lkmrl_policy: safety shield");
        assert_eq!((sh.level, value(sh, "invalid_observations")), (WARN, "1"));
        assert_eq!(value(sh, "shield_overrides"), "0");
    }

    #[test]
    fn deadlines_and_latency_thresholds_warn() {
        let c = core(None);
        let mut r = policy_reporter();
        r.record_decision(60_000.0, Duration::ZERO); // over the 50 ms deadline
        r.record_decision(200.0, Duration::ZERO);
        let s = r.report(&view(StateId::Active), Some(&c), Duration::ZERO);
        let d = find(&s, "lkmrl_policy: deadlines");
        assert_eq!((d.level, value(d, "missed_deadlines")), (WARN, "1"));
        assert_eq!(value(d, "deadline_ms"), "50");
        let l = find(&s, "lkmrl_policy: decision latency");
        assert_eq!(l.level, WARN, "p99 60 ms > 10 ms");
        assert_eq!(value(l, "max_us"), "60000.0");
        let s = r.report(&view(StateId::Active), Some(&c), Duration::ZERO);
        let d = find(&s, "lkmrl_policy: deadlines");
        assert_eq!((d.level, value(d, "missed_deadlines")), (OK, "0"));
        assert_eq!(value(d, "missed_deadlines_total"), "1");
    }

    #[test]
    fn cola_updates_are_reported() {
        let mut c = core(Some(tiny_cola()));
        let mut r = policy_reporter();
        // L = 2: an update at step 2.
        for step in 0..3 {
            c.decide(
                &scene(0, step, 2.0 + step as f32 * 0.4, 8.0, -5.0, 0.0),
                Duration::ZERO,
            );
        }
        let s = r.report(&view(StateId::Active), Some(&c), Duration::ZERO);
        let cola = find(&s, "lkmrl_policy: cola");
        assert_eq!(value(cola, "enabled"), "true");
        assert_eq!(value(cola, "updates"), "1");
        assert_eq!(value(cola, "episode_updates"), "1");
        // A new episode resets the adapter but the total keeps counting.
        for step in 0..3 {
            c.decide(
                &scene(1, step, 2.0 + step as f32 * 0.4, 8.0, -5.0, 0.0),
                Duration::ZERO,
            );
        }
        let s = r.report(&view(StateId::Active), Some(&c), Duration::ZERO);
        let cola = find(&s, "lkmrl_policy: cola");
        assert_eq!(value(cola, "updates"), "1");
        assert_eq!(value(cola, "updates_total"), "2");
    }

    #[test]
    fn not_active_nodes_are_errors_and_concerns_stale() {
        let c = core(None);
        let mut r = policy_reporter();
        let s = r.report(&view(StateId::Inactive), Some(&c), Duration::ZERO);
        let l = find(&s, "lkmrl_policy: lifecycle");
        assert_eq!(l.level, ERROR);
        assert_eq!(
            l.message,
            "inactive, not publishing commands: activate to resume"
        );
        assert_eq!(value(l, "state"), "inactive");
        assert_eq!(value(l, "state_id"), "2");
        for concern in lkmrl_nodes::diagnostics::policy_concern::ALL {
            let st = find(&s, &format!("lkmrl_policy: {concern}"));
            assert_eq!(
                (st.level, st.message.as_str()),
                (STALE, "not evaluated: node inactive")
            );
        }
        // Unconfigured after a failed configure: lifecycle and models ERROR
        // with the reason; never configured: models WARN.
        let why = "base policy model file /x.safetensors does not exist";
        let failed = ManagedView {
            last_failure: Some(why),
            ..view(StateId::Unconfigured)
        };
        let s = r.report(&failed, None, Duration::ZERO);
        let l = find(&s, "lkmrl_policy: lifecycle");
        assert_eq!(l.level, ERROR);
        assert!(l.message.ends_with(why), "{}", l.message);
        assert_eq!(value(l, "configure_error"), why);
        let m = find(&s, "lkmrl_policy: models");
        assert_eq!(
            (m.level, m.message.as_str()),
            (ERROR, &*format!("configure failed: {why}"))
        );
        let s = r.report(&view(StateId::Unconfigured), None, Duration::ZERO);
        assert_eq!(find(&s, "lkmrl_policy: models").level, WARN);
        assert_eq!(find(&s, "lkmrl_policy: lifecycle").level, ERROR);
    }

    #[test]
    fn models_list_files_and_hashes() {
        let c = core(None);
        let mut r = PolicyDiagnostics::new(
            "/car1/policy",
            &PolicyDiagnosticsParams {
                hardware_id: "ecu-7".into(),
                ..PolicyDiagnosticsParams::default()
            },
        );
        let models = [ModelFile {
            label: "base_policy_model.safetensors".into(),
            path: "models/level1_car.safetensors".into(),
            sha256: "00ff".into(),
        }];
        let v = ManagedView {
            models: &models,
            ..view(StateId::Active)
        };
        let s = r.report(&v, Some(&c), Duration::ZERO);
        let m = find(&s, "car1_policy: models");
        assert_eq!((m.level, m.hardware_id.as_str()), (OK, "ecu-7"));
        assert_eq!(m.message, "1 model files loaded");
        assert_eq!(
            value(m, "base_policy_model.safetensors"),
            "models/level1_car.safetensors"
        );
        assert_eq!(value(m, "base_policy_model.safetensors.sha256"), "00ff");
    }

    /// Superseded observations and unpublished answers: per period and in
    /// total, WARN while either happens.
    #[test]
    fn load_status_counts_superseded_and_unpublished() {
        let c = core(None);
        let mut r = policy_reporter();
        let active = view(StateId::Active);
        let load = |r: &mut PolicyDiagnostics| {
            let s = r.report(&active, Some(&c), Duration::ZERO);
            find(&s, "lkmrl_policy: load").clone()
        };
        let l = load(&mut r);
        assert_eq!(
            (l.level, l.message.as_str()),
            (OK, "keeping up: every observation answered")
        );
        r.load.record_superseded_totals(7, 0);
        r.load.record_superseded_totals(9, 2);
        r.load.record_unpublished();
        let l = load(&mut r);
        assert_eq!(l.level, WARN);
        assert_eq!(
            l.message,
            "9 observations superseded by newer ones before their turn (answering the newest); \
             2 scenes superseded by newer ones before their turn (answering the newest); \
             1 commands not published"
        );
        assert_eq!(value(&l, "superseded_observations"), "9");
        assert_eq!(value(&l, "superseded_scenes"), "2");
        assert_eq!(value(&l, "unpublished_commands"), "1");
        r.load.record_superseded_totals(12, 2);
        let l = load(&mut r);
        assert_eq!(value(&l, "superseded_observations"), "3");
        assert_eq!(value(&l, "superseded_observations_total"), "12");
        assert_eq!(value(&l, "superseded_scenes"), "0");
        assert_eq!(value(&l, "superseded_scenes_total"), "2");
        assert_eq!(value(&l, "unpublished_commands"), "0");
        assert_eq!(value(&l, "unpublished_commands_total"), "1");
        let l = load(&mut r);
        assert_eq!(l.level, OK);
    }

    #[test]
    fn inference_belief_status() {
        let cfg = ScenarioConfig::default();
        let filter =
            build_filter(&PedModel::ALL[..3], None, BeliefConfig::default(), &cfg).unwrap();
        let mut core = InferenceCore::new(filter);
        let mut r = InferenceDiagnostics::new("/lkmrl/inference", &DiagnosticsParams::default());
        core.on_observation(&obs(0, 0));
        core.on_observation(&obs(0, 1));
        let v = ManagedView {
            output: "beliefs",
            ..view(StateId::Active)
        };
        let s = r.report(&v, Some(&core), Duration::ZERO);
        // lifecycle, models, belief, tracks, load.
        assert_eq!(s.len(), 5);
        find(&s, "lkmrl_inference: tracks");
        find(&s, "lkmrl_inference: load");
        let b = find(&s, "lkmrl_inference: belief");
        assert_eq!(b.level, OK, "{}", b.message);
        assert_eq!(value(b, "observations"), "2");
        assert_eq!((value(b, "episode"), value(b, "step")), ("0", "1"));
        let mut bad = obs(0, 2);
        bad.ped_speed = f32::NAN;
        core.on_observation(&bad);
        let s = r.report(&v, Some(&core), Duration::ZERO);
        let b = find(&s, "lkmrl_inference: belief");
        assert_eq!(b.level, WARN);
        assert_eq!(
            (value(b, "observations"), value(b, "invalid_observations")),
            ("1", "1")
        );
        assert_eq!(value(b, "observations_total"), "3");
        let lc = find(&s, "lkmrl_inference: lifecycle");
        assert_eq!(lc.message, "active: publishing beliefs");
    }

    #[test]
    fn simulator_statuses() {
        let mut r = SimulatorDiagnostics::new("/lkmrl/simulator", &DiagnosticsParams::default());
        let mut v = SimView {
            phase: "running",
            mode: "lockstep",
            episodes_planned: 4,
            step_timeout_ms: 200,
            default_action: "brake",
            progress: SimProgress {
                episodes_completed: 1,
                collisions: 1,
                missed_deadlines: 2,
                current: Some((1, 17, "level0_type2".to_string())),
                ..SimProgress::default()
            },
        };
        let s = r.report(&v);
        let e = find(&s, "lkmrl_simulator: episodes");
        assert_eq!(e.message, "running: 1 of 4 episodes done");
        assert_eq!((value(e, "episode"), value(e, "step")), ("1", "17"));
        assert_eq!(value(e, "pedestrian_model"), "level0_type2");
        assert_eq!(value(e, "collisions"), "1");
        let d = find(&s, "lkmrl_simulator: deadlines");
        assert_eq!((d.level, value(d, "missed_deadlines")), (WARN, "2"));
        v.phase = "finished";
        let s = r.report(&v);
        let d = find(&s, "lkmrl_simulator: deadlines");
        assert_eq!((d.level, value(d, "missed_deadlines_total")), (OK, "2"));
    }

    #[test]
    fn latency_window_keeps_the_newest_samples_without_growing() {
        let mut w = LatencyWindow::new(4);
        for us in 1..=10 {
            w.record(us as f64);
        }
        let l = w.take().unwrap();
        assert_eq!(l.count, 10);
        assert_eq!((l.p50_us, l.max_us), (8.0, 10.0), "samples 7..=10 kept");
        assert!(w.take().is_none());
    }

    #[test]
    fn peer_reports_take_the_first_report_of_each_peer() {
        let mut r = PolicyDiagnostics::new("/lkmrl/policy", &PolicyDiagnosticsParams::default());
        let statuses = r.report(&view(StateId::Active), Some(&core(None)), Duration::ZERO);
        let mut peers = PeerReports::new(vec!["lkmrl_inference".into(), "lkmrl_policy".into()]);
        peers.offer(&DiagnosticArray {
            status: statuses,
            ..DiagnosticArray::default()
        });
        assert!(!peers.complete());
        let text = peers.render();
        assert!(
            text.contains("lkmrl_inference: no /diagnostics report received"),
            "{text}"
        );
        assert!(
            text.contains("[OK   ] lkmrl_policy: safety shield: "),
            "{text}"
        );
        assert!(text.contains("shield_overrides=0"), "{text}");
    }
}
