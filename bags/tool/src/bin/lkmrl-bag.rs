//! `lkmrl-bag`: record, inspect, play, salvage and evaluate rosbag2 bags of
//! the lkmrl topics. `lkmrl-bag --help` and `lkmrl-bag <command> --help`
//! describe every option; docs/bags.md has examples.

use anyhow::{Context, Result};
use clap::{Args, Parser, Subcommand};
use indicatif::{ProgressBar, ProgressStyle};
use lkmrl_bag_tool::args::{rate, seconds};
use lkmrl_bag_tool::topics::{default_topics, resolve_topic};
use lkmrl_bags::{BagReader, ChunkCompression, WriterOptions};
use std::io::Write as _;
use std::path::PathBuf;
use std::time::Duration;

#[derive(Parser, Debug)]
#[command(
    name = "lkmrl-bag",
    version,
    about = "rosbag2 MCAP bags of the lkmrl topics: record, info, play, recover, eval",
    long_about = "rosbag2 MCAP bags of the lkmrl topics.\n\n\
        Bags are rosbag2 directories (metadata.yaml version 9 + one .mcap file, profile ros2, \
        ros2msg schemas, cdr messages, zstd chunks) that ros2 bag and the Python rosbags \
        library read. Reading also accepts a bare .mcap file and rosbag2 sqlite3 (.db3) storage.\n\n\
        Commands that use DDS (record, play) honour ROS_DOMAIN_ID and use loopback only \
        unless --all-interfaces is given; with ROS_SECURITY_ENABLE=true they use DDS Security \
        (ROS_SECURITY_KEYSTORE, ROS_SECURITY_STRATEGY, --enclave; docs/security.md).\n\n\
        Logging: RUST_LOG (default info), on stderr."
)]
struct Cli {
    #[command(subcommand)]
    command: Command,
}

#[derive(Subcommand, Debug)]
enum Command {
    /// Record topics (default: the four /lkmrl topics) into a new bag until SIGINT/SIGTERM.
    Record(RecordArgs),
    /// Print what a bag holds, like `ros2 bag info`.
    Info(InfoArgs),
    /// Publish a bag's messages with their original timing.
    Play(PlayArgs),
    /// Salvage a bag whose recorder was killed (no footer) and regenerate metadata.yaml.
    Recover(RecoverArgs),
    /// Bag playback evaluation: replay observations through inference + policy offline.
    Eval(Box<EvalArgs>),
    /// Write simulator episodes as a bag (for tests, benchmarks and demos).
    Synth(SynthArgs),
    /// Draw an episode top-down as an animated GIF (scene, shield's reach, belief, command per step).
    Render(RenderArgs),
    /// Print every message as a JSON line (for tests and scripting).
    #[command(hide = true)]
    Dump(DumpArgs),
}

#[derive(Args, Debug, Clone)]
struct WriteOpts {
    /// Chunk compression.
    #[arg(long, value_enum, default_value_t = ChunkCompression::Zstd)]
    compression: ChunkCompression,
    /// zstd level of the chunks (1 = fast, as rosbag2's MCAP plugin; up to 19).
    #[arg(long, default_value_t = 1, value_parser = clap::value_parser!(u32).range(0..=22))]
    zstd_level: u32,
    /// Target uncompressed chunk size in bytes.
    #[arg(long, default_value_t = 1024 * 1024)]
    chunk_size: u64,
    /// Replace the output bag if it exists.
    #[arg(long)]
    overwrite: bool,
    /// Do not compute chunk CRCs (faster; readers then cannot detect corrupted chunks).
    #[arg(long)]
    no_chunk_crc: bool,
}

impl WriteOpts {
    fn options(&self) -> WriterOptions {
        WriterOptions {
            compression: self.compression,
            compression_level: self.zstd_level,
            chunk_size: self.chunk_size,
            overwrite: self.overwrite,
            chunk_crc: !self.no_chunk_crc,
            ..WriterOptions::default()
        }
    }
}

#[derive(Args, Debug)]
struct RecordArgs {
    /// Output bag directory (must not exist). Default: lkmrl_<date-time>.
    #[arg(short, long)]
    output: Option<PathBuf>,
    /// Topics to record (relative names go under /lkmrl). Default: observation,
    /// pedestrian_belief, control_command, episode_status.
    #[arg(short, long, value_delimiter = ',')]
    topics: Vec<String>,
    /// Stop after this many messages in total (0 = until a signal).
    #[arg(long, default_value_t = 0)]
    max_messages: u64,
    /// Stop after this many seconds (0 = until a signal).
    #[arg(long, default_value = "0", value_parser = seconds, allow_negative_numbers = true)]
    duration: Duration,
    /// Flush a chunk to disk at least this often (seconds, at least 0.01), so
    /// a killed recorder loses at most this much (see `recover`).
    #[arg(long, default_value = "1", value_parser = seconds, allow_negative_numbers = true)]
    flush_interval: Duration,
    /// DDS domain (default: $ROS_DOMAIN_ID, else 0).
    #[arg(long)]
    domain_id: Option<u16>,
    /// Use every network interface instead of loopback only.
    #[arg(long)]
    all_interfaces: bool,
    /// DDS Security enclave (with $ROS_SECURITY_ENABLE=true; see docs/security.md).
    #[arg(long, value_name = "NAME")]
    enclave: Option<String>,
    /// Write a line `ready` to stdout once the subscriptions exist.
    #[arg(long, hide = true)]
    ready_line: bool,
    #[command(flatten)]
    write: WriteOpts,
}

#[derive(Args, Debug)]
struct InfoArgs {
    /// Bag directory, .mcap file or .db3 file.
    bag: PathBuf,
    /// Also print QoS and schema of each topic.
    #[arg(short, long)]
    verbose: bool,
    /// Print JSON instead of text.
    #[arg(long)]
    json: bool,
}

#[derive(Args, Debug)]
struct PlayArgs {
    /// Bag directory, .mcap file or .db3 file.
    bag: PathBuf,
    /// Playback speed factor (2 = twice as fast; 0 = as fast as possible).
    #[arg(short, long, default_value = "1", value_parser = rate, allow_negative_numbers = true)]
    rate: f64,
    /// Start over at the end, until a signal.
    #[arg(short, long = "loop", conflicts_with = "dry_run")]
    loop_: bool,
    /// Only these topics.
    #[arg(short, long, value_delimiter = ',')]
    topics: Vec<String>,
    /// Skip the first this many seconds of the bag.
    #[arg(long, default_value = "0", value_parser = seconds, allow_negative_numbers = true)]
    start_offset: Duration,
    /// Wait up to this many seconds for a subscriber on every played topic before starting
    /// (0 = do not wait).
    #[arg(long, default_value = "5", value_parser = seconds, allow_negative_numbers = true)]
    wait_for_subscribers: Duration,
    /// Do everything but publish: read and schedule the bag, check every
    /// payload as the DDS writer would, print what would be published and
    /// how long it would take at --rate, without DDS and without waiting.
    #[arg(long)]
    dry_run: bool,
    /// DDS domain (default: $ROS_DOMAIN_ID, else 0).
    #[arg(long)]
    domain_id: Option<u16>,
    /// Use every network interface instead of loopback only.
    #[arg(long)]
    all_interfaces: bool,
    /// DDS Security enclave (with $ROS_SECURITY_ENABLE=true; see docs/security.md).
    #[arg(long, value_name = "NAME")]
    enclave: Option<String>,
}

#[derive(Args, Debug)]
struct RecoverArgs {
    /// Bag directory or .mcap file.
    bag: PathBuf,
    /// Write the salvaged bag to this new directory instead of repairing in place.
    #[arg(short, long)]
    output: Option<PathBuf>,
    /// Delete the damaged original instead of keeping it as *.damaged (in place only).
    #[arg(long)]
    no_backup: bool,
    #[command(flatten)]
    write: WriteOpts,
}

#[derive(Args, Debug)]
struct EvalArgs {
    /// Bag directory, .mcap file or .db3 file with at least /lkmrl/observation.
    bag: PathBuf,
    #[command(flatten)]
    opts: lkmrl_bag_tool::eval::EvalCliOptions,
    /// Print the report (`summary.json`'s content) as one JSON line on
    /// stdout instead of the text summary.
    #[arg(long)]
    json: bool,
}

#[derive(Args, Debug)]
struct SynthArgs {
    /// Output bag directory.
    output: PathBuf,
    /// Episodes to simulate.
    #[arg(short, long, default_value_t = 3)]
    episodes: u32,
    /// Base seed.
    #[arg(long, default_value_t = 1)]
    seed: u64,
    /// Log time of the first message, ns since the epoch.
    #[arg(long, default_value_t = 1_700_000_000_000_000_000)]
    start_ns: u64,
    /// Scenario YAML (default: the built-in SPEC §2 scenario).
    #[arg(long)]
    scenario: Option<PathBuf>,
    #[command(flatten)]
    write: WriteOpts,
}

#[derive(Args, Debug)]
#[command(
    long_about = "Draw one episode of a bag top-down as an animated GIF, one frame per \
    recorded step: road, occluders, the ego car coloured by the command (green accelerate, \
    yellow cruise, red brake) with its braking stop point (dashed), each pedestrian with its \
    track id, velocity and most likely type (hollow: hidden from the car), and what the safety \
    shield keeps clear of (orange: seen or remembered pedestrians' reachable boxes and conflict \
    zones; purple: phantoms behind occluders), recomputed with the policy node's shield over \
    the recorded scenes and commands. Below: the command, the override reason and each track's \
    belief. Reads /lkmrl/scene (else /lkmrl/observation), control_command, \
    pedestrian_beliefs (else pedestrian_belief) and episode_status. docs/visualization.md."
)]
struct RenderArgs {
    /// Bag directory, .mcap file or .db3 file.
    bag: PathBuf,
    /// Output GIF file.
    #[arg(short, long)]
    out: PathBuf,
    /// Episode id to draw (default: the lowest of the run).
    #[arg(short, long)]
    episode: Option<u32>,
    /// Which simulator run of the bag, from 0: a bag can hold several runs
    /// whose episode ids start at 0 again (run_demo.sh records two blocks).
    #[arg(long, default_value_t = 0)]
    run: u32,
    /// The recording's scenario YAML (default: the built-in SPEC §2 scenario;
    /// a street scene's file, e.g. config/scenes/street.yaml, for its bags).
    #[arg(long)]
    scenario: Option<PathBuf>,
    /// The recording policy node's safety.latency_steps (commands held by a real-time vehicle).
    #[arg(long, default_value_t = 1, value_parser = clap::value_parser!(u32).range(1..=8))]
    latency_steps: u32,
    /// Frame size in pixels, WIDTHxHEIGHT.
    #[arg(long, default_value = "1000x330", value_parser = frame_size)]
    size: (u32, u32),
    /// Display time of each frame in milliseconds (50 = real time).
    #[arg(long, default_value_t = 50, value_parser = clap::value_parser!(u32).range(10..=10_000))]
    frame_ms: u32,
    /// Also write the frame of this step as a PNG (with --png).
    #[arg(long, requires = "png")]
    png_step: Option<u32>,
    /// PNG file for --png-step.
    #[arg(long, requires = "png_step")]
    png: Option<PathBuf>,
}

fn frame_size(text: &str) -> Result<(u32, u32), String> {
    let err = || format!("expected WIDTHxHEIGHT from 320x200 to 4000x4000, got {text:?}");
    let (w, h) = text.split_once('x').ok_or_else(err)?;
    let (w, h): (u32, u32) = (
        w.trim().parse().map_err(|_| err())?,
        h.trim().parse().map_err(|_| err())?,
    );
    if !(320..=4000).contains(&w) || !(200..=4000).contains(&h) {
        return Err(err());
    }
    Ok((w, h))
}

#[derive(Args, Debug)]
struct DumpArgs {
    /// Bag directory, .mcap file or .db3 file.
    bag: PathBuf,
    /// Only these topics.
    #[arg(short, long, value_delimiter = ',')]
    topics: Vec<String>,
    /// Decode known lkmrl_msgs types into JSON fields.
    #[arg(long)]
    decode: bool,
    /// Sort by log time (default: file order).
    #[arg(long)]
    sorted: bool,
}

fn init_logging() {
    let filter = tracing_subscriber::EnvFilter::try_from_default_env().unwrap_or_else(|_| {
        tracing_subscriber::EnvFilter::new("info,rustdds=warn,ros2_client=warn")
    });
    tracing_subscriber::fmt()
        .with_env_filter(filter)
        .with_writer(std::io::stderr)
        .with_target(false)
        .init();
}

fn bar(len: u64, what: &str) -> ProgressBar {
    let pb = ProgressBar::new(len);
    pb.set_style(
        ProgressStyle::with_template("{msg:>12} [{bar:40}] {pos}/{len} ({per_sec}, eta {eta})")
            .expect("template")
            .progress_chars("=> "),
    );
    pb.set_message(what.to_string());
    pb
}

fn topics_arg(topics: &[String]) -> Option<Vec<String>> {
    (!topics.is_empty()).then(|| topics.iter().map(|t| resolve_topic(t)).collect())
}

fn main() {
    init_logging();
    let cli = Cli::parse();
    let result = match cli.command {
        Command::Record(a) => cmd_record(a),
        Command::Info(a) => cmd_info(a),
        Command::Play(a) => cmd_play(a),
        Command::Recover(a) => cmd_recover(a),
        Command::Eval(a) => cmd_eval(*a),
        Command::Synth(a) => cmd_synth(a),
        Command::Render(a) => cmd_render(a),
        Command::Dump(a) => cmd_dump(a),
    };
    if let Err(e) = result {
        eprintln!("lkmrl-bag: error: {e:#}");
        std::process::exit(1);
    }
}

fn cmd_info(a: InfoArgs) -> Result<()> {
    let bag = BagReader::open(&a.bag)?;
    if a.json {
        let topics: Vec<_> = bag
            .connections()
            .iter()
            .map(|c| {
                serde_json::json!({
                    "topic": c.topic,
                    "type": c.type_name,
                    "count": c.message_count,
                    "serialization_format": c.serialization_format,
                    "offered_qos_profiles": c.offered_qos_profiles,
                    "has_schema": c.schema.is_some(),
                })
            })
            .collect();
        let (start, end) = bag.time_range().unwrap_or((0, 0));
        let v = serde_json::json!({
            "storage_identifier": bag.storage().identifier(),
            "files": bag.files().iter().map(|(p, s)| serde_json::json!({"path": p, "size": s})).collect::<Vec<_>>(),
            "message_count": bag.message_count(),
            "start_ns": start,
            "end_ns": end,
            "duration_ns": end.saturating_sub(start),
            "topics": topics,
        });
        println!("{}", serde_json::to_string_pretty(&v)?);
    } else {
        print!("{}", lkmrl_bags::info::info_text(&bag, a.verbose));
    }
    Ok(())
}

fn cmd_synth(a: SynthArgs) -> Result<()> {
    let scenario = match &a.scenario {
        Some(p) => lkmrl_sim::ScenarioConfig::from_file(p)?,
        None => lkmrl_sim::ScenarioConfig::default(),
    };
    let opts = lkmrl_bag_tool::synth::SynthOptions {
        episodes: a.episodes,
        seed: a.seed,
        start_ns: a.start_ns,
        scenario,
        ..Default::default()
    };
    let pb = bar(a.episodes as u64, "episodes");
    let report = lkmrl_bag_tool::synth::synthesize(&a.output, &opts, &a.write.options(), |n| {
        pb.set_position(n as u64)
    })?;
    pb.finish_and_clear();
    tracing::info!(
        "wrote {}: {} episodes, {} steps, {} messages",
        a.output.display(),
        report.episodes,
        report.steps,
        report.messages
    );
    Ok(())
}

fn cmd_render(a: RenderArgs) -> Result<()> {
    let scenario = match &a.scenario {
        Some(p) => lkmrl_sim::ScenarioConfig::from_file(p)?,
        None => lkmrl_sim::ScenarioConfig::default(),
    };
    let opts = lkmrl_bag_tool::render::RenderOptions {
        episode: a.episode,
        run: a.run,
        scenario,
        shield: lkmrl_agent::ShieldConfig {
            latency_steps: a.latency_steps,
            ..Default::default()
        },
        size: a.size,
        frame_ms: a.frame_ms,
        png: a.png_step.zip(a.png.clone()),
    };
    let pb = bar(0, "frames");
    let report = lkmrl_bag_tool::render::render(&a.bag, &a.out, &opts, |done, total| {
        pb.set_length(total);
        pb.set_position(done);
    })?;
    pb.finish_and_clear();
    println!(
        "wrote {}: episode {} ({} frames, from {}; episodes of run {} of {}: {})",
        a.out.display(),
        report.episode,
        report.frames,
        if report.from_scene {
            "/lkmrl/scene"
        } else {
            "/lkmrl/observation"
        },
        a.run,
        report.runs,
        report
            .episodes
            .iter()
            .map(u32::to_string)
            .collect::<Vec<_>>()
            .join(", ")
    );
    Ok(())
}

fn cmd_recover(a: RecoverArgs) -> Result<()> {
    let pb = ProgressBar::new_spinner();
    pb.set_message("salvaging");
    let report = lkmrl_bags::recover::recover(
        &a.bag,
        a.output.as_deref(),
        !a.no_backup,
        &a.write.options(),
        |n| pb.set_position(n),
    )?;
    pb.finish_and_clear();
    for s in &report.stopped {
        tracing::warn!("{s}");
    }
    if report.dropped_schemaless > 0 {
        tracing::warn!(
            "dropped {} messages of channels without a schema",
            report.dropped_schemaless
        );
    }
    println!(
        "recovered {} messages into {}",
        report.messages,
        report.output.display()
    );
    for (t, n) in &report.per_topic {
        println!("  {t}: {n}");
    }
    for b in &report.backups {
        println!("  original kept as {}", b.display());
    }
    Ok(())
}

fn cmd_dump(a: DumpArgs) -> Result<()> {
    let bag = BagReader::open(&a.bag)?;
    let topics = topics_arg(&a.topics);
    let stdout = std::io::stdout();
    let mut out = std::io::BufWriter::new(stdout.lock());
    let mut emit =
        |topic: &str, ty: &str, log: u64, publish: u64, data: &[u8], index: u64| -> Result<()> {
            let mut v = serde_json::json!({
                "topic": topic,
                "type": ty,
                "log_time": log,
                "publish_time": publish,
                "data": hex(data),
            });
            if a.decode {
                if let Some(d) = lkmrl_bag_tool::eval::decode_to_json(ty, data) {
                    v["decoded"] = d.with_context(|| format!("message {index} on {topic}"))?;
                }
            }
            writeln!(out, "{v}")?;
            Ok(())
        };
    if a.sorted {
        let msgs = bag.read_all_sorted(topics.as_deref())?;
        for (i, m) in msgs.iter().enumerate() {
            let c = &bag.connections()[m.connection];
            emit(
                &c.topic,
                &c.type_name,
                m.log_time,
                m.publish_time,
                &m.data,
                i as u64,
            )?;
        }
    } else {
        let mut i = 0u64;
        bag.for_each_message::<anyhow::Error, _>(topics.as_deref(), |m| {
            emit(
                &m.connection.topic,
                &m.connection.type_name,
                m.log_time,
                m.publish_time,
                m.data,
                i,
            )?;
            i += 1;
            Ok(())
        })?;
    }
    out.flush()?;
    Ok(())
}

fn hex(data: &[u8]) -> String {
    const H: &[u8; 16] = b"0123456789abcdef";
    let mut s = String::with_capacity(data.len() * 2);
    for b in data {
        s.push(H[(b >> 4) as usize] as char);
        s.push(H[(b & 15) as usize] as char);
    }
    s
}

fn cmd_record(a: RecordArgs) -> Result<()> {
    let topics = match topics_arg(&a.topics) {
        None => default_topics(),
        Some(names) => {
            let all = default_topics();
            names
                .iter()
                .map(|n| {
                    all.iter().find(|t| &t.name == n).cloned().with_context(|| {
                        format!(
                            "unknown topic {n}: record knows {}",
                            all.iter()
                                .map(|t| t.name.as_str())
                                .collect::<Vec<_>>()
                                .join(", ")
                        )
                    })
                })
                .collect::<Result<Vec<_>>>()?
        }
    };
    let output = a.output.clone().unwrap_or_else(default_bag_name);
    let opts = lkmrl_bag_tool::record::RecordOptions {
        output,
        topics,
        max_messages: a.max_messages,
        duration: (!a.duration.is_zero()).then_some(a.duration),
        flush_interval: a.flush_interval.max(Duration::from_millis(10)),
        domain_id: a.domain_id,
        loopback_only: !a.all_interfaces,
        enclave: a.enclave.clone(),
        ready_line: a.ready_line,
        writer: a.write.options(),
    };
    let report = lkmrl_bag_tool::record::record(&opts)?;
    println!(
        "recorded {} messages into {}",
        report.messages,
        opts.output.display()
    );
    for (t, n) in &report.per_topic {
        println!("  {t}: {n}");
    }
    Ok(())
}

/// `lkmrl_YYYY_MM_DD-HH_MM_SS` (UTC), like rosbag2's default names.
fn default_bag_name() -> PathBuf {
    let ns = std::time::SystemTime::now()
        .duration_since(std::time::UNIX_EPOCH)
        .map(|d| d.as_nanos() as u64)
        .unwrap_or(0);
    PathBuf::from(lkmrl_bags::info::bag_name_for(ns))
}

fn cmd_play(a: PlayArgs) -> Result<()> {
    let opts = lkmrl_bag_tool::play::PlayOptions {
        bag: a.bag.clone(),
        rate: a.rate,
        looped: a.loop_,
        topics: topics_arg(&a.topics),
        start_offset: a.start_offset,
        wait_for_subscribers: a.wait_for_subscribers,
        domain_id: a.domain_id,
        loopback_only: !a.all_interfaces,
        enclave: a.enclave.clone(),
        dry_run: a.dry_run,
    };
    let report = lkmrl_bag_tool::play::play(&opts)?;
    if a.dry_run {
        println!(
            "dry run: would publish {} messages over {:.3} s at rate {:?}{}",
            report.published,
            report.span.as_secs_f64(),
            a.rate,
            if report.failed > 0 {
                format!(" ({} could not be published)", report.failed)
            } else {
                String::new()
            }
        );
    } else {
        println!(
            "published {} messages in {:.3} s",
            report.published,
            report.elapsed.as_secs_f64()
        );
    }
    for (t, n) in &report.per_topic {
        println!("  {t}: {n}");
    }
    Ok(())
}

fn cmd_eval(a: EvalArgs) -> Result<()> {
    let report = lkmrl_bag_tool::eval::run_cli(&a.bag, &a.opts)?;
    if a.json {
        println!("{}", serde_json::to_string(&report)?);
    } else {
        println!("{report}");
    }
    Ok(())
}
