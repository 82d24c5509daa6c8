//! Helpers shared by the integration tests.
#![allow(dead_code)]

use lkmrl_agent::{PolicyNet, Role};
use lkmrl_bag_tool::synth::{synthesize, SynthOptions};
use lkmrl_bags::WriterOptions;
use lkmrl_sim::{derive_seed, SimRng};
use rand::SeedableRng;
use std::path::{Path, PathBuf};
use std::sync::atomic::{AtomicU32, Ordering};

/// A fresh, empty folder under target/tmp (this test binary's folders of
/// earlier runs are removed at its first call).
pub fn tmp(name: &str) -> PathBuf {
    static N: AtomicU32 = AtomicU32::new(0);
    static CLEAN: std::sync::Once = std::sync::Once::new();
    let base = Path::new(env!("CARGO_TARGET_TMPDIR"))
        .join("lkmrl-bag-tool-tests")
        .join(env!("CARGO_CRATE_NAME"));
    CLEAN.call_once(|| {
        let _ = std::fs::remove_dir_all(&base);
    });
    let dir = base.join(format!(
        "{name}-{}-{}",
        std::process::id(),
        N.fetch_add(1, Ordering::SeqCst)
    ));
    let _ = std::fs::remove_dir_all(&dir);
    std::fs::create_dir_all(&dir).unwrap();
    dir
}

/// A synthetic bag of `episodes` simulator episodes at `dir/name`.
pub fn synth_bag(dir: &Path, name: &str, episodes: u32, opts: &WriterOptions) -> PathBuf {
    let bag = dir.join(name);
    synthesize(
        &bag,
        &SynthOptions {
            episodes,
            ..Default::default()
        },
        opts,
        |_| {},
    )
    .unwrap();
    bag
}

/// Error text of a result that must fail.
pub fn err_text<T: std::fmt::Debug, E: std::fmt::Display>(r: Result<T, E>) -> String {
    match r {
        Ok(v) => panic!("expected an error, got {v:?}"),
        Err(e) => e.to_string(),
    }
}

/// Writes seeded, untrained test models (car policy, level-1 pedestrian,
/// COLA buffer) into `dir`, through the agent crate's save functions. For
/// these tests only (the node suite's own test models come from
/// `nodes/examples/make_test_models.rs`).
pub fn write_test_models(dir: &Path, seed: u64) -> anyhow::Result<()> {
    use lkmrl_agent::layout::{ACTOR_LAYOUT, ACTOR_PARAMS, CRITIC_LAYOUT, CRITIC_PARAMS};
    use lkmrl_agent::{save_model, GradientBufferWriter, GradientDtype, ModelMeta, Normalization};
    use rand::Rng;
    std::fs::create_dir_all(dir)?;
    let norm = || {
        let m = [30.0, 5.0, 8.0, 0.5, 0.0, 0.0];
        let s = [17.0, 3.0, 4.0, 1.0, 0.8, 0.8];
        Normalization::new(
            std::array::from_fn(|i| m[i % 6]),
            std::array::from_fn(|i| s[i % 6]),
        )
        .expect("valid")
    };
    let init = |layout: &[lkmrl_agent::layout::ParamTensor], len: usize, rng: &mut SimRng| {
        let mut p = vec![0.0f32; len];
        for t in layout {
            if t.shape().len() == 2 {
                let b = (6.0 / (t.shape()[0] + t.shape()[1]) as f32).sqrt();
                for v in t.of_mut(&mut p) {
                    *v = rng.random_range(-b..b);
                }
            }
        }
        p
    };
    for (i, (name, role, level)) in [
        ("level1_car", Role::Car, 1u32),
        ("level1_pedestrian", Role::Pedestrian, 1),
    ]
    .into_iter()
    .enumerate()
    {
        let s = derive_seed(seed, i as u64);
        let mut rng = SimRng::seed_from_u64(s);
        let actor = init(&ACTOR_LAYOUT, ACTOR_PARAMS, &mut rng);
        let critic = init(&CRITIC_LAYOUT, CRITIC_PARAMS, &mut rng);
        let net = PolicyNet::new(actor, critic, norm()).map_err(|e| anyhow::anyhow!("{e}"))?;
        let mut training = serde_json::Map::new();
        training.insert(
            "note".into(),
            serde_json::json!("untrained TEST model (lkmrl-bags)"),
        );
        save_model(
            dir.join(name),
            &net,
            &ModelMeta::new(name, role, level, s, training),
        )?;
    }
    let mut rng = SimRng::seed_from_u64(derive_seed(seed, 100));
    let mut w = GradientBufferWriter::new(10, GradientDtype::F16, "level1_car")?;
    for h in ["level0_type1", "level0_type2", "level0_type3", "level1"] {
        for _ in 0..2 {
            let windows: Vec<Vec<f32>> = (0..rng.random_range(4..10))
                .map(|_| {
                    (0..ACTOR_PARAMS)
                        .map(|_| rng.random_range(-0.01f32..0.01))
                        .collect()
                })
                .collect();
            w.add_episode(h, &windows)?;
        }
    }
    w.save(dir.join("cola_buffer.safetensors"))?;
    Ok(())
}
