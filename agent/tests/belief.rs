//! Pedestrian-type inference on streams generated with the simulator.

mod common;

use lkmrl_agent::test_support;
use lkmrl_agent::{
    ActionSelection, BeliefConfig, BeliefError, BeliefFilter, BeliefUpdate, Hypothesis,
    PolicyAgent, SkipReason,
};
use lkmrl_sim::{
    obs, run_episode_with, Agent, Env, Level0Car, Level0Pedestrian, Observation, PedestrianType,
    ScenarioConfig, SimRng,
};

/// The stand-in level-1 pedestrian: a fixed distribution (backward 0.1,
/// cruise 0.2, accelerate 0.7). No trained model is needed to test the
/// filter, and a fixed one makes the numbers below reproducible.
const LEVEL1_PROBS: [f32; 3] = [0.1, 0.2, 0.7];

fn filter(cfg: &ScenarioConfig) -> BeliefFilter {
    BeliefFilter::standard(
        cfg,
        Some(test_support::constant_net(LEVEL1_PROBS)),
        BeliefConfig::default(),
    )
    .unwrap()
}

/// `s_0 … s_T` of one episode against the level-0 car.
fn stream(cfg: &ScenarioConfig, pedestrian: &mut dyn Agent, seed: u64) -> Vec<Observation> {
    let mut env = Env::new(cfg);
    let mut car = Level0Car::new(cfg);
    let mut out = vec![env.reset(seed)];
    run_episode_with(&mut env, &mut car, pedestrian, seed, |r| {
        out.push(*r.next_observation)
    });
    out
}

/// Informative updates until P(truth) > 0.9, if that happens in the stream.
fn updates_to_identify(
    filter: &mut BeliefFilter,
    stream: &[Observation],
    truth: &str,
) -> Option<u64> {
    filter.reset();
    let truth = filter.index_of(truth).unwrap();
    for (t, o) in stream.iter().enumerate() {
        filter.update(t as u32, o);
        if filter.probabilities()[truth] > 0.9 {
            return Some(filter.update_count());
        }
    }
    None
}

fn level1_pedestrian() -> PolicyAgent {
    PolicyAgent::new(
        test_support::constant_net(LEVEL1_PROBS),
        "level1",
        ActionSelection::Sample,
    )
}

/// Over 200 episodes per true pedestrian (default scenario, level-0 car),
/// the informative updates needed for P(true) > 0.9. Measured (median /
/// 90th percentile / max): type 1: 6 / 17 / 76; type 2: 18 / 18 / 18;
/// type 3: 18 / 18 / 18; level 1: 13 / 32 / 58; every episode identified.
/// Types 2 and 3 both accelerate until type 3 reaches 3 km/h on its 18th
/// free step and cruises, so both need exactly 18. Type 1 is singled out
/// from types 2/3 by its first backward or cruise action, then has to beat
/// the level-1 stand-in, which differs less. Tolerances below leave room for
/// scenario tuning, not for a different filter.
#[test]
fn converges_to_the_true_type() {
    let cfg = ScenarioConfig::default();
    let mut f = filter(&cfg);
    let episodes = 200;
    // (truth, median range, 90th-percentile bound)
    let expect: [(&str, std::ops::RangeInclusive<u64>, u64); 4] = [
        ("level0_type1", 3..=9, 25),
        ("level0_type2", 18..=18, 18),
        ("level0_type3", 18..=18, 18),
        ("level1", 9..=18, 45),
    ];
    for (truth, median_range, p90_bound) in expect {
        let mut ped = pedestrian(truth, &cfg);
        let mut needed: Vec<u64> = Vec::new();
        let mut final_correct = 0;
        for seed in 0..episodes {
            let s = stream(&cfg, ped.as_mut(), seed);
            needed.extend(updates_to_identify(&mut f, &s, truth));
            // Run to the end of the episode: the belief must stay on the truth.
            for (t, o) in s.iter().enumerate() {
                f.update(t as u32, o);
            }
            final_correct += usize::from(f.most_likely().1 == truth);
        }
        assert_eq!(
            needed.len(),
            episodes as usize,
            "{truth}: not always identified"
        );
        needed.sort_unstable();
        let median = needed[needed.len() / 2];
        let p90 = needed[needed.len() * 9 / 10];
        assert!(median_range.contains(&median), "{truth}: median {median}");
        assert!(p90 <= p90_bound, "{truth}: 90th percentile {p90}");
        assert!(
            final_correct >= 190,
            "{truth}: right at episode end in {final_correct}/200"
        );
    }
}

fn pedestrian(name: &str, cfg: &ScenarioConfig) -> Box<dyn Agent> {
    match PedestrianType::from_name(name) {
        Some(kind) => Box::new(Level0Pedestrian::new(kind, cfg)),
        None => Box::new(level1_pedestrian()),
    }
}

/// Acts as `first` for `switch_at` steps of each episode, then as `second`.
struct Switching {
    first: Box<dyn Agent>,
    second: Box<dyn Agent>,
    switch_at: u32,
    step: u32,
}

impl Agent for Switching {
    fn name(&self) -> &str {
        "switching"
    }
    fn probabilities(&self, o: &Observation) -> [f32; 3] {
        if self.step < self.switch_at {
            self.first.probabilities(o)
        } else {
            self.second.probabilities(o)
        }
    }
    fn reset(&mut self) {
        self.step = 0;
    }
    fn act(&mut self, o: &Observation, rng: &mut SimRng) -> lkmrl_sim::Decision {
        let d = if self.step < self.switch_at {
            self.first.act(o, rng)
        } else {
            self.second.act(o, rng)
        };
        self.step += 1;
        d
    }
}

/// A pedestrian that changes type mid-crossing is re-identified: after it
/// has been identified as `first`, the informative updates from the switch
/// until P(second) > 0.9, over 50 episodes. The road is lengthened (crossing
/// at x = 200 m) so the car never reaches the pedestrian and the crossing
/// lasts; the switch is at step 80. Measured (median / max, all 50
/// identified before the switch): type 3 → 2: 7 / 7; type 2 → 1: 8 / 44;
/// type 1 → 3: 12 / 23; level 1 → 2: 11 / 23. Asserted: ≥ 45 of 50
/// re-identified, max within 15 / 60 / 40 / 40.
#[test]
fn a_changed_pedestrian_is_re_identified() {
    let mut cfg = ScenarioConfig::default();
    cfg.pedestrian.crossing_x = 200.0;
    cfg.car.destination_x = 400.0;
    let mut f = filter(&cfg);
    let switch_at = 80;
    let cases = [
        ("level0_type3", "level0_type2", 15),
        ("level0_type2", "level0_type1", 60),
        ("level0_type1", "level0_type3", 40),
        ("level1", "level0_type2", 40),
    ];
    for (first, second, bound) in cases {
        let mut ped = Switching {
            first: pedestrian(first, &cfg),
            second: pedestrian(second, &cfg),
            switch_at,
            step: 0,
        };
        let mut needed = Vec::new();
        for seed in 0..50 {
            let s = stream(&cfg, &mut ped, seed);
            f.reset();
            let second_index = f.index_of(second).unwrap();
            let mut at_switch = None;
            for (t, o) in s.iter().enumerate() {
                f.update(t as u32, o);
                if t as u32 == switch_at {
                    if f.most_likely().1 != first {
                        break; // re-identification needs a first identification
                    }
                    at_switch = Some(f.update_count());
                }
                if let Some(start) = at_switch {
                    if f.probabilities()[second_index] > 0.9 {
                        needed.push(f.update_count() - start);
                        break;
                    }
                }
            }
        }
        assert!(
            needed.len() >= 45,
            "{first} -> {second}: re-identified in {}/50",
            needed.len()
        );
        needed.sort_unstable();
        let (median, max) = (needed[needed.len() / 2], needed[needed.len() - 1]);
        assert!(median <= bound / 2, "{first} -> {second}: median {median}");
        assert!(max <= bound, "{first} -> {second}: took {max} updates");
    }
}

/// A type-2 stream from the default scenario (start delay on).
fn type2_stream(cfg: &ScenarioConfig, seed: u64) -> Vec<Observation> {
    stream(
        cfg,
        &mut Level0Pedestrian::new(PedestrianType::Type2, cfg),
        seed,
    )
}

#[test]
fn first_observation_and_waiting_at_the_curb_are_skipped() {
    let cfg = ScenarioConfig::default();
    let mut f = filter(&cfg);
    let s = type2_stream(&cfg, 3);
    assert_eq!(
        f.update(0, &s[0]),
        BeliefUpdate::Skipped(SkipReason::FirstObservation)
    );
    let mut t = 1;
    // The start delay: at the curb, at rest, forced cruise.
    while s[t][obs::PED_SPEED] == 0.0 {
        assert_eq!(
            f.update(t as u32, &s[t]),
            BeliefUpdate::Skipped(SkipReason::AtNearCurb)
        );
        t += 1;
    }
    assert!(t > 1, "seed 3 should have a start delay");
    assert_eq!(f.update_count(), 0);
    assert_eq!(f.probabilities(), &[0.25; 4]);
    assert_eq!(f.update(t as u32, &s[t]), BeliefUpdate::Updated);
    assert_eq!(f.last_skip_reason(), Some(SkipReason::AtNearCurb));
}

#[test]
fn no_updates_after_the_far_curb() {
    let mut cfg = ScenarioConfig::default();
    cfg.pedestrian.crossing_x = 200.0; // the car never meets the pedestrian
    cfg.car.destination_x = 400.0;
    let mut f = filter(&cfg);
    let s = type2_stream(&cfg, 1);
    let arrival = s.iter().position(|o| o[obs::PED_DISTANCE] <= 0.0).unwrap();
    for (t, o) in s.iter().enumerate() {
        let outcome = f.update(t as u32, o);
        if t == arrival {
            assert_eq!(
                outcome,
                BeliefUpdate::Updated,
                "the arriving step carries a chosen action"
            );
        }
        if t > arrival {
            assert_eq!(outcome, BeliefUpdate::Skipped(SkipReason::Crossed));
        }
    }
    assert!(s.len() > arrival + 10);
}

#[test]
fn non_finite_observation_is_skipped_with_a_reason() {
    let cfg = ScenarioConfig::default();
    let mut f = filter(&cfg);
    let s = type2_stream(&cfg, 0);
    for (t, o) in s.iter().enumerate().take(40) {
        f.update(t as u32, o);
    }
    let before = f.probabilities().to_vec();
    let count = f.update_count();
    let mut bad = s[40];
    bad[3] = f32::NAN;
    let BeliefUpdate::Skipped(reason) = f.update(40, &bad) else {
        panic!("NaN accepted");
    };
    assert!(matches!(reason, SkipReason::NonFinite(_)));
    assert_eq!(
        reason.to_string(),
        "observation[3] (ped_speed) is NaN, not a finite number"
    );
    assert_eq!(f.probabilities(), &before[..]);
    assert_eq!(f.update_count(), count);
    // The NaN was not kept as the anchor: step 41 follows 39, a gap.
    assert_eq!(
        f.update(41, &s[41]),
        BeliefUpdate::Skipped(SkipReason::StepGap {
            previous: 39,
            step: 41
        })
    );
    assert_eq!(f.update(42, &s[42]), BeliefUpdate::Updated);
}

#[test]
fn a_step_gap_keeps_the_belief_and_re_anchors() {
    let cfg = ScenarioConfig::default();
    let mut f = filter(&cfg);
    let s = type2_stream(&cfg, 0);
    for (t, o) in s.iter().enumerate().take(30) {
        f.update(t as u32, o);
    }
    let before = f.probabilities().to_vec();
    let skipped = f.update(35, &s[35]);
    assert_eq!(
        skipped,
        BeliefUpdate::Skipped(SkipReason::StepGap {
            previous: 29,
            step: 35
        })
    );
    assert_eq!(f.probabilities(), &before[..]);
    assert_eq!(
        f.last_skip_reason(),
        Some(SkipReason::StepGap {
            previous: 29,
            step: 35
        })
    );
    // Conditioned on s_35 now: s_36 is informative again.
    assert_eq!(f.update(36, &s[36]), BeliefUpdate::Updated);
    // A repeated or backwards step is a gap too.
    assert!(matches!(
        f.update(36, &s[36]),
        BeliefUpdate::Skipped(SkipReason::StepGap { .. })
    ));
}

#[test]
fn invalid_action_codes_are_skipped() {
    let cfg = ScenarioConfig::default();
    let mut f = filter(&cfg);
    let s = type2_stream(&cfg, 0);
    f.update(0, &s[0]);
    let mut o = s[1];
    o[obs::PED_ACTION] = 0.5;
    assert_eq!(
        f.update(1, &o),
        BeliefUpdate::Skipped(SkipReason::InvalidAction(0.5))
    );
}

#[test]
fn an_action_no_hypothesis_allows_leaves_the_belief_unchanged() {
    let cfg = ScenarioConfig::default();
    let hypotheses = vec![
        Hypothesis::level0(PedestrianType::Type2, &cfg),
        Hypothesis::level0(PedestrianType::Type3, &cfg),
    ];
    let mut f = BeliefFilter::new(hypotheses, BeliefConfig::default(), &cfg).unwrap();
    // Moving at 0.3 m/s, both scripted types would accelerate; it stepped back.
    let mut prev = [0.0f32; 12];
    prev[obs::PED_DISTANCE] = 8.0;
    prev[obs::PED_SPEED] = 0.3;
    let mut now = prev;
    now[obs::PED_SPEED] = 0.25;
    now[obs::PED_ACTION] = -1.0;
    f.update(0, &prev);
    assert_eq!(
        f.update(1, &now),
        BeliefUpdate::Skipped(SkipReason::Unexplained)
    );
    assert_eq!(f.probabilities(), &[0.5, 0.5]);
}

#[test]
fn floor_and_switching_prior_keep_every_hypothesis_alive() {
    let cfg = ScenarioConfig::default();
    let mut f = filter(&cfg);
    for (t, o) in type2_stream(&cfg, 5).iter().enumerate() {
        f.update(t as u32, o);
    }
    let p = f.probabilities();
    assert!((p.iter().sum::<f32>() - 1.0).abs() < 1e-5);
    let min = p.iter().copied().fold(f32::INFINITY, f32::min);
    assert!(min >= 0.9e-4, "{p:?}");
    assert_eq!(f.most_likely(), (1, "level0_type2"));
    assert!(f.entropy() < 0.2);
}

#[test]
fn reset_restores_a_configured_prior() {
    let cfg = ScenarioConfig::default();
    let config = BeliefConfig {
        prior: Some(vec![1.0, 1.0, 1.0, 5.0]),
        ..BeliefConfig::default()
    };
    let mut f =
        BeliefFilter::standard(&cfg, Some(test_support::constant_net(LEVEL1_PROBS)), config)
            .unwrap();
    assert_eq!(f.probabilities(), &[0.125, 0.125, 0.125, 0.625]);
    for (t, o) in type2_stream(&cfg, 0).iter().enumerate() {
        f.update(t as u32, o);
    }
    assert_ne!(f.probabilities(), &[0.125, 0.125, 0.125, 0.625]);
    f.reset();
    assert_eq!(f.probabilities(), &[0.125, 0.125, 0.125, 0.625]);
    assert_eq!(f.update_count(), 0);
    assert_eq!(f.last_skip_reason(), None);
    let uniform = filter(&cfg);
    assert!((uniform.entropy() - 4.0f32.ln()).abs() < 1e-6);
    let names: Vec<&str> = uniform.names().collect();
    assert_eq!(
        names,
        ["level0_type1", "level0_type2", "level0_type3", "level1"]
    );
}

#[test]
fn oracle_mode_reports_the_true_type() {
    let cfg = ScenarioConfig::default();
    let mut f = filter(&cfg);
    f.set_oracle(Some("level0_type3")).unwrap();
    assert!(f.is_oracle());
    assert_eq!(f.probabilities(), &[0.0, 0.0, 1.0, 0.0]);
    assert_eq!(f.most_likely(), (2, "level0_type3"));
    assert_eq!(f.entropy(), 0.0);
    // The filter keeps inferring underneath (here: a type-2 pedestrian).
    for (t, o) in type2_stream(&cfg, 0).iter().enumerate() {
        f.update(t as u32, o);
    }
    assert_eq!(f.probabilities(), &[0.0, 0.0, 1.0, 0.0]);
    assert!(f.inferred_probabilities()[1] > 0.9);
    f.reset();
    assert!(f.is_oracle(), "oracle is a mode, kept across episodes");
    let err = f.set_oracle(Some("level7")).unwrap_err();
    assert!(matches!(err, BeliefError::UnknownHypothesis { .. }));
    f.set_oracle(None).unwrap();
    assert_eq!(f.probabilities(), &[0.25; 4]);
}

#[test]
fn bad_configurations_are_refused() {
    let cfg = ScenarioConfig::default();
    let twice = vec![
        Hypothesis::level0(PedestrianType::Type1, &cfg),
        Hypothesis::level0(PedestrianType::Type1, &cfg),
    ];
    assert_eq!(
        BeliefFilter::new(twice, BeliefConfig::default(), &cfg).unwrap_err(),
        BeliefError::DuplicateHypothesis("level0_type1".into())
    );
    assert_eq!(
        BeliefFilter::new(vec![], BeliefConfig::default(), &cfg).unwrap_err(),
        BeliefError::NoHypotheses
    );
    let bad = |config: BeliefConfig| BeliefFilter::standard(&cfg, None, config).unwrap_err();
    assert!(matches!(
        bad(BeliefConfig {
            floor: 0.5,
            ..Default::default()
        }),
        BeliefError::Floor { .. }
    ));
    assert!(matches!(
        bad(BeliefConfig {
            switching_prior: 1.5,
            ..Default::default()
        }),
        BeliefError::SwitchingPrior(_)
    ));
    assert!(matches!(
        bad(BeliefConfig {
            prior: Some(vec![1.0; 4]),
            ..Default::default()
        }),
        BeliefError::PriorLength {
            found: 4,
            expected: 3
        }
    ));
    assert_eq!(
        bad(BeliefConfig {
            prior: Some(vec![1.0, -1.0, 1.0]),
            ..Default::default()
        }),
        BeliefError::PriorValues
    );
}
