//! Smoke test of the libtorch set-up: a 12→64→32→3 MLP (the actor's shape)
//! trains with forward, backward and Adam on CPU, deterministically.

use tch::{nn, nn::Module, nn::OptimizerConfig, Device, Kind, Tensor};

const STEPS: usize = 50;

/// Trains on a fixed-seed batch of 64 and returns the loss of every step.
fn train(seed: i64) -> Vec<f64> {
    tch::manual_seed(seed);
    let vs = nn::VarStore::new(Device::Cpu);
    let root = vs.root();
    let net = nn::seq()
        .add(nn::linear(&root / "l1", 12, 64, Default::default()))
        .add_fn(|x| x.relu())
        .add(nn::linear(&root / "l2", 64, 32, Default::default()))
        .add_fn(|x| x.relu())
        .add(nn::linear(&root / "l3", 32, 3, Default::default()));
    let mut opt = nn::Adam::default().build(&vs, 1e-3).expect("Adam");

    let opts = (Kind::Float, Device::Cpu);
    let x = Tensor::randn([64, 12], opts);
    // Labels from a fixed random linear rule, so there is something to learn.
    let labels = x.matmul(&Tensor::randn([12, 3], opts)).argmax(-1, false);

    (0..STEPS)
        .map(|_| {
            let logits = net.forward(&x);
            assert_eq!(logits.size(), [64, 3]);
            let loss = logits.cross_entropy_for_logits(&labels);
            opt.backward_step(&loss);
            loss.double_value(&[])
        })
        .collect()
}

#[test]
fn mlp_trains_deterministically() {
    tch::set_num_threads(1);
    let losses = train(42);
    let (first, last) = (losses[0], losses[STEPS - 1]);
    assert!(losses.iter().all(|l| l.is_finite()), "{losses:?}");
    assert!(
        last < 0.9 * first,
        "loss did not decrease: {first} -> {last}"
    );
    // Same seed, same thread count: bit-identical losses.
    assert_eq!(losses, train(42));
}
