//! COLA on small synthetic buffers whose gradients are known, so each
//! update can be checked against `θ ← θ − (α/D) Σ g`.

mod common;

use lkmrl_agent::layout::ACTOR_PARAMS;
use lkmrl_agent::test_support;
use lkmrl_agent::{
    BeliefConfig, BeliefFilter, CarController, CarPolicy, ColaAdapter, ColaConfig, ColaError,
    ControllerConfig, GradientBuffer, GradientBufferError, GradientBufferWriter, GradientDtype,
    MixRule, OnlineCar, TrackBeliefs, TrackConfig,
};
use lkmrl_sim::{
    Action, Agent, Env, Level0Pedestrian, Outcome, PedestrianType, ScenarioConfig, SimRng,
};
use rand::SeedableRng;
use safetensors::Dtype;

const A: &str = "level0_type1";
const B: &str = "level0_type2";

fn adapter(buffer: GradientBuffer, names: &[&str], config: ColaConfig) -> ColaAdapter {
    ColaAdapter::new(
        test_support::random_net(1).actor_params(),
        buffer,
        names,
        config,
    )
    .unwrap()
}

fn rng() -> SimRng {
    SimRng::seed_from_u64(9)
}

/// `θ_after − θ_before` element-wise.
fn step(before: &[f32], after: &[f32]) -> Vec<f32> {
    after.iter().zip(before).map(|(a, b)| a - b).collect()
}

/// One-hot belief on A, every gradient of A the constant 0.5: the update is
/// exactly `θ − (α/D)(D · 0.5)` (sums of halves are exact in f32).
#[test]
fn one_hot_belief_applies_the_formula_exactly() {
    for dtype in [GradientDtype::F32, GradientDtype::F16] {
        let buffer = test_support::constant_buffer(&[A, B], &[0.5, -3.0], 7, |_| 4, dtype);
        let config = ColaConfig::default();
        let (alpha, d) = (config.alpha, config.draws as f32);
        let mut cola = adapter(buffer, &[A, B], config);
        let base = cola.params().to_vec();
        assert!(cola.on_step(10, &[1.0, 0.0], &mut rng()));
        let expected: Vec<f32> = base.iter().map(|t| t - alpha / d * (d * 0.5)).collect();
        assert_eq!(cola.params(), &expected[..]);
        for delta in step(&base, cola.params()) {
            assert!((delta + alpha * 0.5).abs() < 1e-7);
        }
        let stats = cola.stats();
        assert_eq!(stats.updates_applied, 1);
        assert_eq!(stats.draws_per_hypothesis, vec![200, 0]);
        assert_eq!(stats.skipped_draws, 0);
    }
}

/// ArgmaxVotes: 5 of the last 10 steps voted A, 5 voted B, so exactly 100
/// draws each: `θ' = θ − α (gA + gB) / 2`.
#[test]
fn argmax_votes_split_the_draws_exactly() {
    let buffer = test_support::constant_buffer(&[A, B], &[1.0, 3.0], 5, |_| 3, GradientDtype::F32);
    let config = ColaConfig {
        mix_rule: MixRule::ArgmaxVotes,
        ..ColaConfig::default()
    };
    let alpha = config.alpha;
    let mut cola = adapter(buffer, &[A, B], config);
    let base = cola.params().to_vec();
    let mut r = rng();
    for t in 1..10 {
        let belief = if t % 2 == 0 { [0.6, 0.4] } else { [0.3, 0.7] };
        assert!(!cola.on_step(t, &belief, &mut r));
    }
    // Step 10 itself votes A: A on 2,4,6,8,10, B on 1,3,5,7,9.
    assert!(cola.on_step(10, &[0.9, 0.1], &mut r));
    assert_eq!(cola.stats().draws_per_hypothesis, vec![100, 100]);
    for delta in step(&base, cola.params()) {
        assert!((delta + alpha * 2.0).abs() < 1e-6, "{delta}");
    }
}

/// Belief 50/50 over constant gradients +1 and −1: each update moves every
/// weight by exactly `−(α/D)(n_A − n_B)`, and n_A over 100 updates is
/// binomial(20 000, 0.5) — within 5 standard deviations (±354).
#[test]
fn split_belief_samples_hypotheses_in_proportion() {
    let buffer = test_support::constant_buffer(&[A, B], &[1.0, -1.0], 3, |_| 2, GradientDtype::F32);
    let config = ColaConfig::default();
    let (alpha, d) = (config.alpha, config.draws as f32);
    let mut cola = adapter(buffer, &[A, B], config);
    let mut r = rng();
    let mut total_a = 0;
    for _ in 0..100 {
        cola.reset();
        let base = cola.params().to_vec();
        cola.on_step(10, &[0.5, 0.5], &mut r);
        let [n_a, n_b] = cola.stats().draws_per_hypothesis[..] else {
            unreachable!()
        };
        assert_eq!(n_a + n_b, 200);
        let expected = -(alpha / d) * (n_a as f32 - n_b as f32);
        for delta in step(&base, cola.params()) {
            assert!((delta - expected).abs() < 1e-6);
        }
        total_a += n_a;
    }
    assert!((total_a as i64 - 10_000).abs() < 354, "{total_a}");
}

/// A buffer where gradient (episode e, window w) of A is the constant
/// `100 e + w + 1`, episodes with 2 and 5 windows.
fn indexed_buffer() -> GradientBuffer {
    let mut writer = GradientBufferWriter::new(10, GradientDtype::F32, "test_car").unwrap();
    for (e, windows) in [2usize, 5].into_iter().enumerate() {
        let eps: Vec<Vec<f32>> = (0..windows)
            .map(|w| vec![(100 * e + w + 1) as f32; ACTOR_PARAMS])
            .collect();
        writer.add_episode(A, &eps).unwrap();
    }
    writer.finish().unwrap()
}

/// At step t the draws come from window t/L, the one covering [t, t+L);
/// only episodes that have it are drawn; none having it skips every draw.
#[test]
fn lookahead_uses_the_next_window_of_episodes_that_have_it() {
    let config = ColaConfig {
        alpha: 1.0,
        draws: 4,
        ..ColaConfig::default()
    };
    let mut cola = adapter(indexed_buffer(), &[A], config);
    let mut r = rng();
    let mut check = |cola: &mut ColaAdapter, t: u32, expected: Option<f32>| {
        cola.reset();
        let base = cola.params().to_vec();
        let moved = cola.on_step(t, &[1.0], &mut r);
        assert_eq!(moved, expected.is_some(), "step {t}");
        let delta = step(&base, cola.params());
        let want = -expected.unwrap_or(0.0);
        assert!(
            delta.iter().all(|d| (d - want).abs() < 1e-4),
            "step {t}: {} vs {want}",
            delta[0]
        );
    };
    // Window 1 exists in both episodes: values 2 and 102, mean between.
    // Window 3 only in episode 1: value 104. Window 5: no episode.
    check(&mut cola, 30, Some(104.0));
    check(&mut cola, 40, Some(105.0));
    check(&mut cola, 50, None);
    assert_eq!(cola.stats().skipped_draws, 4);
    assert_eq!(cola.stats().updates_applied, 0);
    cola.reset();
    cola.on_step(10, &[1.0], &mut r);
    let d = cola.base_params()[0] - cola.params()[0];
    // Four draws of {2, 102}: the mean is (2k + 102(4−k))/4 for some k.
    assert!(
        (0..=4).any(|k| (d - (2.0 * k as f32 + 102.0 * (4 - k) as f32) / 4.0).abs() < 1e-3),
        "{d}"
    );
}

#[test]
fn updates_happen_only_every_l_steps_and_reset_restores_the_base() {
    let buffer = test_support::constant_buffer(&[A], &[1.0], 2, |_| 10, GradientDtype::F32);
    let mut cola = adapter(buffer, &[A], ColaConfig::default());
    let base = cola.base_params().to_vec();
    let mut r = rng();
    let updated: Vec<u32> = (0..=45)
        .filter(|&t| cola.on_step(t, &[1.0], &mut r))
        .collect();
    assert_eq!(updated, vec![10, 20, 30, 40]);
    assert_eq!(cola.stats().updates_applied, 4);
    assert_ne!(cola.params(), &base[..]);
    cola.reset();
    assert_eq!(cola.params(), &base[..]);
    assert_eq!(cola.stats().updates_applied, 0);
    assert_eq!(cola.stats().draws_per_hypothesis, vec![0]);
}

/// A belief hypothesis without buffer gradients counts as a zero gradient:
/// its draws are skipped and the step shrinks (still divided by D).
#[test]
fn draws_for_a_hypothesis_without_gradients_are_skipped() {
    let buffer = test_support::constant_buffer(&[A], &[1.0], 2, |_| 3, GradientDtype::F32);
    let config = ColaConfig::default();
    let (alpha, d) = (config.alpha, config.draws as f32);
    let mut cola = adapter(buffer, &[A, "level1"], config);
    let base = cola.params().to_vec();
    assert!(!cola.on_step(10, &[0.0, 1.0], &mut rng()));
    assert_eq!(cola.params(), &base[..]);
    assert_eq!(cola.stats().skipped_draws, 200);
    assert!(cola.on_step(20, &[0.5, 0.5], &mut rng()));
    let n_a = cola.stats().draws_per_hypothesis[0] as f32;
    assert_eq!(cola.stats().skipped_draws as f32, 200.0 + (200.0 - n_a));
    let expected = -(alpha / d) * n_a;
    assert!((cola.params()[0] - base[0] - expected).abs() < 1e-6);
}

#[test]
fn adapter_configuration_errors() {
    let buffer = || test_support::constant_buffer(&[A], &[1.0], 1, |_| 1, GradientDtype::F32);
    let base = test_support::random_net(1);
    let new = |buffer, names: &[&str], config| {
        ColaAdapter::new(base.actor_params(), buffer, names, config).unwrap_err()
    };
    let config = ColaConfig {
        window_length: 5,
        ..ColaConfig::default()
    };
    assert_eq!(
        new(buffer(), &[A], config),
        ColaError::WindowLength {
            config: 5,
            buffer: 10
        }
    );
    assert!(matches!(
        new(buffer(), &[B], ColaConfig::default()),
        ColaError::NoCommonHypothesis { .. }
    ));
    let config = ColaConfig {
        draws: 0,
        ..ColaConfig::default()
    };
    assert_eq!(new(buffer(), &[A], config), ColaError::NoDraws);
    assert_eq!(
        ColaAdapter::new(&[0.0; 10], buffer(), &[A], ColaConfig::default()).unwrap_err(),
        ColaError::BaseLength { found: 10 }
    );
    let parsed: ColaConfig =
        serde_json::from_str(r#"{"alpha": 0.01, "mix_rule": "argmax_votes"}"#).unwrap();
    assert_eq!(parsed.alpha, 0.01);
    assert_eq!(parsed.mix_rule, MixRule::ArgmaxVotes);
    assert_eq!(parsed.draws, 200);
}

#[test]
fn buffer_file_round_trip_in_both_precisions() {
    let dir = common::scratch_dir("cola_round_trip");
    for dtype in [GradientDtype::F16, GradientDtype::F32] {
        let mut writer = GradientBufferWriter::new(10, dtype, "level1_car").unwrap();
        // Ragged episodes: 3, 1 and 0 windows for A; 2 for B.
        let gradient = |k: usize| -> Vec<f32> {
            (0..ACTOR_PARAMS)
                .map(|i| ((i + 7 * k) % 64) as f32 * 0.25 - 8.0)
                .collect()
        };
        writer
            .add_episode(A, &[gradient(0), gradient(1), gradient(2)])
            .unwrap();
        writer.add_episode(B, &[gradient(3), gradient(4)]).unwrap();
        writer.add_episode(A, &[gradient(5)]).unwrap();
        writer.add_episode(A, &[]).unwrap();
        let path = dir.join(format!("{dtype:?}.safetensors"));
        let saved = writer.save(&path).unwrap();
        let loaded = GradientBuffer::load(&path).unwrap();
        assert_eq!(loaded, saved);
        assert_eq!(loaded.dtype(), dtype);
        assert_eq!(loaded.window_length(), 10);
        assert_eq!(loaded.source_model(), "level1_car");
        let a = loaded.hypothesis(A).unwrap();
        assert_eq!(a.window_counts(), &[3, 1, 0]);
        assert_eq!(loaded.hypotheses()[1].name(), B);
        let mut out = [0.0f32; ACTOR_PARAMS];
        a.gradient_into(1, 0, &mut out);
        assert_eq!(out.to_vec(), gradient(5), "values are exact in f16 too");
        let size = std::fs::metadata(&path).unwrap().len() as usize;
        let element = if dtype == GradientDtype::F16 { 2 } else { 4 };
        // 3 × 3 + 1 × 2 padded windows, plus a small header.
        assert!(size > 11 * ACTOR_PARAMS * element && size < 11 * ACTOR_PARAMS * element + 2000);
    }
}

#[test]
fn writer_refuses_bad_gradients() {
    let mut writer = GradientBufferWriter::new(10, GradientDtype::F16, "m").unwrap();
    let err = writer.add_episode(A, &[vec![0.0; 3000]]).unwrap_err();
    assert!(matches!(
        err,
        GradientBufferError::GradientLength { found: 3000, .. }
    ));
    let mut g = vec![0.0; ACTOR_PARAMS];
    g[17] = 1e6; // beyond f16's 65504
    let err = writer.add_episode(A, &[g.clone()]).unwrap_err();
    assert_eq!(
        err.to_string(),
        "hypothesis level0_type1: window 0 element 17 is 1000000, not finite in f16"
    );
    g[17] = f32::NAN;
    let mut f32_writer = GradientBufferWriter::new(10, GradientDtype::F32, "m").unwrap();
    assert!(f32_writer.add_episode(A, &[g]).is_err());
    assert!(matches!(
        f32_writer.finish(),
        Err(GradientBufferError::NoEpisodes)
    ));
    assert!(matches!(
        GradientBufferWriter::new(0, GradientDtype::F32, "m"),
        Err(GradientBufferError::WindowLength)
    ));
}

/// Saves a small buffer, applies `edit`, and returns the load error.
fn load_error(
    test: &str,
    edit: impl FnOnce(
        &mut std::collections::BTreeMap<String, common::RawTensor>,
        &mut std::collections::HashMap<String, String>,
    ),
) -> String {
    let path = common::scratch_dir(test).join("buffer.safetensors");
    let buffer =
        test_support::constant_buffer(&[A, B], &[1.0, 2.0], 2, |e| e + 1, GradientDtype::F16);
    buffer.save(&path).unwrap();
    common::rewrite_tensors(&path, edit);
    GradientBuffer::load(&path).unwrap_err().to_string()
}

#[test]
fn bad_buffer_files_are_refused() {
    let cases: Vec<(&str, String)> = vec![
        (
            "metadata `format` is \"x\", expected \"lkmrl-cola-gradients\"",
            load_error("b_format", |_, m| {
                m.insert("format".into(), "x".into());
            }),
        ),
        (
            "metadata `format_version` is \"2\", expected \"1\"",
            load_error("b_version", |_, m| {
                m.insert("format_version".into(), "2".into());
            }),
        ),
        (
            "metadata `window_length` is missing",
            load_error("b_window", |_, m| {
                m.remove("window_length");
            }),
        ),
        (
            "metadata `dtype` is \"bf16\", expected f16 or f32",
            load_error("b_dtype_meta", |_, m| {
                m.insert("dtype".into(), "bf16".into());
            }),
        ),
        (
            "tensor level0_type2.window_counts is missing",
            load_error("b_missing", |t, _| {
                t.remove("level0_type2.window_counts");
            }),
        ),
        (
            "unexpected tensor level1.gradients (not part of this format)",
            load_error("b_extra", |t, _| {
                let a = t["level0_type1.gradients"].clone();
                t.insert("level1.gradients".into(), a);
            }),
        ),
        (
            "tensor level0_type1.gradients has dtype F32, expected F16",
            load_error("b_dtype", |t, _| {
                let (_, shape, bytes) = t["level0_type1.gradients"].clone();
                let wide: Vec<u8> = bytes
                    .chunks(2)
                    .flat_map(|c| half::f16::from_le_bytes([c[0], c[1]]).to_f32().to_le_bytes())
                    .collect();
                t.insert("level0_type1.gradients".into(), (Dtype::F32, shape, wide));
            }),
        ),
        (
            "tensor level0_type1.gradients has shape [2, 2, 3010], expected [episodes, max_windows, 3011]",
            load_error("b_shape", |t, _| {
                t.insert(
                    "level0_type1.gradients".into(),
                    (Dtype::F16, vec![2, 2, 3010], vec![0; 2 * 2 * 3010 * 2]),
                );
            }),
        ),
        (
            "level0_type1.window_counts episode 1 has window count 3, outside [0, 2]",
            load_error("b_counts", |t, _| {
                let counts: Vec<u8> = [1i32, 3].iter().flat_map(|c| c.to_le_bytes()).collect();
                t.insert("level0_type1.window_counts".into(), (Dtype::I32, vec![2], counts));
            }),
        ),
        (
            "tensor level0_type2.gradients element 4 is NaN, not finite",
            load_error("b_nan", |t, _| {
                let (_, _, bytes) = t.get_mut("level0_type2.gradients").unwrap();
                bytes[8..10].copy_from_slice(&half::f16::NAN.to_le_bytes());
            }),
        ),
    ];
    for (expected, msg) in cases {
        assert!(msg.contains("buffer.safetensors: "), "{msg}");
        assert!(
            msg.ends_with(expected),
            "{msg}\n  expected to end with: {expected}"
        );
    }
    let path = common::scratch_dir("b_truncated").join("buffer.safetensors");
    test_support::constant_buffer(&[A], &[1.0], 2, |_| 2, GradientDtype::F16)
        .save(&path)
        .unwrap();
    let bytes = std::fs::read(&path).unwrap();
    std::fs::write(&path, &bytes[..bytes.len() / 2]).unwrap();
    let msg = GradientBuffer::load(&path).unwrap_err().to_string();
    assert!(msg.contains("not a valid safetensors file"), "{msg}");
}

/// One episode of `car` (with its belief filter) against `ped`; returns
/// the summary and the decisions.
fn drive(
    car: &mut OnlineCar,
    ped: &mut dyn Agent,
    cfg: &ScenarioConfig,
    seed: u64,
) -> (Outcome, u32, f32, Vec<Action>) {
    let mut env = Env::new(cfg);
    let mut rng = lkmrl_sim::SimRng::seed_from_u64(seed);
    car.begin_episode(seed);
    ped.reset();
    let mut o = env.reset(seed);
    let mut actions = Vec::new();
    let mut step = 0;
    loop {
        let a = car.decide(step, &o).action;
        actions.push(a);
        let r = env.step(a, ped.act(&o, &mut rng).action);
        step += 1;
        o = env.observation();
        if let Some(out) = r.outcome {
            return (out, env.steps(), env.car_return(), actions);
        }
    }
}

/// With α = 0 the COLA car is the base policy: same decisions, same
/// episode (its gradient draws use their own generator, so the action
/// sampling is not shifted). With α > 0 it adapts every L steps.
#[test]
fn cola_car_runs_in_the_simulator() {
    let cfg = ScenarioConfig::default();
    let net = test_support::random_net(11);
    let names = ["level0_type1", "level0_type2", "level0_type3"];
    let buffer = common::random_buffer(&names, 4, 20, GradientDtype::F16, 2);
    let controller = |cola: Option<ColaAdapter>| {
        CarController::new(
            CarPolicy::Network {
                net: net.clone(),
                cola,
            },
            &cfg,
            ControllerConfig::default(),
        )
        .unwrap()
    };
    let make = |alpha: f32| {
        let belief = BeliefFilter::standard(&cfg, None, BeliefConfig::default()).unwrap();
        let config = ColaConfig {
            alpha,
            ..ColaConfig::default()
        };
        let adapter = ColaAdapter::new(net.actor_params(), buffer.clone(), &names, config).unwrap();
        OnlineCar::new(
            controller(Some(adapter)),
            Some(TrackBeliefs::new(belief, TrackConfig::default())),
        )
    };
    let mut ped = Level0Pedestrian::new(PedestrianType::Type2, &cfg);
    let mut base = OnlineCar::new(controller(None), None);
    let mut frozen = make(0.0);
    for seed in 0..5 {
        let a = drive(&mut base, &mut ped, &cfg, seed);
        let b = drive(&mut frozen, &mut ped, &cfg, seed);
        assert_eq!(a, b);
    }
    let mut adapting = make(1.0);
    adapting
        .beliefs_mut()
        .unwrap()
        .set_oracle(0, Some("level0_type2"))
        .unwrap();
    let (_, steps, _, _) = drive(&mut adapting, &mut ped, &cfg, 0);
    let adapter = adapting.controller().cola().unwrap();
    let stats = adapter.stats();
    // An update at every t = 10k < steps, as long as window k exists (the
    // buffer's episodes have 20 windows); later draws are all skipped.
    let expected = ((steps - 1) / 10).min(19);
    assert!(steps > 30);
    assert_eq!(stats.updates_applied as u32, expected);
    assert_eq!(
        stats.draws_per_hypothesis[0], 0,
        "oracle: only type 2 drawn"
    );
    assert_ne!(adapter.params(), net.actor_params());
    adapting.begin_episode(1);
    assert_eq!(
        adapting.controller().cola().unwrap().params(),
        net.actor_params()
    );
}
