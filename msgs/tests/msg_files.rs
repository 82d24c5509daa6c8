//! Re-reads `msg/*.msg` at test time, with a parser independent of build.rs,
//! and checks the compiled Rust types against them: same messages, same field
//! names/types/order (both the `FIELDS` table and the real serde field order),
//! same constants, same verbatim definition text. A stale build or a generator
//! bug cannot pass this.

use std::collections::BTreeMap;
use std::fmt;
use std::path::PathBuf;

use lkmrl_msgs::{RosMessage, MESSAGE_TYPES};
use serde::de::{Deserializer, IgnoredAny, MapAccess, Visitor};

#[derive(Debug, Default, PartialEq)]
struct Parsed {
    text: String,
    /// (type as written, name)
    fields: Vec<(String, String)>,
    /// (type, NAME, value)
    constants: Vec<(String, String, String)>,
}

fn parse(text: &str) -> Parsed {
    let mut p = Parsed {
        text: text.to_string(),
        ..Default::default()
    };
    for line in text.lines() {
        let code = line.split('#').next().unwrap().trim();
        if code.is_empty() {
            continue;
        }
        let (ty, rest) = code.split_once(char::is_whitespace).unwrap();
        let rest = rest.trim();
        if let Some((name, value)) = rest.split_once('=') {
            p.constants.push((
                ty.to_string(),
                name.trim().to_string(),
                value.trim().to_string(),
            ));
        } else {
            // A field may carry a default value after its name.
            let name = rest.split_whitespace().next().unwrap();
            p.fields.push((ty.to_string(), name.to_string()));
        }
    }
    p
}

/// The .msg files of `dir`, keyed by ROS type name `package/msg/Name`.
fn read_msg_dir(dir: &std::path::Path, package: &str, out: &mut BTreeMap<String, Parsed>) {
    for entry in std::fs::read_dir(dir).unwrap() {
        let path = entry.unwrap().path();
        if path.extension().is_some_and(|e| e == "msg") {
            let name = path.file_stem().unwrap().to_str().unwrap().to_string();
            let text = std::fs::read_to_string(&path).unwrap();
            out.insert(format!("{package}/msg/{name}"), parse(&text));
        }
    }
}

fn msg_files() -> BTreeMap<String, Parsed> {
    let mut out = BTreeMap::new();
    read_msg_dir(
        &PathBuf::from(env!("CARGO_MANIFEST_DIR")).join("msg"),
        "lkmrl_msgs",
        &mut out,
    );
    out
}

/// `upstream/<pkg>/msg/*.msg`.
fn upstream_msg_files() -> BTreeMap<String, Parsed> {
    let root = PathBuf::from(env!("CARGO_MANIFEST_DIR")).join("upstream");
    let mut out = BTreeMap::new();
    for entry in std::fs::read_dir(&root).unwrap() {
        let dir = entry.unwrap().path();
        if dir.join("msg").is_dir() {
            let package = dir.file_name().unwrap().to_str().unwrap().to_string();
            read_msg_dir(&dir.join("msg"), &package, &mut out);
        }
    }
    out
}

/// Top-level keys of a JSON object, in order.
struct KeyOrder(Vec<String>);

impl<'de> serde::Deserialize<'de> for KeyOrder {
    fn deserialize<D: Deserializer<'de>>(d: D) -> Result<Self, D::Error> {
        struct V;
        impl<'de> Visitor<'de> for V {
            type Value = KeyOrder;
            fn expecting(&self, f: &mut fmt::Formatter) -> fmt::Result {
                f.write_str("an object")
            }
            fn visit_map<A: MapAccess<'de>>(self, mut map: A) -> Result<KeyOrder, A::Error> {
                let mut keys = Vec::new();
                while let Some(k) = map.next_key::<String>()? {
                    map.next_value::<IgnoredAny>()?;
                    keys.push(k);
                }
                Ok(KeyOrder(keys))
            }
        }
        d.deserialize_map(V)
    }
}

fn check<T: RosMessage>(files: &BTreeMap<String, Parsed>) {
    let parsed = files
        .get(T::ROS_TYPE)
        .unwrap_or_else(|| panic!("{} has no .msg file", T::ROS_TYPE));
    assert_eq!(
        T::DEFINITION,
        parsed.text,
        "{}: stale DEFINITION",
        T::ROS_TYPE
    );
    let fields: Vec<(String, String)> = T::FIELDS
        .iter()
        .map(|f| (f.ros_type.to_string(), f.name.to_string()))
        .collect();
    assert_eq!(
        fields,
        parsed.fields,
        "{}: FIELDS differ from .msg",
        T::ROS_TYPE
    );
    let constants: Vec<(String, String, String)> = T::CONSTANTS
        .iter()
        .map(|c| {
            (
                c.ros_type.to_string(),
                c.name.to_string(),
                c.value.to_string(),
            )
        })
        .collect();
    assert_eq!(constants, parsed.constants, "{}: constants", T::ROS_TYPE);

    // The real struct: serde's field order is the declaration order.
    let json = serde_json::to_string(&T::default()).unwrap();
    let keys: KeyOrder = serde_json::from_str(&json).unwrap();
    let names: Vec<&str> = parsed.fields.iter().map(|(_, n)| n.as_str()).collect();
    assert_eq!(
        keys.0,
        names,
        "{}: struct fields differ from .msg",
        T::ROS_TYPE
    );
    assert!(T::SCHEMA.starts_with(T::DEFINITION));
}

#[test]
fn generated_types_match_msg_files() {
    let files = msg_files();
    let listed: Vec<&str> = files.keys().map(String::as_str).collect();
    assert_eq!(MESSAGE_TYPES, listed.as_slice(), "set of messages is stale");
    let mut checked = 0;
    macro_rules! check_one {
        ($t:ty) => {
            check::<$t>(&files);
            checked += 1;
        };
    }
    lkmrl_msgs::for_each_message!(check_one);
    assert_eq!(checked, files.len());
}

#[test]
fn upstream_types_match_their_msg_files() {
    let files = upstream_msg_files();
    let listed: Vec<&str> = files.keys().map(String::as_str).collect();
    assert_eq!(
        lkmrl_msgs::UPSTREAM_MESSAGE_TYPES,
        listed.as_slice(),
        "set of upstream messages is stale"
    );
    let mut checked = 0;
    macro_rules! check_one {
        ($t:ty) => {
            check::<$t>(&files);
            checked += 1;
        };
    }
    lkmrl_msgs::for_each_upstream_message!(check_one);
    assert_eq!(checked, files.len());
}

#[test]
fn default_values_and_long_arrays() {
    use lkmrl_msgs::geometry_msgs::{PoseWithCovariance, Quaternion};
    use lkmrl_msgs::{from_cdr, to_cdr};
    // `float64 w 1`: the identity rotation, as rclpy constructs it.
    assert_eq!(Quaternion::default().w, 1.0);
    assert_eq!(Quaternion::default().x, 0.0);
    let mut pose = PoseWithCovariance::default();
    for (i, c) in pose.covariance.iter_mut().enumerate() {
        *c = i as f64;
    }
    pose.pose.position.x = -2.5;
    let bytes = to_cdr(&pose).unwrap();
    // Header, 7 pose doubles, 36 covariance doubles (no length prefix).
    assert_eq!(bytes.len(), 4 + 7 * 8 + 36 * 8);
    assert_eq!(&bytes[4 + 7 * 8..4 + 8 * 8], &0.0f64.to_le_bytes());
    assert_eq!(&bytes[bytes.len() - 8..], &35.0f64.to_le_bytes());
    assert_eq!(from_cdr::<PoseWithCovariance>(&bytes).unwrap(), pose);
    // One double short: an error, not a zero.
    assert!(from_cdr::<PoseWithCovariance>(&bytes[..bytes.len() - 8]).is_err());
}

#[test]
fn rust_types_follow_the_mapping() {
    use lkmrl_msgs::{ControlCommand, PedestrianBelief};
    let ty = |fields: &[lkmrl_msgs::FieldInfo], name: &str| {
        fields.iter().find(|f| f.name == name).unwrap().rust_type
    };
    assert_eq!(ty(ControlCommand::FIELDS, "header"), "Header");
    assert_eq!(ty(ControlCommand::FIELDS, "action"), "i8");
    assert_eq!(
        ty(ControlCommand::FIELDS, "action_probabilities"),
        "[f32; 3]"
    );
    assert_eq!(ty(ControlCommand::FIELDS, "safety_override"), "bool");
    assert_eq!(ty(PedestrianBelief::FIELDS, "hypotheses"), "Vec<String>");
    assert_eq!(ty(PedestrianBelief::FIELDS, "probabilities"), "Vec<f32>");
    assert_eq!(ty(PedestrianBelief::FIELDS, "updates"), "u32");
    // And the compiler agrees (this only compiles with those types).
    let c = ControlCommand::default();
    let _: (i8, [f32; 3], bool, u32) =
        (c.action, c.action_probabilities, c.safety_override, c.step);
    let b = PedestrianBelief::default();
    let _: (Vec<String>, Vec<f32>, f32) = (b.hypotheses, b.probabilities, b.entropy);
}
