//! Bag fuzz corpus: over 10 000 bags mutated from real ones (our writer's
//! MCAP output of synthesized episodes — zstd, uncompressed and lz4
//! chunks — and the same content in rosbag2's sqlite3 storage, schema 4)
//! go through the library entry points of `lkmrl-bag info`, `play`
//! (`--dry-run`: the whole reading, scheduling and dispatch path without
//! DDS), `eval` (the nodes' decision cores on seeded test models) and
//! `recover`. Each must give a clear error or a correct result:
//!
//! - never a panic: every entry point runs under `catch_unwind`, a panic is
//!   a failure printed with its case;
//! - never an allocation over 1 GiB: the test binary's global allocator
//!   (`guard.rs`) tracks the largest single request and refuses (null)
//!   anything larger, printing the case first, so a fallible allocation
//!   becomes an error counted here and an infallible one aborts the test
//!   naming its case; SQLite's own allocator is checked through its
//!   `SQLITE_STATUS_MALLOC_SIZE` high-water mark;
//! - never a hang: a watchdog thread aborts the process, naming the case,
//!   when one case takes over 10 s;
//! - errors are clear: non-empty Display text naming the bag's file, no
//!   "panicked"; some mutations must give specific errors (a chunk CRC
//!   mismatch mentions the CRC, a cut MCAP file says it is truncated, a
//!   missing listed file "does not exist", ...) or a correct result (a
//!   sqlite3 topic renumbered to 2^40 reads in full);
//! - `recover` output, when it succeeds, is a bag that opens with the
//!   number of messages it reported.
//!
//! The totals are printed (`cargo test -p lkmrl-bag-tool --test bag_fuzz
//! -- --nocapture`). Reproduce one case with `LKMRL_BAG_FUZZ_CASE=<n>`
//! (its number is in every failure line).

#[path = "../common/mod.rs"]
mod common;
mod guard;
mod mutate;

use guard::{Tag, TrackingAllocator, Watchdog, ALLOC_LIMIT};
use lkmrl_bag_tool::eval::EvalCliOptions;
use lkmrl_bag_tool::play::PlayOptions;
use lkmrl_bag_tool::synth::{synthesize, SynthOptions};
use lkmrl_bags::{BagReader, ChunkCompression, WriterOptions};
use lkmrl_sim::SimRng;
use mutate::{Expect, Format, Seed, KINDS};
use rand::seq::SliceRandom;
use rand::SeedableRng;
use std::collections::BTreeMap;
use std::fmt::Write as _;
use std::panic::AssertUnwindSafe;
use std::path::Path;
use std::sync::atomic::{AtomicUsize, Ordering};
use std::sync::Mutex;
use std::time::{Duration, Instant};

#[global_allocator]
static GLOBAL: TrackingAllocator = TrackingAllocator;

const WORKERS: usize = 2;
const ENTRIES: [&str; 4] = ["info", "play --dry-run", "eval", "recover"];

/// What an entry point answered.
#[derive(Debug)]
enum Outcome {
    /// Success, with the number of messages it saw (eval: episodes).
    Ok(u64),
    Err(String),
    Panic(String),
}

fn guarded(f: impl FnOnce() -> Result<u64, String>) -> Outcome {
    match std::panic::catch_unwind(AssertUnwindSafe(f)) {
        Ok(Ok(n)) => Outcome::Ok(n),
        Ok(Err(e)) => Outcome::Err(e),
        Err(payload) => Outcome::Panic(
            payload
                .downcast_ref::<String>()
                .cloned()
                .or_else(|| payload.downcast_ref::<&str>().map(|s| s.to_string()))
                .unwrap_or_else(|| "non-string panic payload".into()),
        ),
    }
}

/// `lkmrl-bag info -v`: open, summarise.
fn info(target: &Path) -> Result<u64, String> {
    let bag = BagReader::open(target).map_err(|e| e.to_string())?;
    let text = lkmrl_bags::info::info_text(&bag, true);
    assert!(text.contains("Messages:"));
    Ok(bag.message_count())
}

/// `lkmrl-bag play --dry-run` at the original timing.
fn play(target: &Path) -> Result<u64, String> {
    let report = lkmrl_bag_tool::play::play(&PlayOptions {
        bag: target.to_path_buf(),
        rate: 1.0,
        looped: false,
        topics: None,
        start_offset: Duration::ZERO,
        wait_for_subscribers: Duration::ZERO,
        domain_id: None,
        loopback_only: true,
        enclave: None,
        dry_run: true,
    })
    .map_err(|e| format!("{e:#}"))?;
    Ok(report.published)
}

/// `lkmrl-bag eval` with the seeded test models, report into `out`.
fn eval(target: &Path, models: &Path, out: &Path) -> Result<u64, String> {
    let opts = EvalCliOptions {
        policy: Some(models.join("level1_car").display().to_string()),
        pedestrian_model: models.join("level1_pedestrian"),
        cola_buffer: Some(models.join("cola_buffer.safetensors")),
        cola_draws: Some(10),
        seed: Some(7),
        output: Some(out.to_path_buf()),
        max_plots: 1,
        ..Default::default()
    };
    let report = lkmrl_bag_tool::eval::run_cli(target, &opts).map_err(|e| format!("{e:#}"))?;
    Ok(report.episodes.len() as u64)
}

/// `lkmrl-bag recover` (in place, or into `out`); a salvaged bag must open
/// with the messages reported.
fn recover(target: &Path, out: Option<&Path>) -> Result<u64, String> {
    let opts = WriterOptions {
        sync_on_finish: false,
        ..Default::default()
    };
    let report = lkmrl_bags::recover::recover(target, out, true, &opts, |_| {})
        .map_err(|e| e.to_string())?;
    let back = BagReader::open(&report.output).unwrap_or_else(|e| {
        panic!(
            "recover reported success but its output does not open: {e} ({:?})",
            report.stopped
        )
    });
    let n = back
        .read_all(None)
        .unwrap_or_else(|e| panic!("recover's output does not read: {e}"))
        .len() as u64;
    assert_eq!(
        (back.message_count(), n),
        (report.messages, report.messages),
        "recover's output holds other messages than it reported"
    );
    Ok(report.messages)
}

/// Why an error text is not a clear error (`None`: it is).
fn unclear(text: &str, file: &str) -> Option<&'static str> {
    if text.trim().is_empty() {
        Some("empty error text")
    } else if text.contains("panicked") {
        Some("error text mentions a panic")
    } else if !text.contains(file) || !text.contains(": ") {
        Some("error text does not name the bag's file")
    } else {
        None
    }
}

/// The running totals.
#[derive(Default)]
struct Totals {
    cases: u64,
    /// Per entry point: [ok, error, panic].
    entries: [[u64; 3]; 4],
    /// Per entry point: time spent.
    entry_time: [Duration; 4],
    /// Per kind: cases and, per entry point, [ok, error].
    kinds: BTreeMap<&'static str, (u64, [[u64; 2]; 4])>,
    per_seed: BTreeMap<&'static str, u64>,
    spot_checks: u64,
    failures: Vec<String>,
    slowest: (Duration, String),
}

struct Plan {
    seed: usize,
    kind: &'static str,
}

fn seed_bags(root: &Path) -> Vec<Seed> {
    // Short episodes: small bags, quick cases.
    let scenario = lkmrl_sim::ScenarioConfig {
        horizon: 40,
        ..Default::default()
    };
    let synth = |name: &str, w: WriterOptions| {
        let dir = root.join(name);
        let r = synthesize(
            &dir,
            &SynthOptions {
                episodes: 2,
                scenario: scenario.clone(),
                ..Default::default()
            },
            &w,
            |_| {},
        )
        .unwrap();
        (dir, r.messages)
    };
    let (zstd, n) = synth("mcap_zstd", WriterOptions::default());
    let (none, _) = synth(
        "mcap_none",
        WriterOptions {
            compression: ChunkCompression::None,
            chunk_size: 4096,
            ..Default::default()
        },
    );
    let (lz4, _) = synth(
        "mcap_lz4",
        WriterOptions {
            compression: ChunkCompression::Lz4,
            chunk_size: 8192,
            ..Default::default()
        },
    );
    let db = root.join("sqlite3");
    lkmrl_bags::test_support::write_sqlite3_bag(&BagReader::open(&none).unwrap(), &db).unwrap();
    vec![
        Seed::load("mcap-zstd", Format::Mcap, &zstd, n),
        Seed::load("mcap-none", Format::Mcap, &none, n),
        Seed::load("mcap-lz4", Format::Mcap, &lz4, n),
        Seed::load("sqlite3", Format::Sqlite3, &db, n),
    ]
}

#[test]
fn fuzzed_bags_give_clear_errors_or_correct_results() {
    let started = Instant::now();
    let root = common::tmp("fuzz");
    let models = root.join("models");
    common::write_test_models(&models, 3).unwrap();
    let seeds = seed_bags(&root);

    // The unmutated seeds pass everywhere (recover refuses sqlite3).
    for s in &seeds {
        let dir = root.join(format!("check_{}", s.name));
        mutate::make_case(s, "none", &mut SimRng::seed_from_u64(0), &dir);
        for target in [dir.clone(), dir.join(&s.file_name)] {
            assert_eq!(info(&target), Ok(s.messages), "{}", s.name);
            assert_eq!(play(&target), Ok(s.messages), "{}", s.name);
            assert_eq!(
                eval(&target, &models, &dir.join("eval")),
                Ok(2),
                "{}",
                s.name
            );
        }
        let salvaged = recover(&dir, Some(&dir.join("recovered")));
        match s.format {
            Format::Mcap => assert_eq!(salvaged, Ok(s.messages)),
            Format::Sqlite3 => assert!(salvaged.is_err_and(|e| e.contains("MCAP recordings only"))),
        }
    }

    let mut plan: Vec<Plan> = Vec::new();
    for (i, s) in seeds.iter().enumerate() {
        for &(kind, n) in mutate::plan(s.format) {
            plan.extend((0..n).map(|_| Plan { seed: i, kind }));
        }
    }
    // Interleaved, so both workers get a bit of everything.
    plan.shuffle(&mut SimRng::seed_from_u64(12));
    let only: Option<usize> = std::env::var("LKMRL_BAG_FUZZ_CASE")
        .ok()
        .map(|v| v.parse().expect("LKMRL_BAG_FUZZ_CASE=<case number>"));

    let totals = Mutex::new(Totals::default());
    let next = AtomicUsize::new(only.unwrap_or(0));
    let last = only.map_or(plan.len(), |i| i + 1);
    let watchdog = Watchdog::start(WORKERS);
    let sqlite_before = guard::sqlite_largest_malloc();
    std::thread::scope(|scope| {
        for worker in 0..WORKERS {
            let (plan, seeds, totals, next, watchdog, root, models) =
                (&plan, &seeds, &totals, &next, &watchdog, &root, &models);
            scope.spawn(move || loop {
                let i = next.fetch_add(1, Ordering::SeqCst);
                if i >= last {
                    break;
                }
                let p = &plan[i];
                let seed = &seeds[p.seed];
                let rng_seed = 0xBA6_F022 ^ (i as u64).wrapping_mul(0x9E37_79B9_7F4A_7C15);
                let mut rng = SimRng::seed_from_u64(rng_seed);
                let dir = root.join(format!("case_{i:05}"));
                let mut tag = Tag {
                    case: i as u64,
                    seed_bag: seed.name,
                    kind: p.kind,
                    seed: rng_seed,
                    offset: 0,
                    entry: "mutate",
                };
                guard::set_current(tag);
                watchdog.set(worker, Some(tag));
                let t0 = Instant::now();
                let case = mutate::make_case(seed, p.kind, &mut rng, &dir);
                tag.offset = case.offset;
                let dir_name = dir.file_name().unwrap().to_string_lossy().into_owned();
                let describe = || {
                    format!(
                        "case {i} (seed bag {}, kind {}, seed {rng_seed:#x}, offset {}, target {}): {}",
                        seed.name,
                        p.kind,
                        case.offset,
                        case.target.display(),
                        case.note
                    )
                };
                let mut outcomes = Vec::new();
                let mut times = [Duration::ZERO; 4];
                for (e, entry) in ENTRIES.iter().enumerate() {
                    let t_entry = Instant::now();
                    tag.entry = entry;
                    guard::set_current(tag);
                    watchdog.entry(worker, entry);
                    let recovered = dir.join("recovered");
                    outcomes.push(guarded(|| match e {
                        0 => info(&case.target),
                        1 => play(&case.target),
                        2 => eval(&case.target, models, &dir.join("eval")),
                        // In place for even cases, into a new bag for odd ones.
                        _ => recover(&case.target, (i % 2 == 1).then_some(recovered.as_path())),
                    }));
                    times[e] = t_entry.elapsed();
                }
                guard::set_current(Tag::IDLE);
                let elapsed = t0.elapsed();
                watchdog.set(worker, None);

                let mut failures = Vec::new();
                for (entry, o) in ENTRIES.iter().zip(&outcomes) {
                    match o {
                        Outcome::Panic(m) => {
                            failures.push(format!("PANIC in {entry}: {m}"));
                        }
                        Outcome::Err(text) => {
                            if let Some(why) = unclear(text, &dir_name) {
                                failures.push(format!("UNCLEAR error from {entry} ({why}): {text:?}"));
                            }
                        }
                        Outcome::Ok(_) => {}
                    }
                }
                for x in &case.expect {
                    let (entry, ok) = match *x {
                        Expect::ErrorMentions(entry, needle) => (
                            entry,
                            matches!(&outcomes[entry as usize], Outcome::Err(t) if t.to_lowercase().contains(needle)),
                        ),
                        Expect::Error(entry) => {
                            (entry, matches!(&outcomes[entry as usize], Outcome::Err(_)))
                        }
                        Expect::AllMessages(entry) => (
                            entry,
                            matches!(&outcomes[entry as usize], Outcome::Ok(n) if *n == seed.messages),
                        ),
                        Expect::ErrorOrAllMessages(entry) => (
                            entry,
                            match &outcomes[entry as usize] {
                                Outcome::Ok(n) => *n == seed.messages,
                                Outcome::Err(_) => true,
                                Outcome::Panic(_) => false,
                            },
                        ),
                    };
                    if !ok {
                        failures.push(format!(
                            "SPOT CHECK {x:?} failed: {} answered {:?}",
                            ENTRIES[entry as usize], outcomes[entry as usize]
                        ));
                    }
                }
                let _ = std::fs::remove_dir_all(&dir);

                let mut t = totals.lock().unwrap();
                t.cases += 1;
                *t.per_seed.entry(seed.name).or_default() += 1;
                t.spot_checks += case.expect.len() as u64;
                let k = t.kinds.entry(p.kind).or_default();
                k.0 += 1;
                for (e, o) in outcomes.iter().enumerate() {
                    match o {
                        Outcome::Ok(_) => k.1[e][0] += 1,
                        _ => k.1[e][1] += 1,
                    }
                }
                for (e, o) in outcomes.iter().enumerate() {
                    t.entry_time[e] += times[e];
                    t.entries[e][match o {
                        Outcome::Ok(_) => 0,
                        Outcome::Err(_) => 1,
                        Outcome::Panic(_) => 2,
                    }] += 1;
                }
                if elapsed > t.slowest.0 {
                    t.slowest = (elapsed, describe());
                }
                for f in failures {
                    eprintln!("bag fuzz: {f}\n    in {}", describe());
                    t.failures.push(format!("{f}\n    in {}", describe()));
                }
            });
        }
    });
    drop(watchdog);

    let t = totals.into_inner().unwrap();
    let (largest, refused, refused_largest) = guard::allocations();
    let sqlite_largest = guard::sqlite_largest_malloc().max(sqlite_before);
    let wall = started.elapsed();
    let mut out = String::new();
    let _ = writeln!(
        out,
        "bag fuzz: {} cases in {:.1} s wall ({WORKERS} workers)",
        t.cases,
        wall.as_secs_f64()
    );
    let _ = writeln!(out, "  seed bags: {:?}", t.per_seed);
    for (e, name) in ENTRIES.iter().enumerate() {
        let [ok, err, panic] = t.entries[e];
        let _ = writeln!(out,
            "  {name:<15} tried {:>6}: ok {ok:>6}, clear errors {err:>6}, panics {panic}; {:.2} ms per case",
            ok + err + panic,
            t.entry_time[e].as_secs_f64() * 1e3 / t.cases.max(1) as f64
        );
    }
    let _ = writeln!(
        out,
        "  per kind (ok/error per entry point: info, play, eval, recover):"
    );
    for kind in KINDS {
        if let Some((n, by)) = t.kinds.get(kind) {
            let cells: Vec<String> = by
                .iter()
                .map(|[ok, err]| format!("{ok:>5}/{err:<5}"))
                .collect();
            let _ = writeln!(out, "    {kind:<21} {n:>5} cases  {}", cells.join(" "));
        }
    }
    let _ = writeln!(
        out,
        "  spot checks: {} ({} failed)",
        t.spot_checks,
        t.failures.iter().filter(|f| f.starts_with("SPOT")).count()
    );
    let _ = writeln!(out,
        "  largest allocation: {largest} B ({:.1} MiB) through the Rust allocator, {sqlite_largest} B ({:.1} MiB) by SQLite; refused over 1 GiB: {refused} (largest {refused_largest} B)",
        largest as f64 / 1048576.0,
        sqlite_largest as f64 / 1048576.0
    );
    let _ = writeln!(
        out,
        "  slowest case: {:.1} ms: {}",
        t.slowest.0.as_secs_f64() * 1e3,
        t.slowest.1
    );
    let _ = writeln!(
        out,
        "  failures: {} (panics, unclear errors, failed spot checks); aborts: 0",
        t.failures.len()
    );

    lkmrl_agent::test_support::report_totals("bag_fuzz", out.trim_end());

    assert!(
        t.failures.is_empty(),
        "{} failures:\n{}",
        t.failures.len(),
        t.failures.join("\n")
    );
    assert_eq!(refused, 0, "allocations over 1 GiB were requested");
    assert!(largest < ALLOC_LIMIT && (sqlite_largest as usize) < ALLOC_LIMIT);
    if only.is_none() {
        assert!(t.cases >= 10_000, "only {} cases", t.cases);
    }
}
