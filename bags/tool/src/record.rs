//! `lkmrl-bag record`: raw-CDR recording over ROS 2 (ros2-client /
//! rustdds) into a new bag, until SIGINT/SIGTERM (the nodes' handler,
//! `lkmrl_nodes::shutdown`) or the limits.

use crate::dds::{create_context, create_node, now_ns, ros_name, ros_qos, ros_type_name};
use crate::dds::{RawAdapter, RawCdr};
use crate::topics::TopicSpec;
use anyhow::{anyhow, Result};
use futures::StreamExt;
use lkmrl_bags::qos::subscription_qos;
use lkmrl_bags::types::strip_cdr_padding;
use lkmrl_bags::{BagWriter, TopicId, WriterOptions};
use lkmrl_nodes::shutdown::Shutdown;
use ros2_client::dds::rustdds::dds::ReadResult;
use ros2_client::dds::rustdds::no_key::DeserializedCacheChange;
use ros2_client::dds::rustdds::QosPolicies;
use std::path::PathBuf;
use std::time::{Duration, Instant};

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
    /// DDS Security enclave (used when `ROS_SECURITY_ENABLE=true`).
    pub enclave: Option<String>,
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
    let shutdown = Shutdown::install()?;
    let ctx = create_context(opts.domain_id, opts.loopback_only, opts.enclave.as_deref())?;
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
        let sub_qos = ros_qos(&subscription_qos(std::slice::from_ref(&spec.qos)), 1000);
        let policies: QosPolicies = (&sub_qos).into();
        let topic = node
            .create_topic(
                &ros_name(&spec.name)?,
                ros_type_name(spec.ty.ros_type)?,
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
    let under_limit =
        |w: &BagWriter| opts.max_messages == 0 || w.message_count() < opts.max_messages;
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
                    record_sample(&mut writer, &ids, &opts.topics, i, sample, &mut errors)?;
                    if !under_limit(&writer) {
                        break;
                    }
                }
                _ = futures::FutureExt::fuse(tick.next()) => {}
            }
            if shutdown.requested() {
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
        drop(merged);
        // Samples that arrived before the stop but were not taken yet go
        // into the bag too: a stop right after a burst loses nothing.
        for (i, reader) in readers.iter().enumerate() {
            while under_limit(&writer) {
                let Some(sample) = reader.try_take_one().transpose() else {
                    break;
                };
                let unreadable = sample.is_err();
                record_sample(&mut writer, &ids, &opts.topics, i, sample, &mut errors)?;
                if unreadable {
                    break;
                }
            }
        }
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

/// Writes one received sample of `topics[i]` into the bag (log time: now;
/// publish time: the writer's source timestamp), or counts and warns about
/// one that could not be read.
fn record_sample(
    writer: &mut BagWriter,
    ids: &[TopicId],
    topics: &[TopicSpec],
    i: usize,
    sample: ReadResult<DeserializedCacheChange<RawCdr>>,
    errors: &mut u64,
) -> Result<()> {
    match sample {
        Ok(dcc) => {
            let log = now_ns();
            let publish = dcc
                .source_timestamp()
                .map(|t| crate::dds::ticks_to_ns(t.to_ticks()))
                .unwrap_or(log);
            let RawCdr(data) = dcc.into_value();
            // The payload as published, minus the DDS padding.
            let data = strip_cdr_padding(topics[i].ty.ros_type, &data);
            writer.write_raw(ids[i], log, publish, data)?;
        }
        Err(e) => {
            *errors += 1;
            if *errors <= 10 {
                tracing::warn!(topic = %topics[i].name, "dropped a sample that could not be read: {e:?}");
            }
        }
    }
    Ok(())
}
