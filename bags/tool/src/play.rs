//! `lkmrl-bag play`: publishes a bag's raw CDR payloads over ROS 2
//! (ros2-client / rustdds) with their original timing, until the end (or
//! SIGINT/SIGTERM: the nodes' handler, `lkmrl_nodes::shutdown`).
//!
//! Playback is in three parts: the schedule (the bag read, filtered by
//! topic and start offset, sorted by log time, and each message's due time
//! at the rate), the dispatch loop (waits for each due time and hands the
//! message to a sink, counting what was sent), and the sink: the DDS
//! writers, or — for a dry run (`--dry-run`) — a counter that checks each
//! payload as the DDS writer would and does not wait. A dry run starts no
//! DDS participant.

use crate::dds::{create_context, create_node, publishable, ros_name, ros_qos, ros_type_name};
use crate::dds::{RawAdapter, RawCdr};
use anyhow::{anyhow, bail, Context, Result};
use lkmrl_bags::{BagReader, OwnedMessage};
use lkmrl_nodes::shutdown::Shutdown;
use ros2_client::dds::rustdds::{self, no_key, QosPolicies};
use std::path::PathBuf;
use std::time::{Duration, Instant};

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
    /// DDS Security enclave (used when `ROS_SECURITY_ENABLE=true`).
    pub enclave: Option<String>,
    /// Everything but DDS: read, schedule and dispatch every message (one
    /// pass, `looped` ignored) to a counter, without waiting for due times.
    pub dry_run: bool,
}

/// What `play` did (or, for a dry run, would do).
#[derive(Debug, Clone, Default)]
pub struct PlayReport {
    /// Messages handed to DDS (dry run: that would be).
    pub published: u64,
    /// Messages the DDS writer refused (warned), e.g. a payload that is not
    /// CDR little endian.
    pub failed: u64,
    /// Per played topic: (topic, messages published).
    pub per_topic: Vec<(String, u64)>,
    /// How long one pass takes at the rate: the last message's due time.
    pub span: Duration,
    /// Wall time of the playback.
    pub elapsed: Duration,
}

/// Latest due time a message may have (~35 000 years after the start):
/// later ones are refused, so a due time can never overflow the clock.
const MAX_DUE: Duration = Duration::from_secs(1 << 40);

/// The bag's messages to play, in log-time order, each with its due time
/// after the start of a pass.
struct Schedule {
    bag: BagReader,
    messages: Vec<OwnedMessage>,
    due: Vec<Duration>,
    /// The connections played, sorted.
    used: Vec<usize>,
}

/// When a message `offset_ns` after the first is due at `rate` (0: at once).
fn due_after(offset_ns: u64, rate: f64) -> Option<Duration> {
    if rate == 0.0 {
        return Some(Duration::ZERO);
    }
    Duration::try_from_secs_f64(offset_ns as f64 / 1e9 / rate)
        .ok()
        .filter(|d| *d <= MAX_DUE)
}

fn schedule(opts: &PlayOptions) -> Result<Schedule> {
    if opts.rate.is_nan() || opts.rate < 0.0 {
        bail!("the rate must be a number >= 0, got {:?}", opts.rate);
    }
    let bag = BagReader::open(&opts.bag)?;
    let messages = bag.read_all_sorted(opts.topics.as_deref())?;
    let first = messages.first().map(|m| m.log_time).unwrap_or(0);
    let offset_ns = u64::try_from(opts.start_offset.as_nanos()).unwrap_or(u64::MAX);
    let from = first.saturating_add(offset_ns);
    let messages: Vec<_> = messages
        .into_iter()
        .filter(|m| m.log_time >= from)
        .collect();
    let Some(t0) = messages.first().map(|m| m.log_time) else {
        bail!(
            "{}: no messages to play (check --topics / --start-offset)",
            opts.bag.display()
        );
    };
    let mut used: Vec<usize> = messages.iter().map(|m| m.connection).collect();
    used.sort_unstable();
    used.dedup();
    for &ci in &used {
        let c = &bag.connections()[ci];
        ros_name(&c.topic)
            .and_then(|_| ros_type_name(&c.type_name))
            .with_context(|| format!("{}: cannot play topic {:?}", opts.bag.display(), c.topic))?;
    }
    // Sorted by log time: no message is before the first.
    let due = messages
        .iter()
        .enumerate()
        .map(|(i, m)| {
            let offset = m.log_time - t0;
            due_after(offset, opts.rate).ok_or_else(|| {
                anyhow!(
                    "{}: message {i} is {:.3} s after the first; at rate {:?} it would be due more than {} s after the start: not playable (check the bag's log times or --rate)",
                    opts.bag.display(),
                    offset as f64 / 1e9,
                    opts.rate,
                    MAX_DUE.as_secs()
                )
            })
        })
        .collect::<Result<Vec<_>>>()?;
    Ok(Schedule {
        bag,
        messages,
        due,
        used,
    })
}

/// Where the dispatch loop sends each message.
trait Sink {
    /// Publishes one payload of connection `ci`.
    async fn publish(&mut self, ci: usize, data: &[u8]) -> Result<()>;
}

/// The DDS writers, one per played connection.
struct DdsSink {
    writers: Vec<Option<no_key::DataWriter<RawCdr, RawAdapter>>>,
}

impl Sink for DdsSink {
    async fn publish(&mut self, ci: usize, data: &[u8]) -> Result<()> {
        let w = self.writers[ci]
            .as_ref()
            .ok_or_else(|| anyhow!("no writer for connection {ci}"))?;
        w.async_write(RawCdr(data.to_vec()), None)
            .await
            .map_err(|e| anyhow!("{e:?}"))
    }
}

/// The dry run's sink: checks each payload as the DDS writer would.
struct DryRunSink;

impl Sink for DryRunSink {
    async fn publish(&mut self, _ci: usize, data: &[u8]) -> Result<()> {
        publishable(data).map(|_| ()).map_err(Into::into)
    }
}

/// Failed publications warned about individually; the rest are counted.
const WARN_FAILURES: u64 = 10;

/// How long the player waits, after the last message, for every reliable
/// reader to acknowledge everything.
const TAIL_ACK_TIMEOUT: Duration = Duration::from_secs(10);

/// Hands every scheduled message to `sink`, waiting for its due time
/// unless `wait` is false, until the end (again from the start when
/// looped) or a stop request.
async fn dispatch<S: Sink>(
    s: &Schedule,
    sink: &mut S,
    opts: &PlayOptions,
    wait: bool,
    shutdown: Option<&Shutdown>,
) -> PlayReport {
    let started = Instant::now();
    let mut per_connection = vec![0u64; s.bag.connections().len()];
    let (mut published, mut failed) = (0u64, 0u64);
    let bar = indicatif::ProgressBar::new(s.messages.len() as u64);
    'outer: loop {
        let t0 = Instant::now();
        for (m, due) in s.messages.iter().zip(&s.due) {
            if shutdown.is_some_and(Shutdown::requested) {
                break 'outer;
            }
            if wait && !due.is_zero() {
                // Due times are at most MAX_DUE: the sum cannot overflow.
                let at = t0 + *due;
                if at > Instant::now() {
                    smol::Timer::at(at).await;
                }
            }
            match sink.publish(m.connection, &m.data).await {
                Ok(()) => {
                    published += 1;
                    per_connection[m.connection] += 1;
                    bar.inc(1);
                }
                Err(e) => {
                    failed += 1;
                    if failed <= WARN_FAILURES {
                        tracing::warn!(topic = %s.bag.connections()[m.connection].topic, "publish failed: {e:#}");
                    }
                }
            }
        }
        if !opts.looped || opts.dry_run {
            break;
        }
        bar.set_position(0);
    }
    bar.finish_and_clear();
    if failed > WARN_FAILURES {
        tracing::warn!("{failed} messages could not be published");
    }
    PlayReport {
        published,
        failed,
        per_topic: s
            .used
            .iter()
            .map(|&ci| (s.bag.connections()[ci].topic.clone(), per_connection[ci]))
            .collect(),
        span: s.due.last().copied().unwrap_or_default(),
        elapsed: started.elapsed(),
    }
}

/// Publishes the bag's messages (log-time order) with their original timing
/// scaled by `rate`; with `dry_run`, only checks and counts them.
pub fn play(opts: &PlayOptions) -> Result<PlayReport> {
    let s = schedule(opts)?;
    if opts.dry_run {
        return Ok(smol::block_on(dispatch(
            &s,
            &mut DryRunSink,
            opts,
            false,
            None,
        )));
    }
    let shutdown = Shutdown::install()?;
    let ctx = create_context(opts.domain_id, opts.loopback_only, opts.enclave.as_deref())?;
    let mut node = create_node(&ctx, "lkmrl_bag_player")?;
    let spinner = node
        .spinner()
        .map_err(|e| anyhow!("cannot start the node spinner: {e:?}"))?;
    let participant = ctx.domain_participant();

    let bag = &s.bag;
    let mut sink = DdsSink {
        writers: (0..bag.connections().len()).map(|_| None).collect(),
    };
    for &ci in &s.used {
        let c = &bag.connections()[ci];
        let q = c.offered_qos_profiles.first().cloned().unwrap_or_default();
        // Deep history: a burst (--rate 0) must not overwrite unacknowledged samples.
        let qos = ros_qos(&q, 10_000);
        let policies: QosPolicies = (&qos).into();
        let topic = node
            .create_topic(&ros_name(&c.topic)?, ros_type_name(&c.type_name)?, &qos)
            .map_err(|e| anyhow!("cannot create topic {}: {e:?}", c.topic))?;
        let publisher = participant
            .create_publisher(&policies)
            .map_err(|e| anyhow!("cannot create a publisher: {e:?}"))?;
        let w = publisher
            .create_datawriter_no_key::<RawCdr, RawAdapter>(&topic, Some(policies))
            .map_err(|e| anyhow!("cannot create a writer for {}: {e:?}", c.topic))?;
        sink.writers[ci] = Some(w);
    }

    let report = smol::block_on(async {
        let _spin = smol::spawn(spinner.spin());
        if !opts.wait_for_subscribers.is_zero() {
            use rustdds::{DataWriterStatus, StatusEvented};
            // A wait too long for the clock waits until the subscribers come.
            let deadline = Instant::now().checked_add(opts.wait_for_subscribers);
            let mut matched: Vec<i32> = vec![0; sink.writers.len()];
            loop {
                for &ci in &s.used {
                    if let Some(w) = sink.writers[ci].as_ref() {
                        while let Some(status) = w.try_recv_status() {
                            if let DataWriterStatus::PublicationMatched { current, .. } = status {
                                matched[ci] = current.count();
                            }
                        }
                    }
                }
                let waiting: Vec<&str> = s
                    .used
                    .iter()
                    .filter(|&&ci| matched[ci] <= 0)
                    .map(|&ci| bag.connections()[ci].topic.as_str())
                    .collect();
                if waiting.is_empty() {
                    break;
                }
                if deadline.is_some_and(|d| Instant::now() >= d) || shutdown.requested() {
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
            s.messages.len(),
            opts.bag.display()
        );
        let report = dispatch(&s, &mut sink, opts, opts.rate > 0.0, Some(&shutdown)).await;
        // Let reliable readers acknowledge the tail (a loaded reader may
        // need a repair round) before the writers go; bounded, so that a
        // reader that never acknowledges cannot hold the player.
        let deadline = Instant::now() + TAIL_ACK_TIMEOUT;
        let mut unacknowledged = Vec::new();
        for (ci, w) in sink.writers.iter().enumerate() {
            let Some(w) = w else { continue };
            let left = deadline.saturating_duration_since(Instant::now());
            let acked = futures::future::select(
                Box::pin(w.async_wait_for_acknowledgments()),
                smol::Timer::after(left),
            )
            .await;
            if !matches!(acked, futures::future::Either::Left((Ok(true), _))) {
                unacknowledged.push(bag.connections()[ci].topic.as_str());
            }
        }
        if !unacknowledged.is_empty() {
            tracing::warn!(
                "after {} s not every reader has acknowledged the end of {}: they may miss its last messages",
                TAIL_ACK_TIMEOUT.as_secs(),
                unacknowledged.join(", ")
            );
        }
        report
    });
    drop(sink);
    drop(node);
    Ok(report)
}
