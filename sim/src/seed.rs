/// The random generator used everywhere in the simulator (xoshiro256++,
/// stable across platforms and crate versions pinned in `Cargo.toml`).
pub type SimRng = rand_xoshiro::Xoshiro256PlusPlus;

/// Derives an independent seed from a base seed and a stream index
/// (SplitMix64 finaliser), e.g. episode `k` of a run seeded `base`.
pub fn derive_seed(base: u64, stream: u64) -> u64 {
    let mut z = base ^ stream.wrapping_add(1).wrapping_mul(0x9E37_79B9_7F4A_7C15);
    z = (z ^ (z >> 30)).wrapping_mul(0xBF58_476D_1CE4_E5B9);
    z = (z ^ (z >> 27)).wrapping_mul(0x94D0_49BB_1331_11EB);
    z ^ (z >> 31)
}
