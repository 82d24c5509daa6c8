//! Recording and playback over ROS 2 (ros2-client / rustdds).
//!
//! Both directions move raw CDR: the recorder's DDS readers use a
//! deserializer adapter that keeps the serialized payload (the 4-byte
//! encapsulation header is rebuilt from the representation identifier) and
//! the player's writers send the bag's bytes as they are. Nothing is
//! deserialized or re-serialized, so `play` → `record` reproduces the
//! payloads byte for byte, and `play` can publish types this crate does not
//! know.
//!
//! The participant honours `ROS_DOMAIN_ID` and, unless told otherwise, uses
//! the loopback interface only (same rules as the nodes, `lkmrl-nodes`'
//! `ros` module).

use crate::error::BagError;
use crate::qos::{self as bagqos, QosProfile as BagQos};
use crate::reader::BagReader;
use crate::types::{dds_type_name, normalize_type_name, TopicSpec};
use crate::writer::{BagWriter, TopicId, WriterOptions};
use anyhow::{anyhow, bail, Context as _, Result};
use futures::StreamExt;
use ros2_client::dds::rustdds::{self, no_key, QosPolicies, RepresentationIdentifier};
use ros2_client::{Context, MessageTypeName, Name, Node, NodeName, NodeOptions};
use std::path::PathBuf;
use std::sync::atomic::{AtomicBool, Ordering};
use std::sync::Arc;
use std::time::{Duration, Instant, SystemTime, UNIX_EPOCH};

// ------------------------------------------------------------ raw CDR adapter

/// A serialized message: encapsulation header + CDR body.
#[derive(Debug, Clone)]
pub struct RawCdr(pub Vec<u8>);

/// rustdds (de)serializer adapter that keeps bytes as they are.
pub struct RawAdapter;

#[derive(Debug, Clone, Copy)]
pub struct RawDecoder;

#[derive(Debug)]
pub struct RawError(String);

impl std::fmt::Display for RawError {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.write_str(&self.0)
    }
}

impl std::error::Error for RawError {}

const SUPPORTED: [RepresentationIdentifier; 2] = [
    RepresentationIdentifier::CDR_LE,
    RepresentationIdentifier::CDR_BE,
];

impl no_key::DeserializerAdapter<RawCdr> for RawAdapter {
    type Error = RawError;
    type Decoded = RawCdr;

    fn supported_encodings() -> &'static [RepresentationIdentifier] {
        &SUPPORTED
    }

    fn transform_decoded(decoded: RawCdr) -> RawCdr {
        decoded
    }
}

impl no_key::DefaultDecoder<RawCdr> for RawAdapter {
    type Decoder = RawDecoder;
    const DECODER: RawDecoder = RawDecoder;
}

impl<'de> no_key::Decode<'de, RawCdr> for RawDecoder {
    type Error = RawError;

    fn decode_bytes(
        self,
        input_bytes: &'de [u8],
        encoding: RepresentationIdentifier,
    ) -> Result<RawCdr, RawError> {
        let mut v = Vec::with_capacity(input_bytes.len() + 4);
        let header = if encoding == RepresentationIdentifier::CDR_BE {
            lkmrl_msgs::CDR_BE
        } else {
            lkmrl_msgs::CDR_LE
        };
        v.extend_from_slice(&header);
        v.extend_from_slice(input_bytes);
        Ok(RawCdr(v))
    }
}

impl no_key::SerializerAdapter<RawCdr> for RawAdapter {
    type Error = RawError;

    fn output_encoding() -> RepresentationIdentifier {
        RepresentationIdentifier::CDR_LE
    }

    fn to_bytes(value: &RawCdr) -> Result<rustdds::bytes::Bytes, RawError> {
        match value.0.get(..4) {
            Some(h) if h[..2] == lkmrl_msgs::CDR_LE[..2] => {
                Ok(rustdds::bytes::Bytes::copy_from_slice(&value.0[4..]))
            }
            Some(h) => Err(RawError(format!(
                "payload encapsulation {:02x}{:02x} is not CDR little endian; cannot publish it raw",
                h[0], h[1]
            ))),
            None => Err(RawError("payload shorter than its CDR header".into())),
        }
    }
}

// ------------------------------------------------------------ DDS plumbing

/// A ros2-client context on a participant in `domain` (default
/// `$ROS_DOMAIN_ID`, else 0), loopback only when asked (the default of both
/// commands): `lkmrl-nodes`' plumbing, so the bag tools and the nodes meet.
pub fn create_context(domain: Option<u16>, loopback_only: bool) -> Result<Context> {
    let domain_id = lkmrl_nodes::ros::resolve_domain_id(domain)?;
    lkmrl_nodes::ros::create_context(&lkmrl_nodes::ros::DdsOptions {
        domain_id,
        loopback_only,
    })
}

fn create_node(ctx: &Context, name: &str) -> Result<Node> {
    let node_name = NodeName::new("/", name).map_err(|e| anyhow!("node name {name}: {e}"))?;
    ctx.new_node(node_name, NodeOptions::new().enable_rosout(false))
        .map_err(|e| anyhow!("cannot create node {name}: {e:?}"))
}

/// ros2-client QoS for a rosbag2 QoS profile.
fn ros_qos(q: &BagQos, min_depth: u64) -> ros2_client::QosProfile {
    use ros2_client::qos::{Durability, History, Reliability, WhenFull};
    let reliability = match q.reliability {
        bagqos::Reliability::BestEffort => Reliability::BestEffort,
        _ => Reliability::Reliable {
            when_full: WhenFull::Wait(Duration::from_millis(100)),
        },
    };
    let durability = match q.durability {
        bagqos::Durability::TransientLocal => Durability::TransientLocal,
        _ => Durability::Volatile,
    };
    let history = match q.history {
        bagqos::History::KeepAll => History::KeepAll,
        _ => History::KeepLast {
            depth: q.depth.max(min_depth).min(100_000) as usize,
        },
    };
    ros2_client::QosProfile::publisher_default()
        .reliability(reliability)
        .durability(durability)
        .history(history)
}

/// Splits `/a/b/c` into (`/a/b`, `c`) for ros2-client's [`Name`].
fn topic_name(full: &str) -> Result<Name> {
    let full = if full.starts_with('/') {
        full.to_string()
    } else {
        format!("/{full}")
    };
    let (ns, base) = full.rsplit_once('/').expect("has a slash");
    let ns = if ns.is_empty() { "/" } else { ns };
    Name::new(ns, base).map_err(|e| anyhow!("topic name {full}: {e}"))
}

fn type_name(ros_type: &str) -> Result<MessageTypeName> {
    let normal = normalize_type_name(ros_type);
    let parts: Vec<&str> = normal.split('/').collect();
    match parts.as_slice() {
        [pkg, "msg", name] => Ok(MessageTypeName::new(pkg, name)),
        _ => {
            let _ = dds_type_name(ros_type);
            bail!("cannot publish type {ros_type}: only pkg/msg/Name types are supported")
        }
    }
}

fn now_ns() -> u64 {
    SystemTime::now()
        .duration_since(UNIX_EPOCH)
        .map(|d| d.as_nanos() as u64)
        .unwrap_or(0)
}

fn ticks_to_ns(ticks: u64) -> u64 {
    let secs = ticks >> 32;
    let frac = ticks & 0xFFFF_FFFF;
    secs * 1_000_000_000 + ((frac * 1_000_000_000) >> 32)
}

/// SIGINT/SIGTERM set this flag (installed once per process).
fn stop_flag() -> Result<Arc<AtomicBool>> {
    static FLAG: std::sync::OnceLock<Arc<AtomicBool>> = std::sync::OnceLock::new();
    if let Some(f) = FLAG.get() {
        return Ok(f.clone());
    }
    let flag = Arc::new(AtomicBool::new(false));
    let f = flag.clone();
    ctrlc::set_handler(move || f.store(true, Ordering::SeqCst))
        .context("cannot install the SIGINT/SIGTERM handler")?;
    let _ = FLAG.set(flag.clone());
    Ok(flag)
}

// ------------------------------------------------------------ record

/// What `record` does.
#[derive(Debug, Clone)]
pub struct RecordOptions {
    pub output: PathBuf,
    pub topics: Vec<TopicSpec>,
    /// Stop after this many messages (0 = no limit).
    pub max_messages: u64,
    pub duration: Option<Duration>,
    pub flush_interval: Duration,
    /// DDS domain (`None`: `$ROS_DOMAIN_ID`, else 0).
    pub domain_id: Option<u16>,
    pub loopback_only: bool,
    /// Print `ready` on stdout once subscribed.
    pub ready_line: bool,
    pub writer: WriterOptions,
}

/// What `record` wrote.
#[derive(Debug, Clone, Default)]
pub struct RecordReport {
    pub messages: u64,
    pub per_topic: Vec<(String, u64)>,
}

/// Records until SIGINT/SIGTERM (or the limits), then finishes the bag.
pub fn record(opts: &RecordOptions) -> Result<RecordReport> {
    let stop = stop_flag()?;
    let ctx = create_context(opts.domain_id, opts.loopback_only)?;
    let mut node = create_node(&ctx, "lkmrl_bag_recorder")?;
    let spinner = node
        .spinner()
        .map_err(|e| anyhow!("cannot start the node spinner: {e:?}"))?;
    let mut writer = BagWriter::create(&opts.output, &opts.writer)?;
    let participant = ctx.domain_participant();

    let mut readers = Vec::new();
    let mut ids: Vec<TopicId> = Vec::new();
    for spec in &opts.topics {
        // Subscribe so that every offered profile matches: reliable only
        // if the publishers are, deep enough never to lose a sample.
        let sub_qos = ros_qos(
            &bagqos::subscription_qos(std::slice::from_ref(&spec.qos)),
            1000,
        );
        let policies: QosPolicies = (&sub_qos).into();
        let topic = node
            .create_topic(
                &topic_name(&spec.name)?,
                type_name(spec.ty.ros_type)?,
                &sub_qos,
            )
            .map_err(|e| anyhow!("cannot create topic {}: {e:?}", spec.name))?;
        let subscriber = participant
            .create_subscriber(&policies)
            .map_err(|e| anyhow!("cannot create a subscriber: {e:?}"))?;
        let reader = subscriber
            .create_simple_datareader_no_key::<RawCdr, RawAdapter>(&topic, Some(policies))
            .map_err(|e| anyhow!("cannot subscribe to {}: {e:?}", spec.name))?;
        readers.push(reader);
        ids.push(writer.add_known_topic(&spec.name, spec.ty, std::slice::from_ref(&spec.qos))?);
    }
    tracing::info!(
        "recording {} into {}",
        opts.topics
            .iter()
            .map(|t| t.name.as_str())
            .collect::<Vec<_>>()
            .join(", "),
        opts.output.display()
    );
    if opts.ready_line {
        println!("ready");
        use std::io::Write;
        let _ = std::io::stdout().flush();
    }

    let started = Instant::now();
    let result: Result<()> = smol::block_on(async {
        let _spin = smol::spawn(spinner.spin());
        let streams = readers
            .iter()
            .enumerate()
            .map(|(i, r)| r.as_async_stream().map(move |s| (i, s)).boxed());
        let mut merged = futures::stream::select_all(streams);
        let mut tick = smol::Timer::interval(Duration::from_millis(100));
        let mut last_flush = Instant::now();
        // Shown only on a terminal (indicatif hides itself otherwise).
        let spinner = indicatif::ProgressBar::new_spinner();
        let mut errors = 0u64;
        loop {
            futures::select! {
                item = merged.next() => {
                    let Some((i, sample)) = item else { break };
                    match sample {
                        Ok(dcc) => {
                            let log = now_ns();
                            let publish = dcc
                                .source_timestamp()
                                .map(|t| ticks_to_ns(t.to_ticks()))
                                .unwrap_or(log);
                            let RawCdr(data) = dcc.into_value();
                            // The payload as published, minus the DDS padding.
                            let data = crate::types::strip_cdr_padding(opts.topics[i].ty.ros_type, &data);
                            writer.write_raw(ids[i], log, publish, data)?;
                            if opts.max_messages > 0 && writer.message_count() >= opts.max_messages {
                                break;
                            }
                        }
                        Err(e) => {
                            errors += 1;
                            if errors <= 10 {
                                tracing::warn!(topic = %opts.topics[i].name, "dropped a sample that could not be read: {e:?}");
                            }
                        }
                    }
                }
                _ = futures::FutureExt::fuse(tick.next()) => {}
            }
            if stop.load(Ordering::SeqCst) {
                tracing::info!("signal received: finishing the bag");
                break;
            }
            if last_flush.elapsed() >= Duration::from_millis(100)
                || writer.message_count() % 256 == 0
            {
                spinner.set_message(format!("{} messages", writer.message_count()));
                spinner.tick();
            }
            if opts.duration.is_some_and(|d| started.elapsed() >= d) {
                break;
            }
            if last_flush.elapsed() >= opts.flush_interval {
                writer.flush()?;
                last_flush = Instant::now();
            }
        }
        spinner.finish_and_clear();
        Ok(())
    });
    let per_topic = writer
        .topic_stats()
        .into_iter()
        .map(|t| (t.name, t.message_count))
        .collect();
    let messages = writer.message_count();
    let finished = writer.finish();
    result?;
    finished?;
    drop(readers);
    drop(node);
    Ok(RecordReport {
        messages,
        per_topic,
    })
}

// ------------------------------------------------------------ play

/// What `play` does.
#[derive(Debug, Clone)]
pub struct PlayOptions {
    pub bag: PathBuf,
    /// 1 = original timing, 2 = twice as fast, 0 = no waiting.
    pub rate: f64,
    pub looped: bool,
    pub topics: Option<Vec<String>>,
    pub start_offset: Duration,
    /// Wait this long for a subscriber on every topic before starting.
    pub wait_for_subscribers: Duration,
    /// DDS domain (`None`: `$ROS_DOMAIN_ID`, else 0).
    pub domain_id: Option<u16>,
    pub loopback_only: bool,
}

/// What `play` did.
#[derive(Debug, Clone, Default)]
pub struct PlayReport {
    pub published: u64,
    pub elapsed: Duration,
}

/// Publishes the bag's messages (log-time order) with their original timing
/// scaled by `rate`.
pub fn play(opts: &PlayOptions) -> Result<PlayReport> {
    let bag = BagReader::open(&opts.bag)?;
    let messages = bag.read_all_sorted(opts.topics.as_deref())?;
    let first = messages.first().map(|m| m.log_time).unwrap_or(0);
    let offset_ns = opts.start_offset.as_nanos() as u64;
    let messages: Vec<_> = messages
        .into_iter()
        .filter(|m| m.log_time >= first.saturating_add(offset_ns))
        .collect();
    if messages.is_empty() {
        return Err(BagError::other(
            &opts.bag,
            "no messages to play (check --topics / --start-offset)",
        )
        .into());
    }
    let stop = stop_flag()?;
    let ctx = create_context(opts.domain_id, opts.loopback_only)?;
    let mut node = create_node(&ctx, "lkmrl_bag_player")?;
    let spinner = node
        .spinner()
        .map_err(|e| anyhow!("cannot start the node spinner: {e:?}"))?;
    let participant = ctx.domain_participant();

    let used: Vec<usize> = {
        let mut v: Vec<usize> = messages.iter().map(|m| m.connection).collect();
        v.sort_unstable();
        v.dedup();
        v
    };
    let mut writers: Vec<Option<no_key::DataWriter<RawCdr, RawAdapter>>> =
        (0..bag.connections().len()).map(|_| None).collect();
    for &ci in &used {
        let c = &bag.connections()[ci];
        let q = c.offered_qos_profiles.first().cloned().unwrap_or_default();
        // Deep history: a burst (--rate 0) must not overwrite unacknowledged samples.
        let qos = ros_qos(&q, 10_000);
        let policies: QosPolicies = (&qos).into();
        let topic = node
            .create_topic(&topic_name(&c.topic)?, type_name(&c.type_name)?, &qos)
            .map_err(|e| anyhow!("cannot create topic {}: {e:?}", c.topic))?;
        let publisher = participant
            .create_publisher(&policies)
            .map_err(|e| anyhow!("cannot create a publisher: {e:?}"))?;
        let w = publisher
            .create_datawriter_no_key::<RawCdr, RawAdapter>(&topic, Some(policies))
            .map_err(|e| anyhow!("cannot create a writer for {}: {e:?}", c.topic))?;
        writers[ci] = Some(w);
    }

    let result: Result<PlayReport> = smol::block_on(async {
        let _spin = smol::spawn(spinner.spin());
        if !opts.wait_for_subscribers.is_zero() {
            use rustdds::{DataWriterStatus, StatusEvented};
            let deadline = Instant::now() + opts.wait_for_subscribers;
            let mut matched: Vec<i32> = vec![0; writers.len()];
            loop {
                for &ci in &used {
                    if let Some(w) = writers[ci].as_ref() {
                        while let Some(status) = w.try_recv_status() {
                            if let DataWriterStatus::PublicationMatched { current, .. } = status {
                                matched[ci] = current.count();
                            }
                        }
                    }
                }
                let waiting: Vec<&str> = used
                    .iter()
                    .filter(|&&ci| matched[ci] <= 0)
                    .map(|&ci| bag.connections()[ci].topic.as_str())
                    .collect();
                if waiting.is_empty() {
                    break;
                }
                if Instant::now() >= deadline || stop.load(Ordering::SeqCst) {
                    tracing::warn!(
                        "no subscriber on {} yet; playing anyway",
                        waiting.join(", ")
                    );
                    break;
                }
                smol::Timer::after(Duration::from_millis(20)).await;
            }
            // Discovery matched: give the readers' side a moment to finish
            // matching too (it learns of us in the same exchange).
            smol::Timer::after(Duration::from_millis(200)).await;
        }
        tracing::info!(
            "playing {} messages from {}",
            messages.len(),
            opts.bag.display()
        );
        let started = Instant::now();
        let mut published = 0u64;
        let bar = indicatif::ProgressBar::new(messages.len() as u64);
        'outer: loop {
            let t0 = Instant::now();
            let bag_t0 = messages[0].log_time;
            for m in &messages {
                if stop.load(Ordering::SeqCst) {
                    break 'outer;
                }
                if opts.rate > 0.0 {
                    let due =
                        Duration::from_secs_f64((m.log_time - bag_t0) as f64 / 1e9 / opts.rate);
                    let at = t0 + due;
                    if at > Instant::now() {
                        smol::Timer::at(at).await;
                    }
                }
                let w = writers[m.connection]
                    .as_ref()
                    .expect("writer for every used topic");
                if let Err(e) = w.async_write(RawCdr(m.data.clone()), None).await {
                    tracing::warn!(topic = %bag.connections()[m.connection].topic, "publish failed: {e:?}");
                } else {
                    published += 1;
                    bar.inc(1);
                }
            }
            if !opts.looped {
                break;
            }
            bar.set_position(0);
        }
        bar.finish_and_clear();
        // Let reliable readers acknowledge the tail before the writers go.
        for w in writers.iter().flatten() {
            let _ = futures::future::select(
                Box::pin(w.async_wait_for_acknowledgments()),
                smol::Timer::after(Duration::from_secs(2)),
            )
            .await;
        }
        Ok(PlayReport {
            published,
            elapsed: started.elapsed(),
        })
    });
    drop(writers);
    drop(node);
    result
}
