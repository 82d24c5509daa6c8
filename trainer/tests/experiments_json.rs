//! `lkmrl-train experiments --json FILE`: the typed results that
//! `lkmrl_cluster sweep` aggregates over seeds. On a tiny hierarchy
//! (tests/data/cluster_tiny_train.yaml, one worker per stage): the file
//! holds every cell of the run (mode 1 references, mode 1 and mode 2 per
//! seed, the buffer checks) with its key and figures and the tuning that
//! `tuning.json` holds, and a second run writes the same bytes.

use serde_json::Value;
use std::path::{Path, PathBuf};
use std::process::Command;

fn tiny_config() -> PathBuf {
    Path::new(env!("CARGO_MANIFEST_DIR")).join("../tests/data/cluster_tiny_train.yaml")
}

fn train(args: &[&str]) {
    let out = Command::new(env!("CARGO_BIN_EXE_lkmrl-train"))
        .arg("--quiet")
        .arg("--config")
        .arg(tiny_config())
        .args(args)
        .output()
        .expect("lkmrl-train runs");
    assert!(
        out.status.success(),
        "lkmrl-train {args:?} failed:\n{}",
        String::from_utf8_lossy(&out.stderr)
    );
}

fn experiments(dir: &Path, name: &str) -> (Vec<u8>, Value) {
    let out = dir.join(name);
    let json = out.join("results.json");
    let seeds_dir = dir.display().to_string();
    let (out_s, json_s) = (out.display().to_string(), json.display().to_string());
    train(&[
        "experiments",
        "--seeds",
        "1",
        "--seeds-dir",
        &seeds_dir,
        "--out",
        &out_s,
        "--json",
        &json_s,
        "--episodes",
        "12",
        "--validation-episodes",
        "6",
        "--alphas",
        "0.1",
        "--rule-speeds",
        "12",
    ]);
    let tuning: Value =
        serde_json::from_slice(&std::fs::read(out.join("tuning.json")).unwrap()).unwrap();
    (std::fs::read(&json).unwrap(), tuning)
}

#[test]
fn experiments_json_holds_every_cell_and_the_tuning() {
    let dir = Path::new(env!("CARGO_TARGET_TMPDIR")).join("experiments_json");
    let _ = std::fs::remove_dir_all(&dir);
    let models = dir.join("seed1").display().to_string();
    train(&["--seed", "1", "--models", &models, "all"]);

    let (bytes, tuning) = experiments(&dir, "a");
    let doc: Value = serde_json::from_slice(&bytes).unwrap();
    assert_eq!(doc["seeds"], serde_json::json!([1]));
    assert_eq!(doc["protocol"]["episodes"], 12);
    assert_eq!(doc["protocol"]["validation_episodes"], 6);
    assert_eq!(doc["tuning"], tuning, "the tuning as tuning.json has it");
    let cells = doc["cells"].as_array().unwrap();
    // experiments::test: 4 pedestrians × 4 reference cells (rule and
    // Autoware-style car shielded, level-0 car with and without), per seed
    // 4 × 7 mode-1 cells and 12 mode-2 cells, and 3 buffer checks on the
    // shipped seed.
    assert_eq!(cells.len(), 16 + 28 + 12 + 3);
    for c in cells {
        for field in ["car", "seed", "ped", "shield", "greedy"] {
            assert!(c["key"].get(field).is_some(), "key without {field}: {c}");
        }
        assert_eq!(c["stats"]["episodes"], 12, "a test cell: {c}");
        assert!(c["stats"]["mean_reward"].is_f64());
        let seeded = !c["key"]["seed"].is_null();
        let reference =
            ["Rule", "Autoware", "Level0"].contains(&c["key"]["car"].as_str().unwrap_or(""));
        assert!(seeded || reference, "only reference cars are seedless: {c}");
    }
    let (again, _) = experiments(&dir, "b");
    assert!(bytes == again, "a second run writes other results");
}
