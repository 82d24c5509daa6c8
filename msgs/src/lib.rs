//! Rust types of the `lkmrl_msgs` ROS 2 interface package.
//!
//! The `.msg` files in `msgs/msg/` are the single source of truth: `build.rs`
//! parses them and generates one serde struct per message (same field names
//! and order, SI units as documented there), the constants as associated
//! consts, and a [`RosMessage`] implementation carrying the ROS and DDS type
//! names and the full `ros2msg` schema text used in MCAP bags.
//!
//! Type mapping: `uint32`→`u32`, `int8`→`i8`, `float32`→`f32`,
//! `bool`→`bool`, `string`→`String`, `T[]`→`Vec<T>`, `T[N]`→`[T; N]`,
//! `std_msgs/Header`→[`Header`], `builtin_interfaces/Time`→[`Time`].
//!
//! [`to_cdr`] / [`from_cdr`] give the on-the-wire form (CDR little endian with
//! the 4-byte encapsulation header), the same encoding rustdds/ros2-client and
//! rclpy (Fast DDS) use. With the `ros2-client` feature each message also
//! implements `ros2_client::Message`, so it can be published directly.
//!
//! Besides our own messages the crate has the upstream types the suite
//! uses, generated the same way from verbatim copies of their `.msg` files
//! (`upstream/<pkg>/msg/`, versions in `upstream/README.md`), one module per
//! ROS package: `std_msgs`, `builtin_interfaces`, `diagnostic_msgs`,
//! `lifecycle_msgs` (the nodes' `/diagnostics` and managed-node interface),
//! and for a vehicle stack `geometry_msgs`, `nav_msgs` (`Odometry`, `Path`),
//! `visualization_msgs` (`MarkerArray`), `autoware_perception_msgs`
//! (`PredictedObjects`), `autoware_control_msgs` (`Control`), `vision_msgs`
//! (`Detection3DArray`), `ackermann_msgs` (`AckermannDriveStamped`),
//! `unique_identifier_msgs`, `sensor_msgs`. The ones the suite used first
//! (`Header`, `Time`, the diagnostic and lifecycle messages) are re-exported
//! at the crate root; in [`srv`] the `lifecycle_msgs` services.

use byteorder::{BigEndian, LittleEndian};
use serde::{de::DeserializeOwned, Serialize};

include!(concat!(env!("OUT_DIR"), "/generated.rs"));

// The upstream types the suite used before they moved into per-package
// modules, at the crate root as before.
pub use builtin_interfaces::Time;
pub use diagnostic_msgs::{DiagnosticArray, DiagnosticStatus, KeyValue};
pub use lifecycle_msgs::{State, Transition, TransitionDescription, TransitionEvent};
pub use std_msgs::Header;

/// serde for fixed arrays longer than serde's 32 (a `float64[36]`
/// covariance): a tuple of N elements, which CDR writes as N elements without
/// a length, like `[T; N]` of up to 32. Deserializes without allocating.
#[doc(hidden)]
pub mod big_array {
    use std::fmt;
    use std::marker::PhantomData;

    use serde::de::{Deserialize, Deserializer, Error, SeqAccess, Visitor};
    use serde::ser::{Serialize, SerializeTuple, Serializer};

    /// Writes the N elements as a tuple.
    pub fn serialize<S: Serializer, T: Serialize, const N: usize>(
        array: &[T; N],
        serializer: S,
    ) -> Result<S::Ok, S::Error> {
        let mut tuple = serializer.serialize_tuple(N)?;
        for element in array {
            tuple.serialize_element(element)?;
        }
        tuple.end()
    }

    /// Reads exactly N elements.
    pub fn deserialize<'de, D, T, const N: usize>(deserializer: D) -> Result<[T; N], D::Error>
    where
        D: Deserializer<'de>,
        T: Deserialize<'de> + Default + Copy,
    {
        struct ArrayVisitor<T, const N: usize>(PhantomData<T>);
        impl<'de, T: Deserialize<'de> + Default + Copy, const N: usize> Visitor<'de>
            for ArrayVisitor<T, N>
        {
            type Value = [T; N];
            fn expecting(&self, f: &mut fmt::Formatter) -> fmt::Result {
                write!(f, "an array of {N} elements")
            }
            fn visit_seq<A: SeqAccess<'de>>(self, mut seq: A) -> Result<[T; N], A::Error> {
                let mut array = [T::default(); N];
                for (i, slot) in array.iter_mut().enumerate() {
                    *slot = seq
                        .next_element()?
                        .ok_or_else(|| A::Error::invalid_length(i, &self))?;
                }
                Ok(array)
            }
        }
        deserializer.deserialize_tuple(N, ArrayVisitor::<T, N>(PhantomData))
    }
}

pub mod srv;

/// One field of a message, as declared in its .msg file.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct FieldInfo {
    /// Field name.
    pub name: &'static str,
    /// Type as written in the .msg file, e.g. `std_msgs/Header`, `float32[3]`.
    pub ros_type: &'static str,
    /// The generated Rust type, e.g. `Header`, `[f32; 3]`.
    pub rust_type: &'static str,
}

/// One constant of a message, as declared in its .msg file.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct ConstantInfo {
    /// Constant name (UPPER_CASE).
    pub name: &'static str,
    /// Primitive type as written in the .msg file, e.g. `int8`.
    pub ros_type: &'static str,
    /// Value as written in the .msg file, e.g. `-1`.
    pub value: &'static str,
}

/// What every generated message type knows about itself.
pub trait RosMessage:
    Serialize + DeserializeOwned + Default + Clone + std::fmt::Debug + PartialEq + 'static
{
    /// ROS package, e.g. `lkmrl_msgs`.
    const PACKAGE: &'static str;
    /// Message name, e.g. `Observation`.
    const NAME: &'static str;
    /// ROS type name, e.g. `lkmrl_msgs/msg/Observation` (MCAP schema name).
    const ROS_TYPE: &'static str;
    /// DDS type name, e.g. `lkmrl_msgs::msg::dds_::Observation_`.
    const DDS_TYPE: &'static str;
    /// The .msg file text, verbatim.
    const DEFINITION: &'static str;
    /// Full `ros2msg` schema text for MCAP, as rosbag2 writes it: the
    /// definition, then for each dependency (depth first) a line of 80 `=`,
    /// `MSG: pkg/Name` and its definition.
    const SCHEMA: &'static str;
    /// Encoding of [`RosMessage::SCHEMA`] in MCAP.
    const SCHEMA_ENCODING: &'static str = "ros2msg";
    /// Fields in declaration order.
    const FIELDS: &'static [FieldInfo];
    /// Constants in declaration order.
    const CONSTANTS: &'static [ConstantInfo];

    /// The type name ros2-client wants when creating a topic.
    #[cfg(feature = "ros2-client")]
    fn message_type_name() -> ros2_client::MessageTypeName {
        ros2_client::MessageTypeName::new(Self::PACKAGE, Self::NAME)
    }
}

/// CDR encapsulation header: plain CDR, big endian.
pub const CDR_BE: [u8; 4] = [0x00, 0x00, 0x00, 0x00];
/// CDR encapsulation header: plain CDR, little endian (what we write).
pub const CDR_LE: [u8; 4] = [0x00, 0x01, 0x00, 0x00];

/// Errors of [`to_cdr`] / [`from_cdr`].
#[derive(Debug, thiserror::Error)]
pub enum CdrError {
    /// Fewer than 4 bytes: no encapsulation header.
    #[error("CDR payload too short for the encapsulation header ({0} bytes)")]
    TooShort(usize),
    /// Encapsulation other than plain CDR (e.g. XCDR2 / parameter lists).
    #[error("unsupported CDR encapsulation {0:02x?} (only CDR_BE/CDR_LE)")]
    Encapsulation([u8; 2]),
    /// The body did not decode (truncated, bad string, ...).
    #[error("CDR decode/encode failed: {0}")]
    Cdr(#[from] cdr_encoding::Error),
}

/// Serializes `msg` as a ROS 2 serialized message: the CDR_LE encapsulation
/// header followed by the little-endian CDR body (padding bytes zero).
pub fn to_cdr<T: Serialize>(msg: &T) -> Result<Vec<u8>, CdrError> {
    let mut out = Vec::with_capacity(64);
    out.extend_from_slice(&CDR_LE);
    cdr_encoding::to_writer::<T, LittleEndian, _>(&mut out, msg)?;
    Ok(out)
}

/// Deserializes a ROS 2 serialized message (encapsulation header + CDR body,
/// either byte order). Trailing bytes (alignment padding) are ignored.
pub fn from_cdr<T: DeserializeOwned>(bytes: &[u8]) -> Result<T, CdrError> {
    if bytes.len() < 4 {
        return Err(CdrError::TooShort(bytes.len()));
    }
    let body = &bytes[4..];
    let (msg, _consumed) = match [bytes[0], bytes[1]] {
        [0x00, 0x01] => cdr_encoding::from_bytes::<T, LittleEndian>(body)?,
        [0x00, 0x00] => cdr_encoding::from_bytes::<T, BigEndian>(body)?,
        other => return Err(CdrError::Encapsulation(other)),
    };
    Ok(msg)
}

impl Time {
    /// Time from nanoseconds (since the epoch, or since simulation start).
    pub fn from_nanos(nanos: i64) -> Self {
        Time {
            sec: nanos.div_euclid(1_000_000_000) as i32,
            nanosec: nanos.rem_euclid(1_000_000_000) as u32,
        }
    }

    /// Nanoseconds represented by this time.
    pub fn as_nanos(&self) -> i64 {
        self.sec as i64 * 1_000_000_000 + self.nanosec as i64
    }

    /// Time from seconds (rounded to the nanosecond).
    pub fn from_secs_f64(secs: f64) -> Self {
        Self::from_nanos((secs * 1e9).round() as i64)
    }

    /// Seconds represented by this time.
    pub fn as_secs_f64(&self) -> f64 {
        self.sec as f64 + self.nanosec as f64 * 1e-9
    }

    /// Wall-clock time now (since the Unix epoch).
    pub fn now() -> Self {
        let d = std::time::SystemTime::now()
            .duration_since(std::time::UNIX_EPOCH)
            .unwrap_or_default();
        Time {
            sec: d.as_secs() as i32,
            nanosec: d.subsec_nanos(),
        }
    }
}

impl Header {
    /// Header with this stamp and frame id.
    pub fn new(stamp: Time, frame_id: impl Into<String>) -> Self {
        Header {
            stamp,
            frame_id: frame_id.into(),
        }
    }
}

/// Number of policy inputs in an [`Observation`].
pub const OBSERVATION_LEN: usize = 12;

impl Observation {
    /// Names of the 12 policy inputs in network order (= .msg order).
    pub const VALUE_NAMES: [&'static str; OBSERVATION_LEN] = [
        "car_distance_to_destination",
        "ped_distance_to_far_curb",
        "car_speed",
        "ped_speed",
        "car_action",
        "ped_action",
        "prev_car_distance_to_destination",
        "prev_ped_distance_to_far_curb",
        "prev_car_speed",
        "prev_ped_speed",
        "prev_car_action",
        "prev_ped_action",
    ];

    /// Builds an observation from the simulator's 12-value state
    /// `[d_c, d_p, v_c, v_p, a_c, a_p]` at t then at t-1.
    pub fn from_values(
        header: Header,
        episode_id: u32,
        step: u32,
        v: &[f32; OBSERVATION_LEN],
    ) -> Self {
        Observation {
            header,
            episode_id,
            step,
            car_distance_to_destination: v[0],
            ped_distance_to_far_curb: v[1],
            car_speed: v[2],
            ped_speed: v[3],
            car_action: v[4],
            ped_action: v[5],
            prev_car_distance_to_destination: v[6],
            prev_ped_distance_to_far_curb: v[7],
            prev_car_speed: v[8],
            prev_ped_speed: v[9],
            prev_car_action: v[10],
            prev_ped_action: v[11],
        }
    }

    /// The 12 policy inputs in network order.
    pub fn values(&self) -> [f32; OBSERVATION_LEN] {
        [
            self.car_distance_to_destination,
            self.ped_distance_to_far_curb,
            self.car_speed,
            self.ped_speed,
            self.car_action,
            self.ped_action,
            self.prev_car_distance_to_destination,
            self.prev_ped_distance_to_far_curb,
            self.prev_car_speed,
            self.prev_ped_speed,
            self.prev_car_action,
            self.prev_ped_action,
        ]
    }

    /// True when all 12 values are finite (not NaN or infinite).
    pub fn is_finite(&self) -> bool {
        self.values().iter().all(|v| v.is_finite())
    }
}

impl ControlCommand {
    /// Index of an action code in [`ControlCommand::action_probabilities`]
    /// (BRAKE 0, CRUISE 1, ACCELERATE 2); `None` for an unknown code.
    pub fn probability_index(action: i8) -> Option<usize> {
        match action {
            Self::BRAKE => Some(0),
            Self::CRUISE => Some(1),
            Self::ACCELERATE => Some(2),
            _ => None,
        }
    }
}

#[cfg(test)]
mod tests;
