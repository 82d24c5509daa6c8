//! The experiments end to end on seeded, untrained TEST models (two
//! "training seeds", three episodes per cell): validation, the test plan
//! and both reports. What it checks is the plumbing — every cell of the
//! plan runs once, the reports find every cell their claims compare and
//! every figure they print comes from a cell — not the figures themselves.

use lkmrl_agent::test_support::write_test_models;
use lkmrl_trainer::experiments::{self as ex, Protocol, Setup};
use lkmrl_trainer::report::{self, Context};
use std::path::Path;

fn seed_dir(root: &Path, seed: u64) {
    let dir = root.join(format!("seed{seed}"));
    write_test_models(&dir, seed).unwrap();
    // The control car and the buffer forms of the shipped seed's checks.
    for ext in ["safetensors", "json"] {
        std::fs::copy(
            dir.join(format!("level2_car.{ext}")),
            dir.join(format!("level2_control_car.{ext}")),
        )
        .unwrap();
    }
    for form in ["pooled", "shuffled", "full"] {
        std::fs::copy(
            dir.join("cola_buffer.safetensors"),
            dir.join(format!("cola_buffer.{form}.safetensors")),
        )
        .unwrap();
    }
}

#[test]
fn validation_test_and_reports_run_on_every_cell_of_the_plan() {
    let root = std::env::temp_dir().join(format!("lkmrl-experiments-{}", std::process::id()));
    let _ = std::fs::remove_dir_all(&root);
    let seeds = [1u64, 2];
    for s in seeds {
        seed_dir(&root, s);
    }
    let setup = Setup {
        scenario: lkmrl_sim::ScenarioConfig::default(),
        seeds: ex::seed_models(&root, &seeds),
        protocol: Protocol {
            episodes: 3,
            validation_episodes: 3,
            validation_seed: 5,
            test_seed: 6,
        },
        alphas: vec![0.01, 0.1],
        rule_speeds: vec![11.0, 13.0],
        progress: false,
    };
    let tuning = ex::tune(&setup).unwrap();
    assert_eq!(tuning.rule_grid.len(), 2);
    assert_eq!(
        tuning.alpha_sweep.len(),
        2 * 2 * 2,
        "models × seeds × alphas"
    );
    assert_eq!(tuning.selection.len(), 2 * 2, "models × seeds");
    assert!(seeds.contains(&tuning.shipped_seed));
    let results = ex::test(&setup, &tuning).unwrap();
    let plan = ex::test_plan(&setup, &tuning);
    assert_eq!(results.cells.len(), plan.len());
    for job in &plan {
        let cell = results.get(&job.key).expect("every planned cell ran");
        assert_eq!(cell.stats.episodes, 3, "{:?}", job.key);
        assert_eq!(cell.returns.len(), 3);
    }
    let out = root.join("out");
    std::fs::create_dir_all(&out).unwrap();
    let ctx = Context {
        results: &results,
        tuning: &tuning,
        protocol: &setup.protocol,
        seeds: &seeds,
        command: "test",
        seconds: 0.0,
        dt: setup.scenario.dt,
        buffer_episodes: 3,
    };
    let mode1 = report::mode1(&ctx, &out).unwrap();
    let mode2 = report::mode2(&ctx, &out).unwrap();
    // Each claim found its cells on both seeds.
    for (md, claims) in [(&mode1, 11), (&mode2, 7)] {
        let found = md
            .lines()
            .filter(|l| l.contains("seeds") && l.contains("better in"))
            .count();
        assert_eq!(found, claims, "{md}");
        assert_eq!(
            md.lines()
                .filter(|l| l.contains("better in") && l.ends_with("of 2 seeds"))
                .count(),
            claims,
            "a claim without its cells:\n{md}"
        );
    }
    for png in [
        "mode1_bars.png",
        "mode1_car_speed.png",
        "mode2_bars.png",
        "mode2_car_speed.png",
    ] {
        let bytes = std::fs::read(out.join(png)).unwrap();
        assert_eq!(&bytes[..8], b"\x89PNG\r\n\x1a\n", "{png}");
    }
    std::fs::remove_dir_all(&root).ok();
}
