//! Helpers shared by the integration tests.
#![allow(dead_code, unused_imports)] // each test binary uses a part

use lkmrl_bag_tool::synth::{synthesize, SynthOptions};
use lkmrl_bags::WriterOptions;
use std::path::{Path, PathBuf};

/// A fresh, empty folder under target/tmp (this test binary's folders of
/// earlier runs are removed at its first call).
pub fn tmp(name: &str) -> PathBuf {
    let base = Path::new(env!("CARGO_TARGET_TMPDIR"))
        .join("lkmrl-bag-tool-tests")
        .join(env!("CARGO_CRATE_NAME"));
    lkmrl_bags::test_support::fresh_dir(&base, name)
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

pub use lkmrl_bags::test_support::err_text;

pub use lkmrl_agent::test_support::write_test_models;
