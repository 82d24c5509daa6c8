//! `lkmrl-bag play`: publishes a bag's raw CDR payloads over ROS 2
//! (ros2-client / rustdds) with their original timing, until the end (or
//! SIGINT/SIGTERM: the nodes' handler, `lkmrl_nodes::shutdown`).

use crate::dds::{create_context, create_node, ros_name, ros_qos, ros_type_name};
use crate::dds::{RawAdapter, RawCdr};
use anyhow::{anyhow, Result};
use lkmrl_bags::{BagError, BagReader};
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
        return Err(BagError::Other {
            path: opts.bag.clone(),
            reason: "no messages to play (check --topics / --start-offset)".into(),
        }
        .into());
    }
    let shutdown = Shutdown::install()?;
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
            .create_topic(&ros_name(&c.topic)?, ros_type_name(&c.type_name)?, &qos)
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
                if Instant::now() >= deadline || shutdown.requested() {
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
                if shutdown.requested() {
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
