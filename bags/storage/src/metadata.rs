//! `metadata.yaml` of a rosbag2 bag directory. We write version 9 (what
//! ROS 2 Jazzy/Kilted write); we read versions 1–9.

use crate::error::{BagError, Result};
use crate::qos::{qos_from_yaml_string, QosProfile};
use serde::{Deserialize, Serialize};
use std::path::Path;

/// The metadata version this crate writes.
pub const METADATA_VERSION: u32 = 9;
/// `ros_distro` written into new bags.
pub const ROS_DISTRO: &str = "kilted";

#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct MetadataFile {
    pub rosbag2_bagfile_information: BagMetadata,
}

#[derive(Debug, Clone, Copy, PartialEq, Eq, Default, Serialize, Deserialize)]
pub struct Nanoseconds {
    pub nanoseconds: u64,
}

#[derive(Debug, Clone, Copy, PartialEq, Eq, Default, Serialize, Deserialize)]
pub struct StartingTime {
    pub nanoseconds_since_epoch: u64,
}

/// `offered_qos_profiles` as found in a file: a list (version 9) or a YAML
/// string (version ≤ 8).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(untagged)]
pub enum QosField {
    List(Vec<QosProfile>),
    Text(String),
}

impl QosField {
    pub fn profiles(&self) -> std::result::Result<Vec<QosProfile>, String> {
        match self {
            QosField::List(v) => Ok(v.clone()),
            QosField::Text(t) => qos_from_yaml_string(t),
        }
    }
}

impl Default for QosField {
    fn default() -> Self {
        QosField::List(Vec::new())
    }
}

#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct TopicMetadata {
    pub name: String,
    #[serde(rename = "type")]
    pub type_name: String,
    pub serialization_format: String,
    #[serde(default)]
    pub offered_qos_profiles: QosField,
    #[serde(default)]
    pub type_description_hash: String,
}

#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct TopicWithMessageCount {
    pub topic_metadata: TopicMetadata,
    pub message_count: u64,
}

#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct FileInformation {
    pub path: String,
    pub starting_time: StartingTime,
    pub duration: Nanoseconds,
    pub message_count: u64,
}

#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct BagMetadata {
    pub version: u32,
    pub storage_identifier: String,
    pub duration: Nanoseconds,
    pub starting_time: StartingTime,
    pub message_count: u64,
    pub topics_with_message_count: Vec<TopicWithMessageCount>,
    #[serde(default)]
    pub compression_format: String,
    #[serde(default)]
    pub compression_mode: String,
    pub relative_file_paths: Vec<String>,
    #[serde(default)]
    pub files: Vec<FileInformation>,
    #[serde(default)]
    pub custom_data: Option<std::collections::BTreeMap<String, String>>,
    #[serde(default)]
    pub ros_distro: String,
}

/// Per-topic figures used to build a metadata file.
#[derive(Debug, Clone, PartialEq)]
pub struct TopicStats {
    pub name: String,
    pub type_name: String,
    pub offered_qos_profiles: Vec<QosProfile>,
    pub type_description_hash: String,
    pub message_count: u64,
}

impl BagMetadata {
    /// Metadata (version 9) of a single-file MCAP bag.
    pub fn for_mcap(
        file_name: &str,
        topics: &[TopicStats],
        start_ns: Option<u64>,
        end_ns: Option<u64>,
    ) -> Self {
        let count: u64 = topics.iter().map(|t| t.message_count).sum();
        let (start, duration) = match (start_ns, end_ns) {
            (Some(s), Some(e)) => (s, e.saturating_sub(s)),
            _ => (0, 0),
        };
        BagMetadata {
            version: METADATA_VERSION,
            storage_identifier: "mcap".into(),
            duration: Nanoseconds {
                nanoseconds: duration,
            },
            starting_time: StartingTime {
                nanoseconds_since_epoch: start,
            },
            message_count: count,
            topics_with_message_count: topics
                .iter()
                .map(|t| TopicWithMessageCount {
                    topic_metadata: TopicMetadata {
                        name: t.name.clone(),
                        type_name: t.type_name.clone(),
                        serialization_format: "cdr".into(),
                        offered_qos_profiles: QosField::List(t.offered_qos_profiles.clone()),
                        type_description_hash: t.type_description_hash.clone(),
                    },
                    message_count: t.message_count,
                })
                .collect(),
            compression_format: String::new(),
            compression_mode: String::new(),
            relative_file_paths: vec![file_name.to_string()],
            files: vec![FileInformation {
                path: file_name.to_string(),
                starting_time: StartingTime {
                    nanoseconds_since_epoch: start,
                },
                duration: Nanoseconds {
                    nanoseconds: duration,
                },
                message_count: count,
            }],
            custom_data: None,
            ros_distro: ROS_DISTRO.into(),
        }
    }

    /// Parses a metadata.yaml text; `path` only names the file in errors.
    pub fn from_yaml(text: &str, path: &Path) -> Result<Self> {
        let file: MetadataFile = crate::yaml::parse(text).map_err(|reason| BagError::Metadata {
            path: path.to_path_buf(),
            reason,
        })?;
        let m = file.rosbag2_bagfile_information;
        if m.version == 0 || m.version > METADATA_VERSION {
            return Err(BagError::Metadata {
                path: path.to_path_buf(),
                reason: format!(
                    "version {} is not supported (versions 1..={METADATA_VERSION} are)",
                    m.version
                ),
            });
        }
        Ok(m)
    }

    /// Reads and parses `path` (a metadata.yaml file).
    pub fn read(path: &Path) -> Result<Self> {
        let size = std::fs::metadata(path)
            .map_err(|e| BagError::io(path, "cannot read metadata.yaml", e))?
            .len();
        if size > crate::yaml::MAX_BYTES {
            return Err(BagError::Metadata {
                path: path.to_path_buf(),
                reason: format!(
                    "{size} bytes, more than the {} read",
                    crate::yaml::MAX_BYTES
                ),
            });
        }
        let text = std::fs::read_to_string(path)
            .map_err(|e| BagError::io(path, "cannot read metadata.yaml", e))?;
        Self::from_yaml(&text, path)
    }

    /// The YAML text (with the `rosbag2_bagfile_information` root).
    pub fn to_yaml(&self) -> String {
        serde_yaml::to_string(&MetadataFile {
            rosbag2_bagfile_information: self.clone(),
        })
        .expect("metadata always serializes")
    }

    /// Writes `dir/metadata.yaml` atomically (temporary file + rename).
    pub fn write(&self, dir: &Path) -> Result<()> {
        let path = dir.join("metadata.yaml");
        let tmp = dir.join("metadata.yaml.tmp");
        std::fs::write(&tmp, self.to_yaml())
            .map_err(|e| BagError::io(&tmp, "cannot write metadata", e))?;
        std::fs::rename(&tmp, &path)
            .map_err(|e| BagError::io(&path, "cannot move metadata into place", e))?;
        Ok(())
    }

    /// `compression_mode` normalised: `None` when the bag is not compressed
    /// at the rosbag2 level.
    pub fn compression(&self) -> Option<(String, String)> {
        let mode = self.compression_mode.trim().to_ascii_lowercase();
        if mode.is_empty() || mode == "none" {
            None
        } else {
            Some((mode, self.compression_format.clone()))
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn v9_roundtrip() {
        let m = BagMetadata::for_mcap(
            "b_0.mcap",
            &[TopicStats {
                name: "/lkmrl/observation".into(),
                type_name: "lkmrl_msgs/msg/Observation".into(),
                offered_qos_profiles: vec![QosProfile::reliable(10)],
                type_description_hash: String::new(),
                message_count: 3,
            }],
            Some(5),
            Some(15),
        );
        let text = m.to_yaml();
        assert!(text.contains("version: 9"));
        assert!(text.contains("reliability: reliable"));
        let back = BagMetadata::from_yaml(&text, Path::new("x")).unwrap();
        assert_eq!(back, m);
        assert_eq!(back.duration.nanoseconds, 10);
    }
}
