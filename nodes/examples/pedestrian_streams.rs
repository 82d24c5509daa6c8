//! Observation streams of one pedestrian model each, from the sim crate's
//! scenario, for the rclpy harness (tests/test_nodes.py) to publish into the
//! inference node: one JSON object per line,
//! `{"model": "level0_type2", "episode": 0, "step": 0, "values": [12 floats]}`.
//!
//! The car brakes to a stop (so no episode ends early and every pedestrian
//! crosses), the pedestrian is the named model acting on each observation.
//!
//! ```sh
//! cargo run -p lkmrl-nodes --example pedestrian_streams -- \
//!     --models level0_type1,level0_type2,level0_type3,level1 --steps 200 --seed 3 \
//!     --level1-model target/lkmrl-test-models/level1_pedestrian
//! ```

use lkmrl_agent::{load_model, ActionSelection, PolicyAgent};
use lkmrl_sim::{
    derive_seed, Action, Agent, Env, Level0Pedestrian, PedestrianType, ScenarioConfig, SimRng,
};
use rand::SeedableRng;

fn main() -> Result<(), Box<dyn std::error::Error>> {
    let mut models = vec!["level0_type1".to_string()];
    let mut steps = 200u32;
    let mut seed = 0u64;
    let mut level1_model: Option<String> = None;
    let mut args = std::env::args().skip(1);
    while let Some(a) = args.next() {
        let mut value = || args.next().ok_or(format!("{a} needs a value"));
        match a.as_str() {
            "--models" => models = value()?.split(',').map(str::to_owned).collect(),
            "--steps" => steps = value()?.parse()?,
            "--seed" => seed = value()?.parse()?,
            "--level1-model" => level1_model = Some(value()?),
            other => return Err(format!("unknown argument {other}").into()),
        }
    }
    let cfg = ScenarioConfig::default();
    let mut env = Env::new(&cfg);
    for (episode, model) in models.iter().enumerate() {
        let mut ped: Box<dyn Agent> = if model == "level1" {
            let path = level1_model
                .as_deref()
                .ok_or("level1 needs --level1-model")?;
            let (net, _) = load_model(path)?;
            Box::new(PolicyAgent::new(net, "level1", ActionSelection::Sample))
        } else {
            let kind = PedestrianType::from_name(model).ok_or(format!("unknown model {model}"))?;
            Box::new(Level0Pedestrian::new(kind, &cfg))
        };
        let episode_seed = derive_seed(seed, episode as u64);
        let mut rng = SimRng::seed_from_u64(derive_seed(episode_seed, 1));
        let mut obs = env.reset(episode_seed);
        for step in 0..steps {
            println!(
                "{{\"model\":\"{model}\",\"episode\":{episode},\"step\":{step},\"values\":{:?}}}",
                obs
            );
            let p = ped.act(&obs, &mut rng);
            if env.step(Action::Decelerate, p.action).outcome.is_some() {
                break;
            }
            obs = env.observation();
        }
    }
    Ok(())
}
