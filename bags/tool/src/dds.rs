//! What `record` and `play` share on the DDS side: the raw-CDR rustdds
//! adapter, the context and node (both from `lkmrl-nodes`' `ros` module,
//! like the nodes'), and the conversions between rosbag2 QoS profiles and
//! names and ros2-client's.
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
//! the loopback interface only (same rules as the nodes).

use anyhow::{anyhow, bail, Result};
use lkmrl_bags::qos::{self as bagqos, QosProfile as BagQos, QosTime};
use lkmrl_bags::types::normalize_type_name;
use ros2_client::dds::rustdds::{self, no_key, RepresentationIdentifier};
use ros2_client::{Context, MessageTypeName, Name, Node};
use std::time::{Duration, SystemTime, UNIX_EPOCH};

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

/// The CDR body a raw writer sends for `payload` (encapsulation header +
/// body, as a bag stores it): only CDR little endian can go out raw.
pub fn publishable(payload: &[u8]) -> Result<&[u8], RawError> {
    match payload.split_first_chunk::<4>() {
        Some((h, body)) if h[..2] == lkmrl_msgs::CDR_LE[..2] => Ok(body),
        Some((h, _)) => Err(RawError(format!(
            "payload encapsulation {:02x}{:02x} is not CDR little endian; cannot publish it raw",
            h[0], h[1]
        ))),
        None => Err(RawError("payload shorter than its CDR header".into())),
    }
}

impl no_key::SerializerAdapter<RawCdr> for RawAdapter {
    type Error = RawError;

    fn output_encoding() -> RepresentationIdentifier {
        RepresentationIdentifier::CDR_LE
    }

    fn to_bytes(value: &RawCdr) -> Result<rustdds::bytes::Bytes, RawError> {
        publishable(&value.0).map(rustdds::bytes::Bytes::copy_from_slice)
    }
}

// ------------------------------------------------------------ context, node

/// A ros2-client context on a participant in `domain` (default
/// `$ROS_DOMAIN_ID`, else 0), loopback only when asked (the default of both
/// commands), DDS Security from `ROS_SECURITY_*` and `enclave`:
/// `lkmrl-nodes`' plumbing, so the bag tools and the nodes meet.
pub fn create_context(
    domain: Option<u16>,
    loopback_only: bool,
    enclave: Option<&str>,
) -> Result<Context> {
    lkmrl_nodes::ros::create_context(&lkmrl_nodes::ros::DdsOptions::resolve(
        domain,
        loopback_only,
        enclave,
    )?)
}

/// The node `/<name>` (no rosout, no parameters), made the nodes' way.
pub fn create_node(ctx: &Context, name: &str) -> Result<Node> {
    lkmrl_nodes::ros::create_node(ctx, "/", name, Vec::new(), false)
}

// ------------------------------------------------------------ QoS, names

/// ros2-client QoS for a rosbag2 QoS profile.
pub fn ros_qos(q: &BagQos, min_depth: u64) -> ros2_client::QosProfile {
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

/// The rosbag2 form of a ros2-client QoS profile (what a publisher built
/// with it offers).
pub fn bag_qos(q: &ros2_client::QosProfile) -> BagQos {
    use ros2_client::qos as r;
    let time = |d: Option<Duration>| match d {
        None => QosTime::INFINITE,
        Some(d) => QosTime {
            sec: d.as_secs() as i64,
            nsec: d.subsec_nanos() as u64,
        },
    };
    let (history, depth) = match q.history {
        r::History::KeepLast { depth } => (bagqos::History::KeepLast, depth as u64),
        r::History::KeepAll => (bagqos::History::KeepAll, 0),
    };
    BagQos {
        history,
        depth,
        reliability: match q.reliability {
            r::Reliability::BestEffort => bagqos::Reliability::BestEffort,
            r::Reliability::Reliable { .. } => bagqos::Reliability::Reliable,
        },
        durability: match q.durability {
            r::Durability::Volatile => bagqos::Durability::Volatile,
            r::Durability::TransientLocal => bagqos::Durability::TransientLocal,
        },
        deadline: time(q.deadline),
        lifespan: time(q.lifespan),
        liveliness: match q.liveliness {
            r::Liveliness::Automatic => bagqos::Liveliness::Automatic,
            r::Liveliness::ManualByTopic => bagqos::Liveliness::ManualByTopic,
        },
        liveliness_lease_duration: time(q.liveliness_lease),
        avoid_ros_namespace_conventions: false,
    }
}

/// Splits `/a/b/c` into (`/a/b`, `c`) for ros2-client's [`Name`].
pub fn ros_name(full: &str) -> Result<Name> {
    let full = if full.starts_with('/') {
        full.to_string()
    } else {
        format!("/{full}")
    };
    let (ns, base) = full.rsplit_once('/').expect("has a slash");
    let ns = if ns.is_empty() { "/" } else { ns };
    Name::new(ns, base).map_err(|e| anyhow!("topic name {full}: {e}"))
}

/// ros2-client's type name of a `pkg/msg/Name` type.
pub fn ros_type_name(ros_type: &str) -> Result<MessageTypeName> {
    let normal = normalize_type_name(ros_type);
    let parts: Vec<&str> = normal.split('/').collect();
    match parts.as_slice() {
        [pkg, "msg", name] => Ok(MessageTypeName::new(pkg, name)),
        _ => bail!("cannot publish type {ros_type}: only pkg/msg/Name types are supported"),
    }
}

// ------------------------------------------------------------ time

/// Now, ns since the epoch.
pub fn now_ns() -> u64 {
    SystemTime::now()
        .duration_since(UNIX_EPOCH)
        .map(|d| d.as_nanos() as u64)
        .unwrap_or(0)
}

/// A DDS timestamp (32.32 fixed point seconds) in ns (a peer's value:
/// saturates past year 2554 instead of overflowing).
pub fn ticks_to_ns(ticks: u64) -> u64 {
    let secs = ticks >> 32;
    let frac = ticks & 0xFFFF_FFFF;
    secs.saturating_mul(1_000_000_000)
        .saturating_add((frac * 1_000_000_000) >> 32)
}
