//! Synthetic bags: simulator episodes written as the node suite would
//! publish them, without DDS. For tests, benchmarks and demos
//! (`lkmrl-bag synth`).
//!
//! Each step k of an episode yields, at `t_k = start + (global step) · dt`:
//! the observation (t_k); the belief (t_k + 0.2 ms) of the inference
//! node's core over the three level-0 types and a "level1" hypothesis (no
//! network here: a uniform model stands for it); the command (t_k + 0.5 ms)
//! of the policy node's core driving the paper's level-0 car through the
//! safety shield; and the episode status after the step (t_k + 1 ms).

use crate::topics::{default_topics, topic_name};
use lkmrl_agent::{
    BeliefConfig, BeliefFilter, CarController, CarPolicy, ControllerConfig, Hypothesis,
};
use lkmrl_bags::{BagError, BagWriter, Result, TopicId, WriterOptions};
use lkmrl_msgs::{EpisodeStatus, Header, Observation, Time};
use lkmrl_nodes::inference_core::InferenceCore;
use lkmrl_nodes::policy_core::{PolicyCore, PolicyCoreConfig};
use lkmrl_nodes::ros::LkTopic;
use lkmrl_sim::{
    derive_seed, Agent, Env, Level0Car, Level0Pedestrian, Outcome, PedestrianType, ScenarioConfig,
    SimRng, UniformPedestrian,
};
use rand::SeedableRng;
use std::path::Path;
use std::time::Duration;

/// What to synthesise.
#[derive(Debug, Clone)]
pub struct SynthOptions {
    pub episodes: u32,
    pub seed: u64,
    /// Log time of the first message, ns since the epoch.
    pub start_ns: u64,
    /// Pedestrian types, cycled over the episodes.
    pub pedestrians: Vec<PedestrianType>,
    pub scenario: ScenarioConfig,
}

impl Default for SynthOptions {
    fn default() -> Self {
        SynthOptions {
            episodes: 3,
            seed: 1,
            start_ns: 1_700_000_000_000_000_000,
            pedestrians: PedestrianType::ALL.to_vec(),
            scenario: ScenarioConfig::default(),
        }
    }
}

/// Figures of a synthesised bag.
#[derive(Debug, Clone, Default)]
pub struct SynthReport {
    pub episodes: u32,
    pub steps: u64,
    pub messages: u64,
    pub outcomes: Vec<(u32, String, String)>,
}

fn synth_error(dir: &Path, e: impl std::fmt::Display) -> BagError {
    BagError::Other {
        path: dir.to_path_buf(),
        reason: e.to_string(),
    }
}

fn time(ns: u64) -> Time {
    Time::from_nanos(ns as i64)
}

/// Writes `opts.episodes` simulator episodes to a new bag at `dir`.
pub fn synthesize(
    dir: &Path,
    opts: &SynthOptions,
    wopts: &WriterOptions,
    mut progress: impl FnMut(u32),
) -> Result<SynthReport> {
    let cfg = &opts.scenario;
    // Microsecond resolution: f32 0.05 is not exactly 50 ms.
    let dt_ns = ((cfg.dt as f64 * 1e6).round() as u64).checked_mul(1000);
    // The latest message possible (every episode running to the horizon)
    // must have a u64 log time.
    let last_ns = dt_ns.and_then(|dt| {
        u64::from(opts.episodes)
            .checked_mul(u64::from(cfg.horizon))?
            .checked_mul(dt)?
            .checked_add(1_000_000)?
            .checked_add(opts.start_ns)
    });
    let (Some(dt_ns), Some(_)) = (dt_ns, last_ns) else {
        return Err(BagError::Other {
            path: dir.to_path_buf(),
            reason: format!(
                "{} episodes of up to {} steps of {} s from start {} ns overflow the log times (u64 ns since the epoch)",
                opts.episodes, cfg.horizon, cfg.dt, opts.start_ns
            ),
        });
    };
    let mut w = BagWriter::create(dir, wopts)?;
    let topics = default_topics();
    // The four topics of the paper's one pedestrian (no scene topics).
    let mut add = |t: LkTopic| -> Result<TopicId> {
        let name = topic_name(t);
        let spec = topics
            .iter()
            .find(|s| s.name == name)
            .expect("a node-suite topic");
        w.add_known_topic(&spec.name, spec.ty, std::slice::from_ref(&spec.qos))
    };
    let (t_obs, t_bel, t_cmd, t_sta) = (
        add(LkTopic::Observation)?,
        add(LkTopic::PedestrianBelief)?,
        add(LkTopic::ControlCommand)?,
        add(LkTopic::EpisodeStatus)?,
    );
    let mut env = Env::new(cfg);
    let mut inference = InferenceCore::new(
        BeliefFilter::new(
            PedestrianType::ALL
                .iter()
                .map(|&t| Hypothesis::level0(t, cfg))
                .chain([Hypothesis::new("level1", Box::new(UniformPedestrian))])
                .collect(),
            BeliefConfig::default(),
            cfg,
        )
        .map_err(|e| synth_error(dir, e))?,
    );
    let car = CarController::new(
        CarPolicy::Scripted(Box::new(Level0Car::new(cfg))),
        cfg,
        ControllerConfig::default(),
    )
    .map_err(|e| synth_error(dir, e))?;
    let mut policy = PolicyCore::new(
        car,
        inference.hypotheses().to_vec(),
        PolicyCoreConfig {
            belief_timeout: Duration::from_secs(1),
            max_belief_lag_steps: 0,
            belief_wait: Duration::ZERO,
        },
    );
    let mut report = SynthReport::default();
    let mut global_step = 0u64;
    let kinds = if opts.pedestrians.is_empty() {
        PedestrianType::ALL.to_vec()
    } else {
        opts.pedestrians.clone()
    };
    for ep in 0..opts.episodes {
        let kind = kinds[ep as usize % kinds.len()];
        let mut ped = Level0Pedestrian::new(kind, cfg);
        let seed = derive_seed(opts.seed, ep as u64);
        let mut rng = SimRng::seed_from_u64(derive_seed(seed, u64::MAX));
        let mut o = env.reset(seed);
        let mut step = 0u32;
        let mut min_distance = env.clearance();
        loop {
            let t = opts.start_ns + global_step * dt_ns;
            let header = Header::new(time(t), "road");
            let observation = Observation::from_values(header.clone(), ep, step, &o);
            w.write_msg(t_obs, t, &observation)?;
            let (belief, _) = inference.on_observation(&observation);
            let belief = belief.ok_or_else(|| {
                synth_error(dir, format!("no belief for episode {ep} step {step}"))
            })?;
            w.write_msg(t_bel, t + 200_000, &belief)?;
            let now = Duration::from_nanos(t);
            policy
                .on_belief(&belief, now)
                .map_err(|e| synth_error(dir, e))?;
            let d = policy.decide(&observation, now);
            policy.drain_events();
            let mut command = d.to_command(&observation);
            command.decision_latency_us = 40.0;
            w.write_msg(t_cmd, t + 500_000, &command)?;
            let pd = ped.act(&o, &mut rng);
            let r = env.step(d.action(), pd.action);
            o = env.observation();
            min_distance = min_distance.min(env.clearance().max(0.0));
            step += 1;
            global_step += 1;
            report.steps += 1;
            let outcome = match r.outcome {
                None => EpisodeStatus::RUNNING,
                Some(Outcome::Collision) => EpisodeStatus::COLLISION,
                Some(Outcome::Arrived) => EpisodeStatus::ARRIVED,
                Some(Outcome::Timeout) => EpisodeStatus::TIMEOUT,
            };
            let ts = t + 1_000_000;
            w.write_msg(
                t_sta,
                ts,
                &EpisodeStatus {
                    header: Header::new(time(ts), "road"),
                    episode_id: ep,
                    step,
                    outcome,
                    car_return: env.car_return(),
                    ped_return: env.pedestrian_return(),
                    time_to_destination: if outcome == EpisodeStatus::ARRIVED {
                        step as f32 * cfg.dt
                    } else {
                        f32::NAN
                    },
                    mean_car_speed: env.mean_car_speed(),
                    min_distance,
                    pedestrian_model: kind.name().to_string(),
                    ..EpisodeStatus::default()
                },
            )?;
            if let Some(out) = r.outcome {
                report.outcomes.push((
                    ep,
                    kind.name().to_string(),
                    format!("{out:?}").to_lowercase(),
                ));
                break;
            }
        }
        report.episodes += 1;
        progress(ep + 1);
    }
    report.messages = w.message_count();
    w.finish()?;
    Ok(report)
}
