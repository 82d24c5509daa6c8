//! Forward pass, layout and action selection against hand-computed cases.

use lkmrl_agent::layout::{
    find_tensor, slot, ACTOR_LAYOUT, ACTOR_PARAMS, CRITIC_LAYOUT, CRITIC_PARAMS, HIDDEN2,
};
use lkmrl_agent::{
    actor_logits, softmax, ActionSelection, NetworkError, Normalization, PolicyAgent, PolicyNet,
};
use lkmrl_sim::{Action, Agent, SimRng};
use rand::SeedableRng;

/// Sets element `[row, col]` (torch indexing) of a named weight, or `[row]`
/// of a bias, in a flat vector.
fn set(params: &mut [f32], name: &str, index: &[usize], value: f32) {
    let t = find_tensor(name).unwrap();
    let flat = match (t.shape(), index) {
        ([_, cols], [r, c]) => r * cols + c,
        ([_], [r]) => *r,
        _ => panic!("index {index:?} does not fit {name} {:?}", t.shape()),
    };
    t.of_mut(params)[flat] = value;
}

/// A network whose outputs follow by hand (see the comments): input
/// normalisation mean 1, std 2; `obs = [3, -1, 5, ...]` → `x' = [1, -1, 2, 0…]`.
fn hand_net() -> PolicyNet {
    let mut actor = vec![0.0; ACTOR_PARAMS];
    let mut critic = vec![0.0; CRITIC_PARAMS];
    for (params, net) in [(&mut actor, "actor"), (&mut critic, "critic")] {
        let n = |s: &str| format!("{net}.{s}");
        // h1[0] = relu(x'0 + 0.5) = 1.5; h1[1] = relu(x'1) = relu(-1) = 0;
        // h1[2] = relu(x'2) = 2; the other 61 units are 0.
        set(params, &n("fc1.weight"), &[0, 0], 1.0);
        set(params, &n("fc1.bias"), &[0], 0.5);
        set(params, &n("fc1.weight"), &[1, 1], 1.0);
        set(params, &n("fc1.weight"), &[2, 2], 1.0);
        // h2[0] = relu(2·1.5 + 1·2) = 5; h2[1] = relu(100·0 - 1) = 0;
        // h2[2] = relu(0.25) = 0.25.
        set(params, &n("fc2.weight"), &[0, 0], 2.0);
        set(params, &n("fc2.weight"), &[0, 2], 1.0);
        set(params, &n("fc2.weight"), &[1, 1], 100.0);
        set(params, &n("fc2.bias"), &[1], -1.0);
        set(params, &n("fc2.bias"), &[2], 0.25);
    }
    // Logits: z0 = h2[0] = 5, z1 = 4·h2[2] = 1, z2 = bias 3.
    set(&mut actor, "actor.out.weight", &[0, 0], 1.0);
    set(&mut actor, "actor.out.weight", &[1, 2], 4.0);
    set(&mut actor, "actor.out.bias", &[2], 3.0);
    // Value: 2·h2[0] - 1 + 7·h2[1] = 9.
    set(&mut critic, "critic.out.weight", &[0, 0], 2.0);
    set(&mut critic, "critic.out.weight", &[0, 1], 7.0);
    set(&mut critic, "critic.out.bias", &[0], -1.0);
    PolicyNet::new(
        actor,
        critic,
        Normalization::new([1.0; 12], [2.0; 12]).unwrap(),
    )
    .unwrap()
}

const HAND_OBS: [f32; 12] = [3.0, -1.0, 5.0, 1.0, 1.0, 1.0, 1.0, 1.0, 1.0, 1.0, 1.0, 1.0];

#[test]
fn actor_forward_matches_hand_computation() {
    let net = hand_net();
    let logits = actor_logits(net.actor_params(), net.normalization(), &HAND_OBS);
    assert_eq!(logits, [5.0, 1.0, 3.0]);
    let e = [5.0f64.exp(), 1.0f64.exp(), 3.0f64.exp()];
    let sum: f64 = e.iter().sum();
    let probs = net.probabilities(&HAND_OBS);
    for (p, e) in probs.iter().zip(e) {
        assert!((f64::from(*p) - e / sum).abs() < 1e-6, "{probs:?}");
    }
}

#[test]
fn critic_forward_matches_hand_computation() {
    assert_eq!(hand_net().value(&HAND_OBS), 9.0);
}

#[test]
fn softmax_is_stable_for_huge_logits() {
    let p = softmax(&[1000.0, 1000.0, -1000.0]);
    assert_eq!(p, [0.5, 0.5, 0.0]);
    let p = softmax(&[-1e30, 0.0, -1e30]);
    assert_eq!(p, [0.0, 1.0, 0.0]);
}

#[test]
fn layout_offsets_and_sizes() {
    let expect = [
        ("fc1.weight", vec![64, 12], 0),
        ("fc1.bias", vec![64], 768),
        ("fc2.weight", vec![32, 64], 832),
        ("fc2.bias", vec![32], 2880),
        ("out.weight", vec![3, 32], 2912),
        ("out.bias", vec![3], 3008),
    ];
    for (t, (name, shape, offset)) in ACTOR_LAYOUT.iter().zip(&expect) {
        assert_eq!(t.name, format!("actor.{name}"));
        assert_eq!(t.shape(), &shape[..]);
        assert_eq!(t.offset, *offset);
    }
    assert_eq!(ACTOR_PARAMS, 3011);
    assert_eq!(CRITIC_LAYOUT[slot::OUT_WEIGHT].shape(), &[1, 32]);
    assert_eq!(CRITIC_LAYOUT[slot::OUT_BIAS].offset, 2944);
    assert_eq!(CRITIC_PARAMS, 2945);
    // Contiguous, no gaps: each tensor starts where the previous ended.
    for layout in [&ACTOR_LAYOUT, &CRITIC_LAYOUT] {
        for pair in layout.windows(2) {
            assert_eq!(pair[0].range().end, pair[1].offset);
        }
    }
}

/// A gradient that is non-zero only on `actor.out.weight[1, 5]` in the flat
/// layout, added element-wise, changes exactly that weight: only logit 1
/// moves, by `Δw · h2[5]`.
#[test]
fn flat_gradient_changes_exactly_the_named_weight() {
    let mut net = hand_net();
    // Make h2[5] = 0.5 via its bias so the weight has an effect.
    set(net.actor_params_mut(), "actor.fc2.bias", &[5], 0.5);
    let before = actor_logits(net.actor_params(), net.normalization(), &HAND_OBS);
    let mut gradient = vec![0.0f32; ACTOR_PARAMS];
    let out_weight = &ACTOR_LAYOUT[slot::OUT_WEIGHT];
    gradient[out_weight.offset + HIDDEN2 + 5] = -3.0; // row 1, column 5
    let original = net.actor_params().to_vec();
    net.actor_params_mut()
        .iter_mut()
        .zip(&gradient)
        .for_each(|(p, g)| *p -= g);
    let changed: Vec<usize> = (0..ACTOR_PARAMS)
        .filter(|&i| net.actor_params()[i] != original[i])
        .collect();
    assert_eq!(changed, vec![out_weight.offset + 32 + 5]);
    let after = actor_logits(net.actor_params(), net.normalization(), &HAND_OBS);
    assert_eq!(after[0], before[0]);
    assert_eq!(after[2], before[2]);
    assert_eq!(after[1], before[1] + 3.0 * 0.5);
}

#[test]
fn wrong_parameter_counts_and_bad_normalisation_are_refused() {
    let err = PolicyNet::new(
        vec![0.0; 3010],
        vec![0.0; CRITIC_PARAMS],
        Normalization::identity(),
    );
    assert_eq!(
        err.unwrap_err(),
        NetworkError::ParamCount {
            network: "actor",
            found: 3010,
            expected: 3011
        }
    );
    let mut std = [1.0; 12];
    std[4] = 0.0;
    let err = Normalization::new([0.0; 12], std).unwrap_err();
    assert_eq!(
        err.to_string(),
        "norm.std[4] = 0; every std must be finite and > 0"
    );
}

#[test]
fn greedy_selection_takes_the_most_probable_action() {
    let mut agent = PolicyAgent::new(hand_net(), "hand", ActionSelection::Greedy);
    let mut rng = SimRng::seed_from_u64(0);
    assert_eq!(agent.name(), "hand");
    for _ in 0..10 {
        assert_eq!(agent.act(&HAND_OBS, &mut rng).action, Action::Decelerate);
    }
}

#[test]
fn sampling_follows_the_probabilities() {
    let mut agent = PolicyAgent::new(hand_net(), "hand", ActionSelection::Sample);
    let mut rng = SimRng::seed_from_u64(0);
    let p = agent.probabilities(&HAND_OBS);
    let n = 20_000;
    let mut counts = [0usize; 3];
    for _ in 0..n {
        counts[agent.act(&HAND_OBS, &mut rng).action.index()] += 1;
    }
    for (c, p) in counts.iter().zip(p) {
        // 5 standard deviations of a binomial share.
        let sd = (f64::from(p) * (1.0 - f64::from(p)) / n as f64).sqrt();
        assert!((*c as f64 / n as f64 - f64::from(p)).abs() < 5.0 * sd + 1e-3);
    }
}

/// The side-by-side forward pass gives each observation bit for bit what
/// the one-at-a-time pass gives: 1 to 19 observations (full and partial
/// groups of `LANES`, a lone leftover), random weights, observations spread
/// over ±50 so that ReLUs switch both ways.
#[test]
fn batched_actor_matches_one_at_a_time_bit_for_bit() {
    use lkmrl_agent::actor_probabilities_batch;
    use lkmrl_agent::test_support::random_net;
    use rand::Rng;
    let mut rng = SimRng::seed_from_u64(11);
    for seed in 0..4 {
        let net = random_net(seed);
        for n in 1..=19 {
            let observations: Vec<[f32; 12]> = (0..n)
                .map(|_| std::array::from_fn(|_| rng.random_range(-50.0..50.0)))
                .collect();
            let mut batched = vec![[f32::NAN; 3]; n];
            actor_probabilities_batch(
                net.actor_params(),
                net.normalization(),
                &observations,
                &mut batched,
            );
            for (o, b) in observations.iter().zip(&batched) {
                let one = net.probabilities(o);
                assert_eq!(
                    one.map(f32::to_bits),
                    b.map(f32::to_bits),
                    "seed {seed}, {n} observations, {o:?}"
                );
            }
        }
    }
}

/// The forward pass is nalgebra's, bit for bit: the shipped models' results
/// were computed with nalgebra's matrix-vector products (`Wᵀᵀ x + b` over
/// torch's row-major weights), which this reference repeats, for the actor
/// logits and the critic value of random networks, observations over ±50.
#[test]
fn forward_pass_matches_nalgebra_bit_for_bit() {
    use lkmrl_agent::layout::{ParamTensor, HIDDEN1, INPUTS};
    use lkmrl_agent::test_support::random_net;
    use nalgebra::{SMatrixView, SVector, SVectorView};
    use rand::Rng;

    fn dense<const IN: usize, const OUT: usize>(
        params: &[f32],
        weight: &ParamTensor,
        bias: &ParamTensor,
        x: &SVector<f32, IN>,
    ) -> SVector<f32, OUT> {
        let w_t = SMatrixView::<f32, IN, OUT>::from_slice(weight.of(params));
        w_t.tr_mul(x) + SVectorView::<f32, OUT>::from_slice(bias.of(params))
    }
    fn mlp<const OUT: usize>(
        params: &[f32],
        layout: &[ParamTensor; 6],
        x: &SVector<f32, INPUTS>,
    ) -> SVector<f32, OUT> {
        let relu = |v: f32| v.max(0.0);
        let h1: SVector<f32, HIDDEN1> = dense::<INPUTS, HIDDEN1>(
            params,
            &layout[slot::FC1_WEIGHT],
            &layout[slot::FC1_BIAS],
            x,
        )
        .map(relu);
        let h2: SVector<f32, HIDDEN2> = dense::<HIDDEN1, HIDDEN2>(
            params,
            &layout[slot::FC2_WEIGHT],
            &layout[slot::FC2_BIAS],
            &h1,
        )
        .map(relu);
        dense(
            params,
            &layout[slot::OUT_WEIGHT],
            &layout[slot::OUT_BIAS],
            &h2,
        )
    }

    let mut rng = SimRng::seed_from_u64(12);
    for seed in 0..8 {
        let net = random_net(seed);
        let norm = net.normalization();
        for _ in 0..500 {
            let o: [f32; INPUTS] = std::array::from_fn(|_| rng.random_range(-50.0..50.0));
            let x = SVector::<f32, INPUTS>::from_fn(|i, _| (o[i] - norm.mean()[i]) / norm.std()[i]);
            let logits: [f32; 3] = mlp::<3>(net.actor_params(), &ACTOR_LAYOUT, &x).into();
            assert_eq!(
                actor_logits(net.actor_params(), norm, &o).map(f32::to_bits),
                logits.map(f32::to_bits),
                "seed {seed}, {o:?}"
            );
            let value = mlp::<1>(net.critic_params(), &CRITIC_LAYOUT, &x)[0];
            assert_eq!(
                net.value(&o).to_bits(),
                value.to_bits(),
                "seed {seed}, {o:?}"
            );
        }
    }
}
