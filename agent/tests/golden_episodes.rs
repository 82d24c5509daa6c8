//! Golden master of the single-pedestrian episodes: the shipped models'
//! evaluation (level-1 and level-2 cars with COLA and the belief filter,
//! the rule car, an unshielded network) against every kind of pedestrian,
//! digested step by step — observation, belief, decision, shield plan and
//! outcome, all as exact bits.
//!
//! [`GOLDEN`] was computed by this file on the code before the scene model
//! existed (commit c828021), so the single-pedestrian path — now a scene
//! with one crossing pedestrian — must reproduce those episodes bit for
//! bit, both from the 12-value observation (the `Observation` topic) and
//! from a one-pedestrian scene's sensor snapshots (the `Scene` topic). Any
//! change of a float operation, a random draw or a shield verdict anywhere
//! on either path changes the digest.

use lkmrl_agent::{
    load_model, ActionSelection, BeliefConfig, BeliefFilter, CarController, CarPolicy, ColaAdapter,
    ColaConfig, ControllerConfig, GradientBuffer, OnlineCar, PolicyAgent, PolicyNet, ShieldConfig,
    TrackBeliefs, TrackConfig,
};
use lkmrl_sim::{
    derive_seed, Agent, Env, GreedyAdversary, Level0Pedestrian, Observation, PedestrianType,
    RuleCar, RuleCarConfig, ScenarioConfig, Scene, SceneSnapshot, SceneTracker, Script,
    ScriptedPedestrian, SimRng, UniformPedestrian,
};
use rand::SeedableRng;
use std::path::{Path, PathBuf};

/// Episodes per (car, pedestrian) pair.
const EPISODES: u64 = 60;

/// The digest of every step of every episode, from the pre-scene code.
const GOLDEN: u64 = 0xc9bd_20fa_5ae7_7682;

/// FNV-1a over the bits of everything a step decided or observed.
struct Digest(u64);

impl Digest {
    fn new() -> Self {
        Self(0xcbf2_9ce4_8422_2325)
    }
    fn bytes(&mut self, bytes: &[u8]) {
        for b in bytes {
            self.0 ^= u64::from(*b);
            self.0 = self.0.wrapping_mul(0x0100_0000_01b3);
        }
    }
    fn f32s(&mut self, values: &[f32]) {
        for v in values {
            self.bytes(&v.to_bits().to_le_bytes());
        }
    }
    fn text(&mut self, s: &str) {
        self.bytes(s.as_bytes());
        self.bytes(&[0xff]);
    }
}

fn models() -> PathBuf {
    Path::new(env!("CARGO_MANIFEST_DIR")).join("../models")
}

fn net(name: &str) -> PolicyNet {
    load_model(models().join(name))
        .unwrap_or_else(|e| panic!("models/{name}: {e}"))
        .0
}

/// The cars of the evaluation, built fresh per (car, pedestrian) pair.
fn car(name: &str, scenario: &ScenarioConfig) -> OnlineCar {
    let shielded = Some(ShieldConfig::default());
    let (policy, filter, shield) = match name {
        "rule" => (
            CarPolicy::Scripted(Box::new(RuleCar::new(scenario, &RuleCarConfig::default()))),
            None,
            shielded,
        ),
        "level1_unshielded" => (
            CarPolicy::Network {
                net: net("level1_car"),
                cola: None,
            },
            None,
            None,
        ),
        "level1_cola" | "level2_cola" => {
            let (model, buffer) = if name == "level1_cola" {
                ("level1_car", "cola_buffer.safetensors")
            } else {
                ("level2_car", "cola_buffer_level2.safetensors")
            };
            let base = net(model);
            let filter = BeliefFilter::standard(
                scenario,
                Some(net("level1_pedestrian")),
                BeliefConfig::default(),
            )
            .unwrap();
            let names: Vec<&str> = filter.names().collect();
            let buffer = GradientBuffer::load(models().join(buffer)).unwrap();
            let config = ColaConfig {
                alpha: 0.01,
                ..ColaConfig::default()
            };
            let cola = ColaAdapter::new(base.actor_params(), buffer, &names, config).unwrap();
            (
                CarPolicy::Network {
                    net: base,
                    cola: Some(cola),
                },
                Some(TrackBeliefs::new(filter, TrackConfig::default())),
                shielded,
            )
        }
        other => panic!("unknown car {other}"),
    };
    let controller = CarController::new(
        policy,
        scenario,
        ControllerConfig {
            selection: ActionSelection::Sample,
            seed: 0,
            cola_seed: 1,
            shield,
            ..ControllerConfig::default()
        },
    )
    .unwrap();
    OnlineCar::new(controller, filter)
}

fn pedestrian(name: &str, scenario: &ScenarioConfig) -> Box<dyn Agent> {
    match name {
        "level1" => Box::new(PolicyAgent::new(
            net("level1_pedestrian"),
            "level1",
            ActionSelection::Sample,
        )),
        "adversary_greedy" => Box::new(GreedyAdversary::new(scenario)),
        "random_uniform" => Box::new(UniformPedestrian),
        "scripted_dash" => Box::new(ScriptedPedestrian::new(Script::Dash, scenario)),
        "scripted_step_back" => Box::new(ScriptedPedestrian::new(Script::StepBack, scenario)),
        other => Box::new(Level0Pedestrian::new(
            PedestrianType::from_name(other).unwrap(),
            scenario,
        )),
    }
}

const CARS: [&str; 4] = ["level1_cola", "level2_cola", "rule", "level1_unshielded"];
const PEDESTRIANS: [&str; 8] = [
    "level0_type1",
    "level0_type2",
    "level0_type3",
    "level1",
    "adversary_greedy",
    "random_uniform",
    "scripted_dash",
    "scripted_step_back",
];

/// One episode through the single-pedestrian path, digested.
fn episode(car: &mut OnlineCar, ped: &mut dyn Agent, env: &mut Env, seed: u64, d: &mut Digest) {
    let mut ped_rng = SimRng::seed_from_u64(derive_seed(seed, u64::MAX));
    car.begin_episode(seed);
    ped.reset();
    let mut obs: Observation = env.reset(seed);
    let mut step = 0u32;
    loop {
        let decision = car.decide(step, &obs);
        d.f32s(&obs);
        if let Some(b) = car.beliefs() {
            d.f32s(b.belief(0));
        }
        d.bytes(&[decision.action.code() as u8]);
        d.bytes(&[decision.proposed.map_or(9, |a| a.code() as u8)]);
        d.f32s(&decision.probs);
        d.text(&format!("{:?}", decision.plan));
        d.text(
            &decision
                .override_reason
                .map_or(String::new(), |r| r.to_string()),
        );
        d.bytes(&decision.cola_updates.to_le_bytes());
        let pd = ped.act(&obs, &mut ped_rng);
        let r = env.step(decision.action, pd.action);
        step += 1;
        obs = env.observation();
        if let Some(o) = r.outcome {
            d.text(&format!("{o:?}"));
            break;
        }
    }
    d.f32s(&[
        env.car_return(),
        env.pedestrian_return(),
        env.min_clearance(),
    ]);
}

/// The same episode as a scene with one crossing pedestrian: the sensor's
/// snapshots through the tracker into the view the node suite decides on.
fn scene_episode(
    car: &mut OnlineCar,
    ped: &mut dyn Agent,
    scene: &mut Scene,
    seed: u64,
    d: &mut Digest,
) {
    let mut ped_rng = SimRng::seed_from_u64(derive_seed(seed, u64::MAX));
    let mut tracker = SceneTracker::new();
    let mut snapshot = SceneSnapshot::default();
    car.begin_episode(seed);
    ped.reset();
    scene.reset(seed);
    let cfg = scene.config().clone();
    loop {
        scene.snapshot_into(0, &mut snapshot);
        let view = tracker.update(&cfg, &snapshot);
        let obs = view.observation(&cfg, 0);
        let decision = car.decide_view(scene.steps(), view);
        d.f32s(&obs);
        if let Some(b) = car.beliefs() {
            d.f32s(b.belief(0));
        }
        d.bytes(&[decision.action.code() as u8]);
        d.bytes(&[decision.proposed.map_or(9, |a| a.code() as u8)]);
        d.f32s(&decision.probs);
        d.text(&format!("{:?}", decision.plan));
        d.text(
            &decision
                .override_reason
                .map_or(String::new(), |r| r.to_string()),
        );
        d.bytes(&decision.cola_updates.to_le_bytes());
        let pd = ped.act(&scene.observation(0), &mut ped_rng);
        let r = scene.step(decision.action, &[pd.action]);
        if let Some(o) = r.outcome {
            d.text(&format!("{o:?}"));
            break;
        }
    }
    d.f32s(&[
        scene.car_return(),
        scene.pedestrian_returns()[0],
        scene.min_clearance(),
    ]);
}

#[test]
fn a_one_pedestrian_scene_reproduces_the_golden_master() {
    let scenario = ScenarioConfig::default();
    let mut digest = Digest::new();
    let mut scene = Scene::new(&scenario);
    for car_name in CARS {
        for ped_name in PEDESTRIANS {
            let mut c = car(car_name, &scenario);
            let mut p = pedestrian(ped_name, &scenario);
            for e in 0..EPISODES {
                let seed = derive_seed(2024, e);
                scene_episode(&mut c, p.as_mut(), &mut scene, seed, &mut digest);
            }
        }
    }
    assert_eq!(
        digest.0, GOLDEN,
        "scene path digest {:#018x} differs from the golden master {GOLDEN:#018x}",
        digest.0
    );
}

#[test]
fn single_pedestrian_episodes_match_the_golden_master() {
    let scenario = ScenarioConfig::default();
    let mut digest = Digest::new();
    let mut env = Env::new(&scenario);
    for car_name in CARS {
        for ped_name in PEDESTRIANS {
            let mut c = car(car_name, &scenario);
            let mut p = pedestrian(ped_name, &scenario);
            for e in 0..EPISODES {
                let seed = derive_seed(2024, e);
                episode(&mut c, p.as_mut(), &mut env, seed, &mut digest);
            }
        }
    }
    assert_eq!(
        digest.0,
        GOLDEN,
        "digest {:#018x} of {} episodes differs from the golden master {GOLDEN:#018x}",
        digest.0,
        CARS.len() * PEDESTRIANS.len() * EPISODES as usize
    );
}
