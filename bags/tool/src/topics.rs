//! The node suite's topics as the bag tools record, synthesise and
//! evaluate them. Names, types and offered QoS all come from `lkmrl-nodes`
//! (`lkmrl_nodes::ros::{LkTopic, topic_qos}`, the nodes' own table): this
//! crate declares none of them again.

use crate::dds::bag_qos;
use lkmrl_bags::types::{known_type, KnownType};
use lkmrl_bags::QosProfile;
use lkmrl_nodes::ros::{topic_qos, LkTopic, DEFAULT_NAMESPACE, DEFAULT_QOS_DEPTH};

/// A topic of the node suite: name, type and the QoS its publisher offers.
#[derive(Debug, Clone, PartialEq)]
pub struct TopicSpec {
    pub name: String,
    pub ty: KnownType,
    pub qos: QosProfile,
}

/// The fully qualified name of a node-suite topic in the default
/// namespace, e.g. `/lkmrl/observation`.
pub fn topic_name(topic: LkTopic) -> String {
    topic.full_name(DEFAULT_NAMESPACE)
}

/// The six `/lkmrl` topics (names, types and QoS from `lkmrl-nodes`, the
/// node suite's own definitions): RELIABLE / VOLATILE / KEEP_LAST 10, which
/// matches rclpy's defaults.
pub fn default_topics() -> Vec<TopicSpec> {
    LkTopic::ALL
        .into_iter()
        .map(|t| TopicSpec {
            name: topic_name(t),
            ty: known_type(t.ros_type()).expect("the node suite's types are lkmrl_msgs types"),
            qos: bag_qos(&topic_qos(t, DEFAULT_QOS_DEPTH)),
        })
        .collect()
}

/// Resolves a topic name given on the command line: absolute names stay,
/// relative names (`observation`) go under the node suite's namespace.
pub fn resolve_topic(name: &str) -> String {
    if name.starts_with('/') {
        name.to_string()
    } else {
        format!("{DEFAULT_NAMESPACE}/{name}")
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn names_and_qos() {
        assert_eq!(resolve_topic("observation"), "/lkmrl/observation");
        assert_eq!(resolve_topic("/chatter"), "/chatter");
        let topics = default_topics();
        let names: Vec<&str> = topics.iter().map(|t| t.name.as_str()).collect();
        assert_eq!(
            names,
            [
                "/lkmrl/observation",
                "/lkmrl/pedestrian_belief",
                "/lkmrl/control_command",
                "/lkmrl/episode_status",
                "/lkmrl/scene",
                "/lkmrl/pedestrian_beliefs"
            ]
        );
        assert_eq!(topic_name(LkTopic::Observation), names[0]);
        assert!(topics.iter().all(|t| t.qos == QosProfile::reliable(10)));
    }
}
