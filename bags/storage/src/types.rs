//! The message types this crate knows: the six `lkmrl_msgs` topic messages with
//! their `ros2msg` schemas (from `lkmrl-msgs`, generated from the .msg
//! files), type-name helpers, and CDR helpers. Topic names are not here:
//! they belong to the node suite (`lkmrl_nodes::ros::LkTopic`; the bag tool,
//! `lkmrl-bag-tool`, takes them from there).

use lkmrl_msgs::{
    ControlCommand, EpisodeStatus, Observation, PedestrianBelief, PedestrianBeliefArray,
    RosMessage, Scene,
};

/// A message type known to this crate.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct KnownType {
    /// `pkg/msg/Name`.
    pub ros_type: &'static str,
    /// DDS type name, `pkg::msg::dds_::Name_`.
    pub dds_type: &'static str,
    /// Full `ros2msg` schema text with dependencies.
    pub schema: &'static str,
}

impl KnownType {
    pub const fn of<T: RosMessage>() -> Self {
        KnownType {
            ros_type: T::ROS_TYPE,
            dds_type: T::DDS_TYPE,
            schema: T::SCHEMA,
        }
    }
}

/// The lkmrl_msgs types of the node suite's topics.
pub const KNOWN_TYPES: [KnownType; 6] = [
    KnownType::of::<Observation>(),
    KnownType::of::<PedestrianBelief>(),
    KnownType::of::<ControlCommand>(),
    KnownType::of::<EpisodeStatus>(),
    KnownType::of::<Scene>(),
    KnownType::of::<PedestrianBeliefArray>(),
];

/// Looks a type up by its ROS name (`pkg/msg/Name`; `pkg/Name` accepted).
pub fn known_type(ros_type: &str) -> Option<KnownType> {
    let normal = normalize_type_name(ros_type);
    KNOWN_TYPES.iter().copied().find(|t| t.ros_type == normal)
}

/// `pkg/Name` → `pkg/msg/Name`; other forms unchanged.
pub fn normalize_type_name(ros_type: &str) -> String {
    let parts: Vec<&str> = ros_type.split('/').collect();
    match parts.as_slice() {
        [pkg, name] => format!("{pkg}/msg/{name}"),
        _ => ros_type.to_string(),
    }
}

/// DDS type name of a ROS type name (`pkg/msg/Name` → `pkg::msg::dds_::Name_`).
pub fn dds_type_name(ros_type: &str) -> Option<String> {
    let normal = normalize_type_name(ros_type);
    let parts: Vec<&str> = normal.split('/').collect();
    match parts.as_slice() {
        [pkg, kind, name] if !pkg.is_empty() && !name.is_empty() => {
            Some(format!("{pkg}::{kind}::dds_::{name}_"))
        }
        _ => None,
    }
}

/// Length of the CDR message at the start of `data` (encapsulation header
/// included) for a known type; `None` for other types or undecodable data.
/// DDS implementations pad payloads to a multiple of 4 bytes (rustdds does
/// so without saying so in the representation options); this finds the
/// message's own end so the recorder can drop that padding.
pub fn cdr_message_len(ros_type: &str, data: &[u8]) -> Option<usize> {
    use byteorder::{BigEndian, LittleEndian};
    fn len_of<T: RosMessage>(data: &[u8]) -> Option<usize> {
        let body = data.get(4..)?;
        let consumed = match data[..2] {
            [0x00, 0x01] => cdr_encoding::from_bytes::<T, LittleEndian>(body).ok()?.1,
            [0x00, 0x00] => cdr_encoding::from_bytes::<T, BigEndian>(body).ok()?.1,
            _ => return None,
        };
        Some(4 + consumed)
    }
    match normalize_type_name(ros_type).as_str() {
        t if t == Observation::ROS_TYPE => len_of::<Observation>(data),
        t if t == PedestrianBelief::ROS_TYPE => len_of::<PedestrianBelief>(data),
        t if t == ControlCommand::ROS_TYPE => len_of::<ControlCommand>(data),
        t if t == EpisodeStatus::ROS_TYPE => len_of::<EpisodeStatus>(data),
        t if t == Scene::ROS_TYPE => len_of::<Scene>(data),
        t if t == PedestrianBeliefArray::ROS_TYPE => len_of::<PedestrianBeliefArray>(data),
        _ => None,
    }
}

/// `data` without DDS alignment padding: trailing zero bytes (at most 3)
/// after the end of a known message.
pub fn strip_cdr_padding<'a>(ros_type: &str, data: &'a [u8]) -> &'a [u8] {
    match cdr_message_len(ros_type, data) {
        Some(n) if n < data.len() && data.len() - n <= 3 && data[n..].iter().all(|&b| b == 0) => {
            &data[..n]
        }
        _ => data,
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn names() {
        assert_eq!(
            dds_type_name("lkmrl_msgs/msg/Observation").unwrap(),
            "lkmrl_msgs::msg::dds_::Observation_"
        );
        assert_eq!(
            dds_type_name("std_msgs/String").unwrap(),
            "std_msgs::msg::dds_::String_"
        );
        assert_eq!(
            known_type("lkmrl_msgs/Observation").unwrap().ros_type,
            Observation::ROS_TYPE
        );
        assert!(KNOWN_TYPES
            .iter()
            .all(|t| t.schema.contains("MSG: std_msgs/Header")));
    }
}
