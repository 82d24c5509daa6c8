//! Evaluation cells through the agent crate's [`CarController`] — the
//! decision function the policy node runs, safety shield included — never
//! through tch.
//!
//! Every cell plays the same episode seeds (`derive_seed(seed, e)`, common
//! random numbers across cars: the car's and the pedestrian's random
//! streams are separate and fixed by the episode seed), split over two
//! threads; results do not depend on the split.

use crate::parallel::{run_jobs, THREADS};
use anyhow::{Context, Result};
use lkmrl_agent::{
    ActionSelection, BeliefConfig, BeliefFilter, CarController, CarPolicy, ColaAdapter, ColaConfig,
    Combination, ControllerConfig, GradientBuffer, OnlineCar, PolicyAgent, PolicyNet, ShieldConfig,
    TrackBeliefs, TrackConfig, LEVEL1_HYPOTHESIS,
};
use lkmrl_sim::{
    derive_seed, Agent, AutowareStyleCar, AutowareStyleConfig, Env, GreedyAdversary, Level0Car,
    Level0Pedestrian, Observation, Outcome, PedestrianType, RuleCar, RuleCarConfig, ScenarioConfig,
    Script, ScriptedPedestrian, SimRng, UniformPedestrian,
};
use lkmrl_stats::{Proportion, Summary};
use rand::{Rng, SeedableRng};
use serde::Serialize;
use std::fmt::Write as _;
use std::sync::Arc;

/// What proposes the car's actions in a cell.
#[derive(Clone)]
pub enum CarSpec {
    /// The paper's level-0 car (10 m/s, blind to the pedestrian).
    Level0,
    /// The rule car.
    Rule(RuleCarConfig),
    /// The Autoware-style crosswalk car (`lkmrl_sim::AutowareStyleCar`).
    Autoware(AutowareStyleConfig),
    /// A learned network as trained.
    Network(Box<PolicyNet>),
    /// A learned network adapted by COLA from a belief.
    Cola {
        net: Box<PolicyNet>,
        /// The level-1 pedestrian hypothesis of the belief filter.
        level1: Option<Box<PolicyNet>>,
        buffer: Arc<GradientBuffer>,
        config: ColaConfig,
        /// COLA draws follow the true type (the paper's setting) instead of
        /// the inferred belief.
        oracle: bool,
    },
}

/// A car of a cell: what proposes, how actions are picked, and the shield.
#[derive(Clone)]
pub struct CarCell {
    pub label: String,
    pub spec: CarSpec,
    pub selection: ActionSelection,
    /// `None` drives unshielded (the comparison rows).
    pub shield: Option<ShieldConfig>,
    /// How a network's proposals for several pedestrians combine (scenes).
    pub combination: Combination,
}

impl CarCell {
    /// Shielded with the default settings, sampling (as trained).
    pub fn new(label: impl Into<String>, spec: CarSpec) -> Self {
        Self {
            label: label.into(),
            spec,
            selection: ActionSelection::Sample,
            shield: Some(ShieldConfig::default()),
            combination: Combination::default(),
        }
    }

    pub fn unshielded(mut self) -> Self {
        self.shield = None;
        self
    }

    pub fn with_shield(mut self, shield: ShieldConfig) -> Self {
        self.shield = Some(shield);
        self
    }

    pub fn with_selection(mut self, selection: ActionSelection) -> Self {
        self.selection = selection;
        self
    }

    pub fn with_combination(mut self, combination: Combination) -> Self {
        self.combination = combination;
        self
    }

    fn oracle(&self) -> bool {
        matches!(self.spec, CarSpec::Cola { oracle: true, .. })
    }

    /// The cell's car for `scenario`: its policy, belief and shield.
    pub fn build(&self, scenario: &ScenarioConfig) -> Result<OnlineCar> {
        let mut filter = None;
        let policy = match &self.spec {
            CarSpec::Level0 => CarPolicy::Scripted(Box::new(Level0Car::new(scenario))),
            CarSpec::Rule(rule) => CarPolicy::Scripted(Box::new(RuleCar::new(scenario, rule))),
            CarSpec::Autoware(config) => {
                CarPolicy::Scripted(Box::new(AutowareStyleCar::new(scenario, config)))
            }
            CarSpec::Network(net) => CarPolicy::Network {
                net: (**net).clone(),
                cola: None,
            },
            CarSpec::Cola {
                net,
                level1,
                buffer,
                config,
                ..
            } => {
                let f = BeliefFilter::standard(
                    scenario,
                    level1.as_deref().cloned(),
                    BeliefConfig::default(),
                )?;
                let names: Vec<&str> = f.names().collect();
                let adapter = ColaAdapter::new(
                    net.actor_params(),
                    (**buffer).clone(),
                    &names,
                    config.clone(),
                )?;
                filter = Some(TrackBeliefs::new(f, TrackConfig::default()));
                CarPolicy::Network {
                    net: (**net).clone(),
                    cola: Some(adapter),
                }
            }
        };
        let controller = CarController::new(
            policy,
            scenario,
            ControllerConfig {
                selection: self.selection,
                seed: 0,
                cola_seed: 1,
                shield: self.shield.clone(),
                combination: self.combination,
            },
        )?;
        Ok(OnlineCar::new(controller, filter))
    }
}

/// The pedestrian of a cell.
#[derive(Clone)]
pub enum PedSpec {
    Level0(PedestrianType),
    /// One level-0 type drawn uniformly per episode.
    Mixture,
    Level1(PolicyNet),
    /// [`GreedyAdversary`].
    Greedy,
    /// [`UniformPedestrian`].
    Uniform,
    Scripted(Script),
}

impl PedSpec {
    /// The pedestrians that need no model file, by [`PedSpec::label`].
    pub fn from_name(name: &str) -> Option<Self> {
        if name == "mixture" {
            return Some(PedSpec::Mixture);
        }
        PedestrianType::from_name(name)
            .map(PedSpec::Level0)
            .or_else(|| {
                Script::ALL
                    .into_iter()
                    .find(|s| s.name() == name)
                    .map(PedSpec::Scripted)
            })
            .or_else(|| (name == "adversary_greedy").then_some(PedSpec::Greedy))
            .or_else(|| (name == "random_uniform").then_some(PedSpec::Uniform))
    }

    pub fn label(&self) -> String {
        match self {
            PedSpec::Level0(t) => t.name().into(),
            PedSpec::Mixture => "mixture".into(),
            PedSpec::Level1(_) => "level1_pedestrian".into(),
            PedSpec::Greedy => "adversary_greedy".into(),
            PedSpec::Uniform => "random_uniform".into(),
            PedSpec::Scripted(s) => s.name().into(),
        }
    }

    /// The candidates an episode draws from, with the name of the belief
    /// hypothesis each is (the truth for belief accuracy and the oracle).
    fn agents(&self, scenario: &ScenarioConfig) -> Vec<(String, Box<dyn Agent + Send>)> {
        let level0 = |k: PedestrianType| -> (String, Box<dyn Agent + Send>) {
            (
                k.name().into(),
                Box::new(Level0Pedestrian::new(k, scenario)),
            )
        };
        match self {
            PedSpec::Level0(k) => vec![level0(*k)],
            PedSpec::Mixture => PedestrianType::ALL.into_iter().map(level0).collect(),
            PedSpec::Level1(net) => vec![(
                LEVEL1_HYPOTHESIS.into(),
                Box::new(PolicyAgent::new(
                    net.clone(),
                    "level1_pedestrian",
                    ActionSelection::Sample,
                )),
            )],
            PedSpec::Greedy => vec![(self.label(), Box::new(GreedyAdversary::new(scenario)))],
            PedSpec::Uniform => vec![(self.label(), Box::new(UniformPedestrian))],
            PedSpec::Scripted(s) => vec![(
                self.label(),
                Box::new(ScriptedPedestrian::new(*s, scenario)),
            )],
        }
    }
}

/// One episode's figures.
#[derive(Debug, Clone)]
pub struct EpisodeRecord {
    pub truth: String,
    pub ret: f32,
    pub outcome: Outcome,
    pub steps: u32,
    pub mean_speed: f32,
    /// Steps whose action is not the policy's proposal (gate or shield).
    pub overrides: u32,
    /// Of those, for a pedestrian outside the assumed bounds.
    pub violations: u32,
    /// Steps whose most likely hypothesis of the belief the COLA draws
    /// follow (oracle: the true type) is the truth.
    pub belief_correct: u32,
    /// Steps whose most likely hypothesis of the Bayesian filter (run in
    /// both modes) is the truth.
    pub filter_correct: u32,
    pub belief_steps: u32,
    pub min_clearance: f32,
    /// Per-step speeds, when the run keeps profiles.
    pub car_speed: Vec<f32>,
    pub ped_speed: Vec<f32>,
}

fn argmax(p: &[f32]) -> usize {
    (0..p.len()).fold(0, |m, i| if p[i] > p[m] { i } else { m })
}

fn run_one(
    car: &mut OnlineCar,
    oracle: bool,
    peds: &mut [(String, Box<dyn Agent + Send>)],
    env: &mut Env,
    seed: u64,
    profiles: bool,
) -> Result<EpisodeRecord> {
    let which = if peds.len() > 1 {
        SimRng::seed_from_u64(derive_seed(seed, 7)).random_range(0..peds.len())
    } else {
        0
    };
    let (truth, ped) = &mut peds[which];
    let mut ped_rng = SimRng::seed_from_u64(derive_seed(seed, u64::MAX));
    if let Some(b) = car.beliefs_mut() {
        let known = b.names().any(|n| n == truth);
        let name = known.then_some(truth.as_str());
        b.set_oracle(0, if oracle { name } else { None })
            .context("oracle type")?;
    }
    car.begin_episode(seed);
    ped.reset();
    let mut obs: Observation = env.reset(seed);
    let mut rec = EpisodeRecord {
        truth: truth.clone(),
        ret: 0.0,
        outcome: Outcome::Timeout,
        steps: 0,
        mean_speed: 0.0,
        overrides: 0,
        violations: 0,
        belief_correct: 0,
        filter_correct: 0,
        belief_steps: 0,
        min_clearance: f32::INFINITY,
        car_speed: Vec::new(),
        ped_speed: Vec::new(),
    };
    let mut step = 0u32;
    loop {
        let d = car.decide(step, &obs);
        if let Some(reason) = d.override_reason {
            rec.overrides += 1;
            rec.violations += u32::from(reason.is_assumption_violation());
        }
        if let Some(f) = car.beliefs().and_then(|b| b.filter_of(0)) {
            let t = f.index_of(truth);
            rec.belief_steps += 1;
            rec.belief_correct += u32::from(t == Some(argmax(f.probabilities())));
            rec.filter_correct += u32::from(t == Some(argmax(f.inferred_probabilities())));
        }
        let pd = ped.act(&obs, &mut ped_rng);
        let r = env.step(d.action, pd.action);
        step += 1;
        if profiles {
            rec.car_speed.push(env.state().car_speed);
            rec.ped_speed.push(env.state().ped_speed);
        }
        obs = env.observation();
        if let Some(o) = r.outcome {
            rec.outcome = o;
            break;
        }
    }
    rec.ret = env.car_return();
    rec.steps = env.steps();
    rec.mean_speed = env.mean_car_speed();
    rec.min_clearance = env.min_clearance();
    Ok(rec)
}

/// Runs `episodes` episodes of one cell on two threads; `profiles` keeps
/// the per-step speeds (for the speed plots).
pub fn run_cell(
    car: &CarCell,
    ped: &PedSpec,
    scenario: &ScenarioConfig,
    episodes: usize,
    seed: u64,
    profiles: bool,
) -> Result<Vec<EpisodeRecord>> {
    let oracle = car.oracle();
    run_jobs(
        THREADS,
        0..episodes,
        "evaluation",
        || {
            Ok((
                car.build(scenario)?,
                ped.agents(scenario),
                Env::new(scenario),
            ))
        },
        |(agent, peds, env), e| {
            let s = derive_seed(seed, e as u64);
            run_one(agent, oracle, peds, env, s, profiles)
        },
    )
}

/// The reported figures of one cell.
#[derive(Debug, Clone, Serialize)]
pub struct CellStats {
    pub car: String,
    pub pedestrian: String,
    pub episodes: usize,
    pub mean_reward: f64,
    /// Sample standard deviation of the episode rewards (`lkmrl_stats`).
    pub std_reward: f64,
    /// Half-width of the 95 % interval of the mean reward (`lkmrl_stats`).
    pub mean_reward_ci: f64,
    pub collisions: usize,
    pub collision_rate: f64,
    pub collision_ci: (f64, f64),
    pub arrival_rate: f64,
    pub mean_step_speed: f64,
    /// Mean time to destination over arrived episodes, s.
    pub time_to_destination: Option<f64>,
    pub time_to_destination_ci: Option<f64>,
    /// Fraction of decisions the gate or the shield overrode.
    pub override_rate: f64,
    /// Decisions with the pedestrian outside the assumed bounds.
    pub violations: u64,
    /// Smallest car–pedestrian clearance of any episode, m.
    pub min_clearance: f64,
    /// Fraction of steps whose most likely hypothesis of the belief the
    /// COLA draws follow is the truth (oracle: 1 by construction).
    pub belief_accuracy: Option<f64>,
    /// The same for the Bayesian filter (run alongside in oracle mode).
    pub filter_accuracy: Option<f64>,
}

pub fn stats(car: &str, ped: &str, recs: &[EpisodeRecord], dt: f32) -> CellStats {
    let n = recs.len() as f64;
    let returns = Summary::of(recs.iter().map(|r| f64::from(r.ret)));
    let collisions = Proportion::new(
        recs.iter()
            .filter(|r| r.outcome == Outcome::Collision)
            .count() as u64,
        recs.len() as u64,
    );
    let arrived = recs.iter().filter(|r| r.outcome == Outcome::Arrived);
    let time = Summary::of(arrived.clone().map(|r| f64::from(r.steps) * f64::from(dt)));
    let steps: u64 = recs.iter().map(|r| r.steps as u64).sum();
    let overrides: u64 = recs.iter().map(|r| r.overrides as u64).sum();
    let bsteps: u64 = recs.iter().map(|r| r.belief_steps as u64).sum();
    let bcorrect: u64 = recs.iter().map(|r| r.belief_correct as u64).sum();
    let fcorrect: u64 = recs.iter().map(|r| r.filter_correct as u64).sum();
    CellStats {
        car: car.into(),
        pedestrian: ped.into(),
        episodes: recs.len(),
        mean_reward: returns.mean,
        std_reward: returns.std,
        mean_reward_ci: returns.half_width,
        collisions: collisions.k as usize,
        collision_rate: collisions.rate(),
        collision_ci: collisions.wilson95(),
        arrival_rate: time.n as f64 / n,
        mean_step_speed: lkmrl_stats::mean(recs.iter().map(|r| f64::from(r.mean_speed))),
        time_to_destination: (time.n > 0).then_some(time.mean),
        time_to_destination_ci: (time.n > 0).then_some(time.half_width),
        override_rate: overrides as f64 / steps.max(1) as f64,
        violations: recs.iter().map(|r| r.violations as u64).sum(),
        min_clearance: recs
            .iter()
            .map(|r| r.min_clearance as f64)
            .fold(f64::INFINITY, f64::min),
        belief_accuracy: (bsteps > 0).then(|| bcorrect as f64 / bsteps as f64),
        filter_accuracy: (bsteps > 0).then(|| fcorrect as f64 / bsteps as f64),
    }
}

/// Mean car speed at each step, counting finished episodes as 0 (the
/// paper's "mean step speed": an earlier arrival drops to zero earlier).
pub fn car_speed_profile(recs: &[EpisodeRecord], horizon: usize) -> Vec<f64> {
    let mut sum = vec![0.0f64; horizon];
    for r in recs {
        for (t, v) in r.car_speed.iter().enumerate().take(horizon) {
            sum[t] += *v as f64;
        }
    }
    sum.iter().map(|s| s / recs.len().max(1) as f64).collect()
}

fn pct(v: Option<f64>) -> String {
    v.map_or("—".into(), |x| format!("{:.1}%", 100.0 * x))
}

/// Markdown table of cells.
pub fn table(cells: &[CellStats]) -> String {
    let mut s = String::from(
        "| car | pedestrian | episodes | mean reward (±95%) | std reward | collision rate [95% Wilson] | arrival rate | mean step speed m/s | time to destination s (±95%) | overrides | accuracy of the belief COLA uses | accuracy of the inferred filter |\n| --- | --- | --- | --- | --- | --- | --- | --- | --- | --- | --- | --- |\n",
    );
    for c in cells {
        let _ = writeln!(
            s,
            "| {} | {} | {} | {:.2} ± {:.2} | {:.2} | {:.2}% [{:.2}, {:.2}] | {:.1}% | {:.2} | {} | {:.1}% | {} | {} |",
            c.car,
            c.pedestrian,
            c.episodes,
            c.mean_reward,
            c.mean_reward_ci,
            c.std_reward,
            100.0 * c.collision_rate,
            100.0 * c.collision_ci.0,
            100.0 * c.collision_ci.1,
            100.0 * c.arrival_rate,
            c.mean_step_speed,
            match (c.time_to_destination, c.time_to_destination_ci) {
                (Some(t), Some(ci)) => format!("{t:.2} ± {ci:.2}"),
                _ => "—".into(),
            },
            100.0 * c.override_rate,
            pct(c.belief_accuracy),
            pct(c.filter_accuracy),
        );
    }
    s
}
