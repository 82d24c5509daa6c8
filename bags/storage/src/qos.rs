//! QoS profiles as rosbag2 stores them: in `metadata.yaml` (version 9: a
//! list of mappings with lowercase enum names; version ≤ 8: a YAML string
//! with integer enums) and in the MCAP channel metadata key
//! `offered_qos_profiles` (a YAML string of the same list).
//!
//! rosbags compares the two and silently yields no messages when they
//! differ, so both are always produced from the same [`QosProfile`] values.

use serde::de::{self, Deserializer, Visitor};
use serde::{Deserialize, Serialize, Serializer};
use std::fmt;

macro_rules! qos_enum {
    ($(#[$m:meta])* $name:ident { $($variant:ident = $num:expr, $text:expr;)+ }) => {
        $(#[$m])*
        #[derive(Debug, Clone, Copy, PartialEq, Eq, Hash)]
        pub enum $name { $($variant),+ }

        impl $name {
            /// Lowercase name as metadata.yaml version 9 writes it.
            pub fn as_str(self) -> &'static str {
                match self { $($name::$variant => $text),+ }
            }
            /// Integer value of the rmw enum (metadata.yaml ≤ 8).
            pub fn as_int(self) -> u64 {
                match self { $($name::$variant => $num),+ }
            }
            fn from_text(s: &str) -> Option<Self> {
                let s = s.to_ascii_lowercase();
                match s.as_str() { $($text => Some($name::$variant),)+ _ => None }
            }
            fn from_int(v: u64) -> Option<Self> {
                match v { $($num => Some($name::$variant),)+ _ => None }
            }
        }

        impl Serialize for $name {
            fn serialize<S: Serializer>(&self, s: S) -> Result<S::Ok, S::Error> {
                s.serialize_str(self.as_str())
            }
        }

        impl<'de> Deserialize<'de> for $name {
            fn deserialize<D: Deserializer<'de>>(d: D) -> Result<Self, D::Error> {
                struct V;
                impl Visitor<'_> for V {
                    type Value = $name;
                    fn expecting(&self, f: &mut fmt::Formatter) -> fmt::Result {
                        write!(f, "a {} name or integer", stringify!($name))
                    }
                    fn visit_str<E: de::Error>(self, v: &str) -> Result<$name, E> {
                        $name::from_text(v).ok_or_else(|| E::custom(format!("unknown {} {v:?}", stringify!($name))))
                    }
                    fn visit_u64<E: de::Error>(self, v: u64) -> Result<$name, E> {
                        $name::from_int(v).ok_or_else(|| E::custom(format!("unknown {} value {v}", stringify!($name))))
                    }
                    fn visit_i64<E: de::Error>(self, v: i64) -> Result<$name, E> {
                        self.visit_u64(v.max(0) as u64)
                    }
                }
                d.deserialize_any(V)
            }
        }
    };
}

qos_enum!(
    /// History policy.
    History {
        SystemDefault = 0, "system_default";
        KeepLast = 1, "keep_last";
        KeepAll = 2, "keep_all";
        Unknown = 3, "unknown";
    }
);
qos_enum!(
    /// Reliability policy.
    Reliability {
        SystemDefault = 0, "system_default";
        Reliable = 1, "reliable";
        BestEffort = 2, "best_effort";
        Unknown = 3, "unknown";
        BestAvailable = 4, "best_available";
    }
);
qos_enum!(
    /// Durability policy.
    Durability {
        SystemDefault = 0, "system_default";
        TransientLocal = 1, "transient_local";
        Volatile = 2, "volatile";
        Unknown = 3, "unknown";
        BestAvailable = 4, "best_available";
    }
);
qos_enum!(
    /// Liveliness policy.
    Liveliness {
        SystemDefault = 0, "system_default";
        Automatic = 1, "automatic";
        ManualByNode = 2, "manual_by_node";
        ManualByTopic = 3, "manual_by_topic";
        Unknown = 4, "unknown";
        BestAvailable = 5, "best_available";
    }
);

/// A duration in a QoS profile (`sec`/`nsec`).
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash, Serialize, Deserialize)]
pub struct QosTime {
    pub sec: i64,
    pub nsec: u64,
}

impl QosTime {
    /// What rosbag2 writes for an infinite duration (`RMW_DURATION_INFINITE`).
    pub const INFINITE: QosTime = QosTime {
        sec: 9_223_372_036,
        nsec: 854_775_807,
    };
    /// Zero duration ("unspecified" for rmw defaults).
    pub const ZERO: QosTime = QosTime { sec: 0, nsec: 0 };

    /// None when infinite (or unspecified = 0).
    pub fn as_duration(&self) -> Option<std::time::Duration> {
        if *self == Self::INFINITE || *self == Self::ZERO || self.sec < 0 {
            None
        } else {
            Some(std::time::Duration::new(
                self.sec as u64,
                self.nsec.min(999_999_999) as u32,
            ))
        }
    }
}

/// One offered QoS profile of a topic, as rosbag2 records it.
#[derive(Debug, Clone, PartialEq, Eq, Hash, Serialize, Deserialize)]
pub struct QosProfile {
    pub history: History,
    pub depth: u64,
    pub reliability: Reliability,
    pub durability: Durability,
    pub deadline: QosTime,
    pub lifespan: QosTime,
    pub liveliness: Liveliness,
    pub liveliness_lease_duration: QosTime,
    pub avoid_ros_namespace_conventions: bool,
}

impl QosProfile {
    /// RELIABLE / VOLATILE / KEEP_LAST(depth), other policies infinite:
    /// what the lkmrl nodes publish with (and rclpy's default with depth 10).
    pub fn reliable(depth: u64) -> Self {
        QosProfile {
            history: History::KeepLast,
            depth,
            reliability: Reliability::Reliable,
            durability: Durability::Volatile,
            deadline: QosTime::INFINITE,
            lifespan: QosTime::INFINITE,
            liveliness: Liveliness::Automatic,
            liveliness_lease_duration: QosTime::INFINITE,
            avoid_ros_namespace_conventions: false,
        }
    }

    /// BEST_EFFORT variant of [`QosProfile::reliable`].
    pub fn best_effort(depth: u64) -> Self {
        QosProfile {
            reliability: Reliability::BestEffort,
            ..Self::reliable(depth)
        }
    }
}

impl Default for QosProfile {
    fn default() -> Self {
        Self::reliable(10)
    }
}

/// The YAML text stored in the MCAP channel metadata `offered_qos_profiles`
/// (version 9 form; `"[]"` for none, as rosbag2 writes it).
pub fn qos_to_yaml_string(profiles: &[QosProfile]) -> String {
    if profiles.is_empty() {
        return "[]".to_string();
    }
    serde_yaml::to_string(profiles)
        .expect("QoS profiles always serialize")
        .trim_end()
        .to_string()
}

/// Parses `offered_qos_profiles` from a channel's metadata or a version ≤ 8
/// metadata.yaml (a YAML string; empty = none).
pub fn qos_from_yaml_string(text: &str) -> Result<Vec<QosProfile>, String> {
    if text.trim().is_empty() {
        return Ok(Vec::new());
    }
    let value: serde_yaml::Value =
        crate::yaml::parse(text).map_err(|e| format!("offered_qos_profiles: {e}"))?;
    match value {
        serde_yaml::Value::Null => Ok(Vec::new()),
        v => serde_yaml::from_value(v).map_err(|e| format!("offered_qos_profiles: {e}")),
    }
}

/// The QoS the recorder subscribes with so it matches every offered profile:
/// reliable only if all publishers are reliable, transient-local only if all are.
pub fn subscription_qos(offered: &[QosProfile]) -> QosProfile {
    let mut q = QosProfile::reliable(100);
    if offered
        .iter()
        .any(|p| p.reliability == Reliability::BestEffort)
    {
        q.reliability = Reliability::BestEffort;
    }
    if !offered.is_empty()
        && offered
            .iter()
            .all(|p| p.durability == Durability::TransientLocal)
    {
        q.durability = Durability::TransientLocal;
    }
    q
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn yaml_roundtrip_and_v8_integers() {
        let p = vec![QosProfile::reliable(10), QosProfile::best_effort(1)];
        let text = qos_to_yaml_string(&p);
        assert!(text.contains("history: keep_last"), "{text}");
        assert_eq!(qos_from_yaml_string(&text).unwrap(), p);
        assert_eq!(qos_from_yaml_string("[]").unwrap(), vec![]);
        assert_eq!(qos_from_yaml_string("").unwrap(), vec![]);
        let v8 = "- history: 1\n  depth: 10\n  reliability: 1\n  durability: 2\n  deadline: {sec: 9223372036, nsec: 854775807}\n  lifespan: {sec: 9223372036, nsec: 854775807}\n  liveliness: 1\n  liveliness_lease_duration: {sec: 9223372036, nsec: 854775807}\n  avoid_ros_namespace_conventions: false\n";
        assert_eq!(
            qos_from_yaml_string(v8).unwrap(),
            vec![QosProfile::reliable(10)]
        );
    }
}
