//! CDR bridge for the Python interop tests (tests/test_msgs.py, and
//! tests/test_lifecycle.py for the upstream diagnostic/lifecycle types).
//!
//! Reads one JSON request per line on stdin, writes one JSON answer per line:
//!
//! - `{"op":"schema"}` → `{"types": {ROS_TYPE: {name, dds_type, fields:
//!   [[name, ros_type, rust_type]], constants: [[name, ros_type, value]],
//!   definition, schema}}}`
//! - `{"op":"encode","type":"Observation","msg":{...}}` → `{"hex": "..."}`;
//!   fields missing from `msg` keep their default values.
//! - `{"op":"decode","type":"Observation","hex":"..."}` → `{"msg": {...},
//!   "hex": re-encoded, "debug": "<Rust Debug form>"}` (non-finite floats
//!   are `null` in `msg`; `debug` shows them).
//!
//! Errors are answered as `{"error": "..."}`; the process keeps going.
//!
//! ```sh
//! echo '{"op":"encode","type":"ControlCommand","msg":{"action":-1}}' \
//!   | cargo run -q -p lkmrl-msgs --example cdr_roundtrip
//! ```

use std::io::{BufRead, Write};

use lkmrl_msgs::{from_cdr, to_cdr, RosMessage};
use serde_json::{json, Map, Value};

fn to_hex(bytes: &[u8]) -> String {
    bytes.iter().map(|b| format!("{b:02x}")).collect()
}

fn from_hex(s: &str) -> Result<Vec<u8>, String> {
    let s = s.trim();
    if !s.len().is_multiple_of(2) {
        return Err("odd number of hex digits".into());
    }
    (0..s.len())
        .step_by(2)
        .map(|i| u8::from_str_radix(&s[i..i + 2], 16).map_err(|e| e.to_string()))
        .collect()
}

/// Overlays `patch` onto `base` (objects recursively, everything else replaced).
fn merge(base: &mut Value, patch: &Value) {
    match (base, patch) {
        (Value::Object(b), Value::Object(p)) => {
            for (k, v) in p {
                match b.get_mut(k) {
                    Some(slot) => merge(slot, v),
                    None => {
                        b.insert(k.clone(), v.clone());
                    }
                }
            }
        }
        (b, p) => *b = p.clone(),
    }
}

fn info<T: RosMessage>() -> Value {
    json!({
        "name": T::NAME,
        "dds_type": T::DDS_TYPE,
        "fields": T::FIELDS.iter().map(|f| json!([f.name, f.ros_type, f.rust_type])).collect::<Vec<_>>(),
        "constants": T::CONSTANTS.iter().map(|c| json!([c.name, c.ros_type, c.value])).collect::<Vec<_>>(),
        "definition": T::DEFINITION,
        "schema": T::SCHEMA,
    })
}

fn handle<T: RosMessage>(req: &Value) -> Result<Value, String> {
    match req["op"].as_str() {
        Some("encode") => {
            let mut msg = serde_json::to_value(T::default()).map_err(|e| e.to_string())?;
            merge(&mut msg, &req["msg"]);
            let msg: T = serde_json::from_value(msg).map_err(|e| e.to_string())?;
            Ok(json!({ "hex": to_hex(&to_cdr(&msg).map_err(|e| e.to_string())?) }))
        }
        Some("decode") => {
            let bytes = from_hex(req["hex"].as_str().ok_or("missing hex")?)?;
            let msg: T = from_cdr(&bytes).map_err(|e| e.to_string())?;
            Ok(json!({
                "msg": serde_json::to_value(&msg).map_err(|e| e.to_string())?,
                "hex": to_hex(&to_cdr(&msg).map_err(|e| e.to_string())?),
                "debug": format!("{msg:?}"),
            }))
        }
        other => Err(format!("unknown op {other:?}")),
    }
}

fn answer(line: &str) -> Result<Value, String> {
    let req: Value = serde_json::from_str(line).map_err(|e| format!("bad JSON: {e}"))?;
    if req["op"] == "schema" {
        let mut types = Map::new();
        macro_rules! add {
            ($t:ty) => {
                types.insert(<$t>::ROS_TYPE.to_string(), info::<$t>());
            };
        }
        lkmrl_msgs::for_each_message!(add);
        lkmrl_msgs::for_each_upstream_message!(add);
        return Ok(json!({ "types": types }));
    }
    let ty = req["type"].as_str().ok_or("missing type")?;
    macro_rules! dispatch {
        ($t:ty) => {
            if ty == <$t>::NAME || ty == <$t>::ROS_TYPE {
                return handle::<$t>(&req);
            }
        };
    }
    lkmrl_msgs::for_each_message!(dispatch);
    lkmrl_msgs::for_each_upstream_message!(dispatch);
    Err(format!("unknown type {ty:?}"))
}

fn main() {
    let stdin = std::io::stdin();
    let mut out = std::io::stdout().lock();
    for line in stdin.lock().lines() {
        let line = line.expect("reading stdin");
        if line.trim().is_empty() {
            continue;
        }
        let reply = answer(&line).unwrap_or_else(|e| json!({ "error": e }));
        writeln!(out, "{reply}").expect("writing stdout");
        out.flush().expect("flushing stdout");
    }
}
