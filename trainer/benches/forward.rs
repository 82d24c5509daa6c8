//! The reference ratio for the vehicle-side forward pass: the same actor
//! (12→64→32→3 + softmax, same weights and normalisation) evaluated batch-1
//! by tch/libtorch, as the trainer does, and by the agent crate's own
//! `PolicyNet`, as the nodes do.

use criterion::{criterion_group, criterion_main, Criterion};
use lkmrl_agent::PolicyNet;
use lkmrl_sim::{Env, ScenarioConfig};
use lkmrl_trainer::net;
use std::hint::black_box;
use tch::{Kind, Tensor};

fn forward(c: &mut Criterion) {
    tch::set_num_threads(1);
    let cfg = ScenarioConfig::default();
    let (actor, critic) = net::init_actor_critic(7, 1.0);
    let norm = net::scenario_normalization(&cfg);
    let policy = PolicyNet::new(actor.clone(), critic, norm).expect("valid network");
    let observation = Env::new(&cfg).reset(3);

    let mut g = c.benchmark_group("actor_forward_batch1");
    g.bench_function("agent_crate", |b| {
        b.iter(|| black_box(policy.probabilities(black_box(&observation))))
    });
    let _guard = tch::no_grad_guard();
    let tch_norm = net::TchNorm::new(&norm);
    let tch_actor = Tensor::from_slice(&actor);
    g.bench_function("tch_libtorch", |b| {
        b.iter(|| {
            let x = net::observations(&tch_norm, black_box(&observation));
            let probs = net::actor_logits(&tch_actor, &x).softmax(-1, Kind::Float);
            let mut out = [0f32; 3];
            probs.flatten(0, -1).copy_data(&mut out, 3);
            black_box(out)
        })
    });
    g.finish();
}

criterion_group!(benches, forward);
criterion_main!(benches);
