//! Helpers shared by the integration tests.
#![allow(dead_code, unused_imports)] // each test binary uses a part

use lkmrl_bag_tool::synth::{synthesize, SynthOptions};
use lkmrl_bags::WriterOptions;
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

pub use lkmrl_agent::test_support::write_test_models;
