//! The trainer's tch forward pass and the agent crate's forward
//! pass agree on the same model file; and a short training run learns.

use lkmrl_agent::{
    load_model, save_model, ActionSelection, ModelMeta, PolicyAgent, PolicyNet, Role,
};
use lkmrl_sim::{
    derive_seed, run_episode, Agent, Env, Level0Car, Level0Pedestrian, Observation, PedestrianType,
    ScenarioConfig,
};
use lkmrl_trainer::a3c::{A3cConfig, A3cRun, Learner, Opponents, PlateauConfig, TrainState};
use lkmrl_trainer::net;
use std::path::{Path, PathBuf};

fn temp_dir(name: &str) -> PathBuf {
    let d = std::env::temp_dir().join(format!("lkmrl-trainer-{name}-{}", std::process::id()));
    std::fs::create_dir_all(&d).unwrap();
    d
}

/// Observations of real episodes (several speeds, both agents moving).
fn observations(cfg: &ScenarioConfig, n: usize) -> Vec<Observation> {
    let mut env = Env::new(cfg);
    let mut out = Vec::new();
    let mut car = Level0Car::new(cfg);
    let mut ped = Level0Pedestrian::new(PedestrianType::Type1, cfg);
    let mut seed = 0;
    while out.len() < n {
        seed += 1;
        lkmrl_sim::run_episode_with(&mut env, &mut car, &mut ped, seed, |r| {
            out.push(*r.observation)
        });
    }
    out.truncate(n);
    out
}

/// max |a - b| / max |b| over all outputs.
fn rel_err(a: &[f32], b: &[f32]) -> f32 {
    let scale = b.iter().fold(0.0f32, |m, v| m.max(v.abs())).max(1e-12);
    a.iter()
        .zip(b)
        .fold(0.0f32, |m, (x, y)| m.max((x - y).abs()))
        / scale
}

fn check_file(path: &Path, cfg: &ScenarioConfig) {
    tch::set_num_threads(1);
    let (net, _) = load_model(path).expect("model loads");
    let obs = observations(cfg, 500);
    let flat: Vec<f32> = obs.iter().flatten().copied().collect();
    let (tch_probs, tch_values) = net::forward_no_grad(
        net.actor_params(),
        net.critic_params(),
        net.normalization(),
        &flat,
    );
    let na_probs: Vec<f32> = obs.iter().flat_map(|o| net.probabilities(o)).collect();
    let na_values: Vec<f32> = obs.iter().map(|o| net.value(o)).collect();
    let tp: Vec<f32> = tch_probs.iter().flatten().copied().collect();
    let ep = rel_err(&tp, &na_probs);
    let ev = rel_err(&tch_values, &na_values);
    assert!(
        ep <= 1e-5,
        "{}: actor probabilities differ, relative error {ep}",
        path.display()
    );
    assert!(
        ev <= 1e-5,
        "{}: critic values differ, relative error {ev}",
        path.display()
    );
    // Per element too, for the probabilities (all well away from 0).
    for (a, b) in tp.iter().zip(&na_probs) {
        assert!((a - b).abs() <= 1e-5 * b.abs().max(1e-3), "{a} vs {b}");
    }
}

#[test]
fn tch_and_the_agent_crate_agree_on_a_model_file() {
    let cfg = ScenarioConfig::default();
    let dir = temp_dir("parity");
    // Full-scale output layer, so the probabilities are far from uniform.
    let (actor, critic) = net::init_actor_critic(42, 1.0);
    let pn = PolicyNet::new(actor, critic, net::scenario_normalization(&cfg)).unwrap();
    let meta = ModelMeta::new("parity", Role::Car, 1, 42, Default::default());
    save_model(dir.join("parity"), &pn, &meta).unwrap();
    check_file(&dir.join("parity"), &cfg);
    std::fs::remove_dir_all(&dir).ok();
}

#[test]
fn tch_and_the_agent_crate_agree_on_the_shipped_models() {
    let cfg = ScenarioConfig::default();
    let models = Path::new(env!("CARGO_MANIFEST_DIR")).join("../models");
    // The shipped models are part of the repository: each one is checked.
    for name in [
        "level1_car",
        "level2_car",
        "level2_control_car",
        "level1_pedestrian",
    ] {
        check_file(&models.join(name), &cfg);
    }
}

fn mean_return(net: &PolicyNet, cfg: &ScenarioConfig, episodes: u64) -> f32 {
    let mut env = Env::new(cfg);
    let mut car = PolicyAgent::new(net.clone(), "car", ActionSelection::Sample);
    let mut ped = Level0Pedestrian::new(PedestrianType::Type2, cfg);
    (0..episodes)
        .map(|e| run_episode(&mut env, &mut car, &mut ped, derive_seed(777, e)).car_return)
        .sum::<f32>()
        / episodes as f32
}

#[test]
fn short_training_beats_the_initial_policy() {
    let cfg = ScenarioConfig::default();
    let norm = net::scenario_normalization(&cfg);
    let a3c = A3cConfig {
        workers: 1, // one worker: the run is a pure function of the seed
        envs_per_worker: 4,
        // A light profile (seconds in a debug build): lr 1e-3 instead of the
        // pipeline's 1e-4 so 150 episodes show a clear improvement.
        lr_schedule: vec![1e-3],
        max_episodes: 150,
        checkpoint_every: 0,
        log_every: 100,
        plateau: PlateauConfig {
            stop_at_final_plateau: false,
            ..Default::default()
        },
        ..Default::default()
    };
    let (actor, critic) = net::init_actor_critic(5, a3c.actor_init_scale);
    let initial = PolicyNet::new(actor.clone(), critic.clone(), norm).unwrap();
    let run = A3cRun {
        cfg: &a3c,
        scenario: &cfg,
        norm,
        learner: Learner::Car,
        seed: 5,
        label: "smoke".into(),
        show_progress: false,
        checkpoint: None,
    };
    let factory = |_w: usize| {
        Opponents::uniform(vec![
            Box::new(Level0Pedestrian::new(PedestrianType::Type2, &cfg)) as Box<dyn Agent + Send>,
        ])
    };
    let t0 = std::time::Instant::now();
    let (state, stats) = run
        .train(TrainState::new(actor, critic, 1), &factory)
        .unwrap();
    let train_s = t0.elapsed().as_secs_f64();
    let trained = state.policy_net(norm);
    let before = mean_return(&initial, &cfg, 40);
    let after = mean_return(&trained, &cfg, 40);
    eprintln!(
        "smoke: {} steps, {} updates in {train_s:.1} s; mean return {before:.2} -> {after:.2}",
        stats.env_steps, stats.updates
    );
    assert!(after > before + 5.0, "no learning: {before} -> {after}");
}
