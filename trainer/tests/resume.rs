//! SIGKILL during `lkmrl-train car`, then resume: the result equals the
//! uninterrupted run bit for bit (`workers: 1`).
//!
//! Run A trains the level-1 car uninterrupted (`--fresh`). Run B is the same
//! command in another folder, killed with SIGKILL (`Child::kill`) once a few
//! checkpoints have been written and while it is between two of them, then
//! started again without `--fresh`, so it resumes from its last checkpoint
//! and finishes. The two final models, optimiser states and training curves
//! (but for the wall-clock column) must be identical byte for byte.
//!
//! The configuration exercises everything a resume has to restore: the
//! shield in the loop with proposed-action credit (as `config/train.yaml`),
//! the entropy schedule, the learning-rate plateau rule, a partial curve
//! block, an opponent curriculum and the episodes in progress in each of the
//! 4 environments.

use std::os::unix::process::ExitStatusExt;
use std::path::{Path, PathBuf};
use std::process::{Command, Stdio};
use std::time::{Duration, Instant};

const SEED: &str = "7";
const MODEL: &str = "level1_car";
const CHECKPOINT_EVERY: u64 = 150;

fn config(max_env_steps: u64) -> String {
    format!(
        "\
seed: 1
car:
  workers: 1
  envs_per_worker: 4
  n_steps: 10
  gamma: 0.99
  entropy_coef: 0.01
  entropy_final: 0.0
  entropy_anneal_steps: {max_env_steps}
  reward_scale: 0.1
  max_grad_norm: 5.0
  lr_schedule: [1.0e-3, 3.0e-4, 1.0e-4]
  max_episodes: 100000000
  max_env_steps: {max_env_steps}
  plateau: {{window: 200, min_episodes: 0, patience: 2, min_improvement: 1.0, stop_at_final_plateau: false}}
  log_every: 100
  checkpoint_every: {CHECKPOINT_EVERY}
  shield: {{latency_steps: 1, margin_m: 0.05, tolerance: 0.001}}
  shield_credit: proposed
  curriculum: {{episodes: 1000, weights: [1.0, 0.0, 1.0]}}
"
    )
}

fn train(cfg: &Path, dir: &Path, fresh: bool) -> Command {
    let mut c = Command::new(env!("CARGO_BIN_EXE_lkmrl-train"));
    c.arg("--config")
        .arg(cfg)
        .arg("--models")
        .arg(dir)
        .args(["--seed", SEED, "--quiet"]);
    if fresh {
        c.arg("--fresh");
    }
    c.arg("car");
    c
}

fn run(mut c: Command) -> (String, String, f64) {
    let t0 = Instant::now();
    let out = c.output().expect("lkmrl-train starts");
    let s = t0.elapsed().as_secs_f64();
    let stdout = String::from_utf8_lossy(&out.stdout).into_owned();
    let stderr = String::from_utf8_lossy(&out.stderr).into_owned();
    assert!(out.status.success(), "lkmrl-train failed: {stderr}");
    (stdout, stderr, s)
}

fn checkpoint(dir: &Path) -> PathBuf {
    dir.join("checkpoints").join(format!("{MODEL}.ckpt.json"))
}

/// `episodes` and `env_steps` of a checkpoint file, if it can be read (it
/// is replaced by an atomic rename, so a read sees a whole file).
fn checkpoint_progress(path: &Path) -> Option<(u64, u64)> {
    let text = std::fs::read(path).ok()?;
    let v: serde_json::Value = serde_json::from_slice(&text).ok()?;
    Some((v["episodes"].as_u64()?, v["env_steps"].as_u64()?))
}

fn read(path: &Path) -> Vec<u8> {
    std::fs::read(path).unwrap_or_else(|e| panic!("reading {}: {e}", path.display()))
}

/// The curve CSV without its wall-clock column (`wall_s`, the 4th).
fn curve_without_wall(dir: &Path) -> Vec<String> {
    String::from_utf8(read(&dir.join(format!("{MODEL}.curve.csv"))))
        .unwrap()
        .lines()
        .map(|l| {
            let mut f: Vec<&str> = l.split(',').collect();
            f.remove(3);
            f.join(",")
        })
        .collect()
}

fn training(dir: &Path) -> serde_json::Value {
    let v: serde_json::Value =
        serde_json::from_slice(&read(&dir.join(format!("{MODEL}.json")))).unwrap();
    let t = &v["training"];
    serde_json::json!({
        "episodes": t["episodes"],
        "env_steps": t["env_steps"],
        "updates": t["updates"],
        "final_lr": t["final_lr"],
        "converged": t["converged"],
    })
}

#[test]
fn sigkill_then_resume_equals_the_uninterrupted_run_bit_for_bit() {
    let root = std::env::temp_dir().join(format!("lkmrl-trainer-resume-{}", std::process::id()));
    let _ = std::fs::remove_dir_all(&root);
    std::fs::create_dir_all(&root).unwrap();
    let cfg = root.join("train.yaml");
    let max_env_steps = 300_000;
    std::fs::write(&cfg, config(max_env_steps)).unwrap();
    let (dir_a, dir_b) = (root.join("a"), root.join("b"));

    // A: uninterrupted.
    let (line_a, _, secs_a) = run(train(&cfg, &dir_a, true));
    let info_a = training(&dir_a);
    let episodes_a = info_a["episodes"].as_u64().unwrap();
    assert!(
        !checkpoint(&dir_a).exists(),
        "a finished stage deletes its checkpoint"
    );
    // Kill B once its checkpoint is at least 40% of the way (several
    // checkpoints), between two checkpoints.
    let kill_after = (episodes_a * 2 / 5).div_ceil(CHECKPOINT_EVERY) * CHECKPOINT_EVERY;
    assert!(
        kill_after >= 3 * CHECKPOINT_EVERY && kill_after + 2 * CHECKPOINT_EVERY < episodes_a,
        "budget too small for the test: {episodes_a} episodes"
    );

    // B, first session: SIGKILL mid-run.
    let t0 = Instant::now();
    let log = std::fs::File::create(root.join("b1.stderr")).unwrap();
    let mut child = train(&cfg, &dir_b, true)
        .stdout(Stdio::null())
        .stderr(Stdio::from(log))
        .spawn()
        .expect("lkmrl-train starts");
    let ckpt_b = checkpoint(&dir_b);
    let mut seen = Vec::new();
    loop {
        if let Some(status) = child.try_wait().unwrap() {
            panic!("run B ended by itself ({status}) before the kill; checkpoints seen {seen:?}");
        }
        if let Some(p) = checkpoint_progress(&ckpt_b) {
            if seen.last() != Some(&p) {
                seen.push(p);
            }
            if p.0 >= kill_after {
                break;
            }
        }
        assert!(
            t0.elapsed() < Duration::from_secs(600),
            "no checkpoint at {kill_after} episodes"
        );
        std::thread::sleep(Duration::from_millis(2));
    }
    // Into the work after this checkpoint (150 episodes take ≈ 0.3 s in an
    // optimised build on an idle core, ≈ 1 s here under load): whatever is
    // done after the last checkpoint is lost and must be redone alike.
    std::thread::sleep(Duration::from_millis(250));
    child.kill().expect("SIGKILL"); // std sends SIGKILL on Unix
    let status = child.wait().unwrap();
    let secs_b1 = t0.elapsed().as_secs_f64();
    assert_eq!(status.signal(), Some(9), "killed by SIGKILL: {status}");
    assert!(
        !dir_b.join(format!("{MODEL}.safetensors")).exists(),
        "run B had already finished when killed"
    );
    let (ck_episodes, ck_steps) = checkpoint_progress(&ckpt_b).expect("a checkpoint survives");
    assert!(ck_episodes >= kill_after && ck_episodes < episodes_a);

    // B, second session: resume to completion.
    let (line_b, log_b, secs_b2) = run(train(&cfg, &dir_b, false));
    let resumed = format!("resuming from checkpoint at episode {ck_episodes} ({ck_steps} steps)");
    assert!(log_b.contains(&resumed), "not resumed: {log_b}");
    assert!(!ckpt_b.exists(), "a finished stage deletes its checkpoint");

    // Bit for bit: the model, the optimiser state, the curve, the counts.
    let model_a = read(&dir_a.join(format!("{MODEL}.safetensors")));
    let model_b = read(&dir_b.join(format!("{MODEL}.safetensors")));
    let same_model = model_a == model_b;
    let optim_same = read(&dir_a.join(format!("{MODEL}.optim.json")))
        == read(&dir_b.join(format!("{MODEL}.optim.json")));
    let (curve_a, curve_b) = (curve_without_wall(&dir_a), curve_without_wall(&dir_b));
    let info_b = training(&dir_b);
    // (episodes, lr) of each curve row: the plateau rule moves the lr.
    let lrs: Vec<(&str, &str)> = curve_a[1..]
        .iter()
        .map(|l| {
            let f: Vec<&str> = l.split(',').collect();
            (f[0], f[3])
        })
        .collect();
    lkmrl_agent::test_support::report_totals(
        "trainer_resume",
        &format!(
        "resume: run A (uninterrupted) {} episodes, {} steps, {} updates, final lr {} in {secs_a:.1} s\n\
         resume: run B killed (SIGKILL) after {secs_b1:.1} s, checkpoints seen (episodes, steps) {seen:?}; \
         resumed at episode {ck_episodes} ({ck_steps} steps) and finished in {secs_b2:.1} s\n\
         resume: model {} bytes identical: {same_model}; optimiser state identical: {optim_same}; \
         curve rows {} / {} identical (but wall_s): {}\n\
         resume: (episodes, lr) per curve row: {lrs:?}\n\
         resume: A: {}\nresume: B: {}",
        info_a["episodes"],
        info_a["env_steps"],
        info_a["updates"],
        info_a["final_lr"],
        model_a.len(),
        curve_a.len() - 1,
        curve_b.len() - 1,
        curve_a == curve_b,
        line_a.trim(),
        line_b.trim(),
        ),
    );
    assert_eq!(info_a, info_b, "episode, step and update counts");
    for (i, (a, b)) in curve_a.iter().zip(&curve_b).enumerate() {
        assert_eq!(a, b, "curve row {i} differs");
    }
    assert_eq!(curve_a.len(), curve_b.len(), "curve lengths");
    assert!(optim_same, "optimiser states differ");
    assert!(same_model, "final models differ");
    std::fs::remove_dir_all(&root).ok();
}
