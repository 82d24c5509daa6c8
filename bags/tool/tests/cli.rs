//! The `lkmrl-bag` binary on the inputs that used to crash it: a sqlite3
//! bag whose topic id is huge (an allocation of that size, exit 134), a
//! time argument of `inf` (a panic, exit 101), and arguments that are not
//! UTF-8. Each now gives a result or a clear error with exit code 1 (bad
//! file) or 2 (bad argument), never a panic or an abort.

mod common;

use common::*;
use lkmrl_bags::{BagReader, WriterOptions};
use std::ffi::OsStr;
use std::os::unix::ffi::OsStrExt;
use std::path::Path;
use std::process::{Command, Output};

fn lkmrl_bag<S: AsRef<OsStr>>(args: &[S]) -> Output {
    Command::new(env!("CARGO_BIN_EXE_lkmrl-bag"))
        .args(args)
        .env("RUST_BACKTRACE", "0")
        .output()
        .expect("lkmrl-bag runs")
}

/// Exit code and stderr; a crash (signal, panic) fails the test.
fn run<S: AsRef<OsStr>>(args: &[S]) -> (i32, String, String) {
    let out = lkmrl_bag(args);
    let stderr = String::from_utf8_lossy(&out.stderr).into_owned();
    let Some(code) = out.status.code() else {
        panic!(
            "lkmrl-bag was killed by a signal ({:?}):\n{stderr}",
            out.status
        );
    };
    assert!(
        code != 101 && !stderr.contains("panicked"),
        "lkmrl-bag panicked:\n{stderr}"
    );
    (
        code,
        String::from_utf8_lossy(&out.stdout).into_owned(),
        stderr,
    )
}

fn sqlite_bag_with_topic_id(dir: &Path, id: i64) -> std::path::PathBuf {
    let mcap = synth_bag(dir, "src", 2, &WriterOptions::default());
    let db_dir = dir.join("db3");
    let db = lkmrl_bags::test_support::write_sqlite3_bag(&BagReader::open(&mcap).unwrap(), &db_dir)
        .unwrap();
    let conn = rusqlite::Connection::open(&db).unwrap();
    conn.execute_batch(&format!(
        "UPDATE topics SET id = {id} WHERE id = 1; UPDATE messages SET topic_id = {id} WHERE topic_id = 1;"
    ))
    .unwrap();
    db
}

#[test]
fn info_reads_a_db3_bag_with_a_huge_topic_id() {
    let dir = tmp("cli_huge_id");
    for id in [1i64 << 40, i64::MAX] {
        let case = dir.join(id.to_string());
        std::fs::create_dir_all(&case).unwrap();
        let db = sqlite_bag_with_topic_id(&case, id);
        let (code, stdout, stderr) = run(&[OsStr::new("info"), db.as_os_str()]);
        assert_eq!(code, 0, "{stderr}");
        let expected = BagReader::open(&db).unwrap().message_count();
        assert!(
            stdout.contains(&format!("Messages:          {expected}"))
                || stdout.contains(&expected.to_string()),
            "{stdout}"
        );
    }
}

#[test]
fn bad_time_and_rate_arguments_exit_2_with_the_reason() {
    let dir = tmp("cli_args");
    let bag = synth_bag(&dir, "b", 1, &WriterOptions::default());
    let bag = bag.to_str().unwrap();
    for args in [
        vec!["record", "--duration", "inf"],
        vec!["record", "--duration", "NaN"],
        vec!["record", "--duration", "-1"],
        vec!["record", "--flush-interval", "1e300"],
        vec!["play", bag, "--rate", "nan"],
        vec!["play", bag, "--rate", "-2"],
        vec!["play", bag, "--start-offset", "inf"],
        vec!["play", bag, "--wait-for-subscribers=-inf"],
    ] {
        let (code, _, stderr) = run(&args);
        assert_eq!(code, 2, "{args:?}: {stderr}");
        assert!(stderr.contains("invalid value"), "{args:?}: {stderr}");
    }
}

#[test]
fn non_utf8_arguments_exit_2() {
    let bad = OsStr::from_bytes(b"/lkmrl/\xff\xfe");
    let (code, _, stderr) = run(&[OsStr::new("record"), OsStr::new("--topics"), bad]);
    assert_eq!(code, 2, "{stderr}");
    assert!(stderr.contains("UTF-8"), "{stderr}");
}

#[test]
fn play_dry_run_and_info_on_bad_files_give_clear_errors() {
    let dir = tmp("cli_dry_run");
    let bag = synth_bag(&dir, "b", 2, &WriterOptions::default());
    let n = BagReader::open(&bag).unwrap().message_count();
    let (code, stdout, stderr) =
        run(&[OsStr::new("play"), bag.as_os_str(), OsStr::new("--dry-run")]);
    assert_eq!(code, 0, "{stderr}");
    assert!(
        stdout.contains(&format!("would publish {n} messages")),
        "{stdout}"
    );

    // The same bag cut in half: exit 1 and a message naming the file.
    let mcap = std::fs::read_dir(&bag)
        .unwrap()
        .map(|e| e.unwrap().path())
        .find(|p| p.extension().is_some_and(|e| e == "mcap"))
        .unwrap();
    let bytes = std::fs::read(&mcap).unwrap();
    std::fs::write(&mcap, &bytes[..bytes.len() / 2]).unwrap();
    for cmd in ["info", "play"] {
        let mut args = vec![OsStr::new(cmd), mcap.as_os_str()];
        if cmd == "play" {
            args.push(OsStr::new("--dry-run"));
        }
        let (code, _, stderr) = run(&args);
        assert_eq!(code, 1, "{cmd}: {stderr}");
        assert!(
            stderr.contains("truncated")
                && stderr.contains(mcap.file_name().unwrap().to_str().unwrap()),
            "{cmd}: {stderr}"
        );
    }
}

#[test]
fn eval_json_prints_the_report_as_one_line() {
    let dir = tmp("cli_eval_json");
    let bag = synth_bag(&dir, "drive", 3, &WriterOptions::default());
    let models = dir.join("models");
    write_test_models(&models, 3).unwrap();
    let out = dir.join("report");
    let (code, stdout, stderr) = run(&[
        "eval".as_ref(),
        bag.as_os_str(),
        "--json".as_ref(),
        "--policy".as_ref(),
        models.join("level1_car").as_os_str(),
        "--pedestrian-model".as_ref(),
        models.join("level1_pedestrian").as_os_str(),
        "--cola-buffer".as_ref(),
        models.join("cola_buffer.safetensors").as_os_str(),
        "--max-plots".as_ref(),
        "0".as_ref(),
        "-o".as_ref(),
        out.as_os_str(),
    ]);
    assert_eq!(code, 0, "{stderr}");
    let lines: Vec<&str> = stdout.lines().collect();
    assert_eq!(lines.len(), 1, "one JSON line: {stdout}");
    let line: serde_json::Value = serde_json::from_str(lines[0]).unwrap();
    // The same report as summary.json.
    let summary: serde_json::Value =
        serde_json::from_slice(&std::fs::read(out.join("summary.json")).unwrap()).unwrap();
    assert_eq!(line, summary);
    // Every message of the bag's four topics was read.
    assert_eq!(
        line["messages"],
        BagReader::open(&bag).unwrap().message_count()
    );
    let episodes = line["episodes"].as_array().unwrap();
    assert_eq!(episodes.len(), 3);
    for e in episodes {
        // A synthetic level-0 pedestrian keeps within the shield's bounds.
        assert_eq!(e["assumption_violations"], 0, "{e}");
        assert!(e["safety_overrides"].as_u64().unwrap() >= e["shield_overrides"].as_u64().unwrap());
    }
}
