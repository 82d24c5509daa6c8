//! Parameter files, `-p` overrides and the `--ros-args` translation (no DDS).

use lkmrl_nodes::bridge_core::BridgeParams;
use lkmrl_nodes::cli::translate_ros_args;
use lkmrl_nodes::config::{InferenceParams, PedModel, PolicyParams, SimMode, SimulatorParams};
use lkmrl_nodes::params::{self, node_pattern_matches, ParamError, ParamSources};
use lkmrl_nodes::ros::{fully_qualified, normalize_namespace};
use std::path::PathBuf;

fn write(dir: &tempdir::TempDir, name: &str, text: &str) -> PathBuf {
    let p = dir.path().join(name);
    std::fs::write(&p, text).unwrap();
    p
}

mod tempdir {
    /// A throwaway directory under the target dir (no extra dependency).
    pub struct TempDir(std::path::PathBuf);
    impl TempDir {
        pub fn new(tag: &str) -> Self {
            let p = std::env::temp_dir().join(format!(
                "lkmrl-nodes-test-{tag}-{}-{:?}",
                std::process::id(),
                std::thread::current().id()
            ));
            let _ = std::fs::remove_dir_all(&p);
            std::fs::create_dir_all(&p).unwrap();
            TempDir(p)
        }
        pub fn path(&self) -> &std::path::Path {
            &self.0
        }
    }
    impl Drop for TempDir {
        fn drop(&mut self) {
            let _ = std::fs::remove_dir_all(&self.0);
        }
    }
}

fn sources(files: Vec<PathBuf>, overrides: &[&str]) -> ParamSources {
    ParamSources {
        files,
        overrides: overrides.iter().map(|s| s.to_string()).collect(),
    }
}

#[test]
fn shipped_config_parses_for_every_node_and_equals_the_defaults() {
    let file = PathBuf::from(env!("CARGO_MANIFEST_DIR")).join("../config/nodes.yaml");
    let s = sources(vec![file], &[]);
    let sim = params::load::<SimulatorParams>("/lkmrl/simulator", &s).unwrap();
    let inf = params::load::<InferenceParams>("/lkmrl/inference", &s).unwrap();
    let pol = params::load::<PolicyParams>("/lkmrl/policy", &s).unwrap();
    // The file documents every tunable with its default value.
    assert_eq!(sim.params, SimulatorParams::default());
    assert_eq!(inf.params, InferenceParams::default());
    assert_eq!(pol.params, PolicyParams::default());
    for loaded in [&sim.set_names, &inf.set_names, &pol.set_names] {
        assert!(!loaded.is_empty());
    }
    // ... and every parameter of every node appears in it.
    let defaults = [
        (sim.flat.len(), sim.set_names.len()),
        (inf.flat.len(), inf.set_names.len()),
        (pol.flat.len(), pol.set_names.len()),
    ];
    for (all, set) in defaults {
        assert_eq!(all, set, "config/nodes.yaml must list every parameter");
    }
}

/// The bridge reads its own file, and the shared (`/**`) section of
/// config/nodes.yaml when it runs beside the suite (the test harness and
/// the launch files pass both): every shared parameter must be one of its.
#[test]
fn shipped_configs_parse_for_the_vehicle_bridge() {
    let config = PathBuf::from(env!("CARGO_MANIFEST_DIR")).join("../config");
    let own = params::load::<BridgeParams>(
        "/lkmrl/vehicle_bridge",
        &sources(vec![config.join("vehicle_bridge.yaml")], &[]),
    )
    .unwrap();
    assert_eq!(own.params, BridgeParams::default());
    assert_eq!(
        own.flat.len(),
        own.set_names.len(),
        "config/vehicle_bridge.yaml must list every parameter"
    );
    let beside_the_suite = params::load::<BridgeParams>(
        "/lkmrl/vehicle_bridge",
        &sources(
            vec![
                config.join("nodes.yaml"),
                config.join("vehicle_bridge.yaml"),
            ],
            &[],
        ),
    )
    .unwrap();
    assert_eq!(beside_the_suite.params, BridgeParams::default());
}

#[test]
fn file_entries_wildcards_order_and_overrides() {
    let dir = tempdir::TempDir::new("order");
    let a = write(
        &dir,
        "a.yaml",
        "/**:\n  ros__parameters:\n    qos_depth: 3\npolicy:\n  ros__parameters:\n    seed: 5\n    cola:\n      alpha: 0.5\n      enabled: false\n/other/policy:\n  ros__parameters:\n    seed: 99\n",
    );
    let b = write(
        &dir,
        "b.yaml",
        "/lkmrl/*:\n  ros__parameters:\n    seed: 6\n",
    );
    let loaded = params::load::<PolicyParams>(
        "/lkmrl/policy",
        &sources(
            vec![a, b],
            &["cola.alpha:=2", "hypotheses:=[level0_type1, level1]"],
        ),
    )
    .unwrap();
    let p = loaded.params;
    assert_eq!(p.qos_depth, 3);
    assert_eq!(p.seed, 6, "later file wins; /other/policy does not apply");
    assert_eq!(
        p.cola.alpha, 2.0,
        "-p wins, an integer is fine for a double"
    );
    assert!(!p.cola.enabled);
    assert_eq!(p.hypotheses, vec![PedModel::Level0Type1, PedModel::Level1]);
    assert_eq!(loaded.matched_entries.len(), 3);
}

#[test]
fn unknown_parameter_is_an_error_naming_it() {
    let dir = tempdir::TempDir::new("unknown");
    let f = write(
        &dir,
        "x.yaml",
        "policy:\n  ros__parameters:\n    cola:\n      alhpa: 0.1\n",
    );
    let err =
        params::load::<PolicyParams>("/lkmrl/policy", &sources(vec![f.clone()], &[])).unwrap_err();
    let msg = err.to_string();
    assert!(matches!(err, ParamError::Unknown { .. }), "{msg}");
    assert!(
        msg.contains("`cola.alhpa`") && msg.contains("cola.alpha"),
        "{msg}"
    );
    assert!(msg.contains(&f.display().to_string()), "{msg}");

    let err =
        params::load::<SimulatorParams>("/lkmrl/simulator", &sources(vec![], &["episdoes:=3"]))
            .unwrap_err()
            .to_string();
    assert!(
        err.contains("`episdoes`") && err.contains("episodes"),
        "{err}"
    );
}

#[test]
fn type_errors_and_invalid_values_are_refused() {
    let e =
        params::load::<SimulatorParams>("/lkmrl/simulator", &sources(vec![], &["episodes:=many"]))
            .unwrap_err()
            .to_string();
    assert!(e.contains("`episodes`") && e.contains("integer"), "{e}");
    let e =
        params::load::<SimulatorParams>("/lkmrl/simulator", &sources(vec![], &["episodes:=1.5"]))
            .unwrap_err()
            .to_string();
    assert!(e.contains("`episodes`"), "{e}");
    let e = params::load::<SimulatorParams>("/lkmrl/simulator", &sources(vec![], &["mode:=fast"]))
        .unwrap_err()
        .to_string();
    assert!(e.contains("fast"), "{e}");
    let e = params::load::<SimulatorParams>(
        "/lkmrl/simulator",
        &sources(vec![], &["pedestrian_model:=level3"]),
    )
    .unwrap_err()
    .to_string();
    assert!(e.contains("level3"), "{e}");
    let e = params::load::<PolicyParams>("/lkmrl/policy", &sources(vec![], &["cola.draws:=0"]))
        .unwrap_err()
        .to_string();
    assert!(e.contains("cola.draws"), "{e}");
    let e = params::load::<PolicyParams>("/lkmrl/policy", &sources(vec![], &["seed=3"]))
        .unwrap_err()
        .to_string();
    assert!(e.contains(":="), "{e}");
}

#[test]
fn accepted_spellings() {
    let p = params::load::<SimulatorParams>(
        "/lkmrl/simulator",
        &sources(
            vec![],
            &[
                "mode:=real_time",
                "summary_json:=123",
                "level1_pedestrian_model:=",
            ],
        ),
    )
    .unwrap()
    .params;
    assert_eq!(p.mode, SimMode::Realtime);
    assert_eq!(p.summary_json, "123", "a scalar is fine for a string");
    assert_eq!(p.level1_pedestrian_model, "");
}

#[test]
fn malformed_files_say_what_is_wrong() {
    let dir = tempdir::TempDir::new("bad");
    for (text, expect) in [
        ("- a\n- b\n", "top level"),
        ("policy:\n  seed: 3\n", "ros__parameters"),
        ("policy:\n  ros__parameters: 3\n", "mapping"),
        ("policy: [\n", "cannot parse"),
    ] {
        let f = write(&dir, "bad.yaml", text);
        let e = params::load::<PolicyParams>("/lkmrl/policy", &sources(vec![f], &[]))
            .unwrap_err()
            .to_string();
        assert!(e.contains(expect), "{text:?}: {e}");
    }
    let e = params::load::<PolicyParams>(
        "/lkmrl/policy",
        &sources(vec![dir.path().join("missing.yaml")], &[]),
    )
    .unwrap_err()
    .to_string();
    assert!(e.contains("missing.yaml"), "{e}");
}

#[test]
fn node_patterns() {
    assert!(node_pattern_matches("/**", "/lkmrl/policy"));
    assert!(node_pattern_matches("policy", "/lkmrl/policy"));
    assert!(node_pattern_matches("/lkmrl/policy", "/lkmrl/policy"));
    assert!(node_pattern_matches("lkmrl/policy", "/lkmrl/policy"));
    assert!(node_pattern_matches("/lkmrl/*", "/lkmrl/policy"));
    assert!(node_pattern_matches("/**/policy", "/a/b/policy"));
    assert!(node_pattern_matches("/**/policy", "/policy"));
    assert!(!node_pattern_matches("/other/policy", "/lkmrl/policy"));
    assert!(!node_pattern_matches("/*", "/lkmrl/policy"));
    assert!(!node_pattern_matches("simulator", "/lkmrl/policy"));
}

#[test]
fn print_params_output_loads_back_unchanged() {
    let dir = tempdir::TempDir::new("roundtrip");
    let loaded = params::load::<PolicyParams>(
        "/lkmrl/policy",
        &sources(vec![], &["cola.alpha:=0.25", "seed:=9"]),
    )
    .unwrap();
    let f = write(
        &dir,
        "printed.yaml",
        &params::to_params_file("/lkmrl/policy", &loaded.flat),
    );
    let again = params::load::<PolicyParams>("/lkmrl/policy", &sources(vec![f], &[])).unwrap();
    assert_eq!(again.params, loaded.params);
}

#[test]
fn ros_args_translation() {
    let args = |v: &[&str]| v.iter().map(|s| s.to_string()).collect::<Vec<_>>();
    let out = translate_ros_args(args(&[
        "prog",
        "--loopback-only",
        "--ros-args",
        "-r",
        "__node:=pol",
        "-r",
        "__ns:=/x",
        "--params-file",
        "f.yaml",
        "-p",
        "seed:=1",
        "--log-level",
        "DEBUG",
        "--enclave",
        "/lkmrl/policy",
        "-e",
        "/lkmrl/other",
        "--",
    ]))
    .unwrap();
    assert_eq!(
        out,
        args(&[
            "prog",
            "--loopback-only",
            "--node-name",
            "pol",
            "--namespace",
            "/x",
            "--params-file",
            "f.yaml",
            "-p",
            "seed:=1",
            "--log-level",
            "debug",
            "--enclave",
            "/lkmrl/policy",
            "--enclave",
            "/lkmrl/other",
        ])
    );
    // Topic remappings, node-specific ones too, become --remap (checked by
    // lkmrl_nodes::remap at start-up).
    assert_eq!(
        translate_ros_args(args(&[
            "prog",
            "--ros-args",
            "-r",
            "observation:=/vehicle/obs",
            "--remap",
            "policy:control_command:=cmd",
            "-r",
            "policy:__ns:=/v",
        ]))
        .unwrap(),
        args(&[
            "prog",
            "--remap",
            "observation:=/vehicle/obs",
            "--remap",
            "policy:control_command:=cmd",
            "--namespace",
            "/v"
        ])
    );
    assert!(
        translate_ros_args(args(&["prog", "--ros-args", "-r", "observation"]))
            .unwrap_err()
            .contains("expected FROM:=TO")
    );
    assert_eq!(normalize_namespace("lkmrl/"), "/lkmrl");
    assert_eq!(fully_qualified("/", "policy"), "/policy");
    assert_eq!(fully_qualified("/lkmrl", "policy"), "/lkmrl/policy");
}
