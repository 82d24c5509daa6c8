//! Generates the Rust message types from `msg/*.msg` (the single source of
//! truth, shared with the ROS 2 interface package in the same folder).
//!
//! Output: `$OUT_DIR/generated.rs`, included by `src/lib.rs`. For each message
//! it emits a serde struct with the fields in .msg order (doc comments taken
//! from the comment lines above each field), the constants as associated
//! consts, and an implementation of `RosMessage` (type names, verbatim
//! definition, full `ros2msg` schema with dependencies, field and constant
//! lists). `std_msgs/Header` and `builtin_interfaces/Time` come from copies of
//! their upstream definitions below, so their Rust types and schema text are
//! generated the same way.
//!
//! The generator only supports what a .msg file of this package needs, and
//! stops the build with a clear message on anything else (default values,
//! wstring, bounded strings, unknown message types, arrays longer than 32).

use std::collections::{BTreeMap, BTreeSet};
use std::fmt::Write as _;
use std::path::Path;
use std::{env, fs};

const PACKAGE: &str = "lkmrl_msgs";

/// Upstream definitions, verbatim from the ROS 2 Kilted packages
/// (`share/<pkg>/msg/`): those our messages depend on (std_msgs 5.5.1,
/// builtin_interfaces 2.3.0), and those the nodes publish besides our own
/// (diagnostic_msgs 5.5.1 for `/diagnostics`, lifecycle_msgs 2.3.0 for the
/// managed-node interface). tests/test_msgs.py and tests/test_lifecycle.py
/// check them against the installed files.
const UPSTREAM: &[(&str, &str, &str)] = &[
    (
        "std_msgs",
        "Header",
        "# Standard metadata for higher-level stamped data types.
# This is generally used to communicate timestamped data
# in a particular coordinate frame.

# Two-integer timestamp that is expressed as seconds and nanoseconds.
builtin_interfaces/Time stamp

# Transform frame with which this data is associated.
string frame_id
",
    ),
    (
        "builtin_interfaces",
        "Time",
        "# This message communicates ROS Time defined here:
# https://design.ros2.org/articles/clock_and_time.html

# The seconds component, valid over all int32 values.
int32 sec

# The nanoseconds component, valid in the range [0, 1e9).
uint32 nanosec
",
    ),
    (
        "diagnostic_msgs",
        "DiagnosticArray",
        "# This message is used to send diagnostic information about the state of the robot.
std_msgs/Header header # for timestamp
DiagnosticStatus[] status # an array of components being reported on
",
    ),
    (
        "diagnostic_msgs",
        "DiagnosticStatus",
        "# This message holds the status of an individual component of the robot.

# Possible levels of operations.
byte OK=0
byte WARN=1
byte ERROR=2
byte STALE=3

# Level of operation enumerated above.
byte level
# A description of the test/component reporting.
string name
# A description of the status.
string message
# A hardware unique string.
string hardware_id
# An array of values associated with the status.
KeyValue[] values

",
    ),
    (
        "diagnostic_msgs",
        "KeyValue",
        "# What to label this value when viewing.
string key
# A value to track over time.
string value
",
    ),
    (
        "lifecycle_msgs",
        "State",
        "# Primary state definitions as depicted in:
# http://design.ros2.org/articles/node_lifecycle.html

# These are the primary states. State changes can only be requested when the
# node is in one of these states.

# Indicates state has not yet been set.
uint8 PRIMARY_STATE_UNKNOWN = 0

# This is the life cycle state the node is in immediately after being
# instantiated.
uint8 PRIMARY_STATE_UNCONFIGURED = 1

# This state represents a node that is not currently performing any processing.
uint8 PRIMARY_STATE_INACTIVE = 2

# This is the main state of the node's life cycle. While in this state, the node
# performs any processing, responds to service requests, reads and processes
# data, produces output, etc.
uint8 PRIMARY_STATE_ACTIVE = 3

# The finalized state is the state in which the node ends immediately before
# being destroyed.
uint8 PRIMARY_STATE_FINALIZED = 4

# Temporary intermediate states. When a transition is requested, the node
# changes its state into one of these states.

# In this transition state the node's onConfigure callback will be called to
# allow the node to load its configuration and conduct any required setup.
uint8 TRANSITION_STATE_CONFIGURING = 10

# In this transition state the node's callback onCleanup will be called to clear
# all state and return the node to a functionally equivalent state as when
# first created.
uint8 TRANSITION_STATE_CLEANINGUP = 11

# In this transition state the callback onShutdown will be executed to do any
# cleanup necessary before destruction.
uint8 TRANSITION_STATE_SHUTTINGDOWN = 12

# In this transition state the callback onActivate will be executed to do any
# final preparations to start executing.
uint8 TRANSITION_STATE_ACTIVATING = 13

# In this transition state the callback onDeactivate will be executed to do any
# cleanup to start executing, and reverse the onActivate changes.
uint8 TRANSITION_STATE_DEACTIVATING = 14

# This transition state is where any error may be cleaned up.
uint8 TRANSITION_STATE_ERRORPROCESSING = 15

# The state id value from the above definitions.
uint8 id

# A text label of the state.
string label
",
    ),
    (
        "lifecycle_msgs",
        "Transition",
        "# Default values for transitions as described in:
# http://design.ros2.org/articles/node_lifecycle.html

# Reserved [0-9], publicly available transitions.
# When a node is in one of these primary states, these transitions can be
# invoked.

# This transition will instantiate the node, but will not run any code beyond
# the constructor.
uint8 TRANSITION_CREATE = 0

# The node's onConfigure callback will be called to allow the node to load its
# configuration and conduct any required setup.
uint8 TRANSITION_CONFIGURE = 1

# The node's callback onCleanup will be called in this transition to allow the
# node to load its configuration and conduct any required setup.
uint8 TRANSITION_CLEANUP = 2

# The node's callback onActivate will be executed to do any final preparations
# to start executing.
uint8 TRANSITION_ACTIVATE = 3

# The node's callback onDeactivate will be executed to do any cleanup to start
# executing, and reverse the onActivate changes.
uint8 TRANSITION_DEACTIVATE = 4

# This signals shutdown during an unconfigured state, the node's callback
# onShutdown will be executed to do any cleanup necessary before destruction.
uint8 TRANSITION_UNCONFIGURED_SHUTDOWN  = 5

# This signals shutdown during an inactive state, the node's callback onShutdown
# will be executed to do any cleanup necessary before destruction.
uint8 TRANSITION_INACTIVE_SHUTDOWN = 6

# This signals shutdown during an active state, the node's callback onShutdown
# will be executed to do any cleanup necessary before destruction.
uint8 TRANSITION_ACTIVE_SHUTDOWN = 7

# This transition will simply cause the deallocation of the node.
uint8 TRANSITION_DESTROY = 8

# Reserved [10-69], private transitions
# These transitions are not publicly available and cannot be invoked by a user.
# The following transitions are implicitly invoked based on the callback
# feedback of the intermediate transition states.
uint8 TRANSITION_ON_CONFIGURE_SUCCESS = 10
uint8 TRANSITION_ON_CONFIGURE_FAILURE = 11
uint8 TRANSITION_ON_CONFIGURE_ERROR = 12

uint8 TRANSITION_ON_CLEANUP_SUCCESS = 20
uint8 TRANSITION_ON_CLEANUP_FAILURE = 21
uint8 TRANSITION_ON_CLEANUP_ERROR = 22

uint8 TRANSITION_ON_ACTIVATE_SUCCESS = 30
uint8 TRANSITION_ON_ACTIVATE_FAILURE = 31
uint8 TRANSITION_ON_ACTIVATE_ERROR = 32

uint8 TRANSITION_ON_DEACTIVATE_SUCCESS = 40
uint8 TRANSITION_ON_DEACTIVATE_FAILURE = 41
uint8 TRANSITION_ON_DEACTIVATE_ERROR = 42

uint8 TRANSITION_ON_SHUTDOWN_SUCCESS = 50
uint8 TRANSITION_ON_SHUTDOWN_FAILURE = 51
uint8 TRANSITION_ON_SHUTDOWN_ERROR = 52

uint8 TRANSITION_ON_ERROR_SUCCESS = 60
uint8 TRANSITION_ON_ERROR_FAILURE = 61
uint8 TRANSITION_ON_ERROR_ERROR = 62

# Reserved [90-99]. Transition callback success values.
# These return values ought to be set as a return value for each callback.
# Depending on which return value, the transition will be executed correctly or
# fallback/error callbacks will be triggered.

# The transition callback successfully performed its required functionality.
uint8 TRANSITION_CALLBACK_SUCCESS = 97

# The transition callback failed to perform its required functionality.
uint8 TRANSITION_CALLBACK_FAILURE = 98

# The transition callback encountered an error that requires special cleanup, if
# possible.
uint8 TRANSITION_CALLBACK_ERROR = 99

##
## Fields
##

# The transition id from above definitions.
uint8 id

# A text label of the transition.
string label
",
    ),
    (
        "lifecycle_msgs",
        "TransitionDescription",
        "# The transition id and label of this description.
Transition transition

# The current state from which this transition transitions.
State start_state

# The desired target state of this transition.
State goal_state
",
    ),
    (
        "lifecycle_msgs",
        "TransitionEvent",
        "# The time point at which this event occurred.
uint64 timestamp

# The id and label of this transition event.
Transition transition

# The starting state from which this event transitioned.
State start_state

# The end state of this transition event.
State goal_state
",
    ),
];

const PRIMITIVES: &[(&str, &str)] = &[
    ("bool", "bool"),
    ("byte", "u8"),
    ("char", "u8"),
    ("float32", "f32"),
    ("float64", "f64"),
    ("int8", "i8"),
    ("uint8", "u8"),
    ("int16", "i16"),
    ("uint16", "u16"),
    ("int32", "i32"),
    ("uint32", "u32"),
    ("int64", "i64"),
    ("uint64", "u64"),
    ("string", "String"),
];

const RUST_KEYWORDS: &[&str] = &[
    "as", "async", "await", "break", "const", "continue", "crate", "dyn", "else", "enum", "extern",
    "false", "fn", "for", "gen", "if", "impl", "in", "let", "loop", "match", "mod", "move", "mut",
    "pub", "ref", "return", "self", "Self", "static", "struct", "super", "trait", "true", "type",
    "unsafe", "use", "where", "while", "abstract", "become", "box", "do", "final", "macro",
    "override", "priv", "try", "typeof", "unsized", "virtual", "yield",
];

#[derive(Debug, Clone)]
enum Array {
    None,
    Fixed(usize),
    Unbounded,
    /// `T[<=N]`: a sequence of at most N elements (the bound is not checked).
    Bounded,
}

#[derive(Debug, Clone)]
enum Base {
    Primitive(&'static str),
    /// (package, name), package resolved.
    Msg(String, String),
}

#[derive(Debug, Clone)]
struct Field {
    name: String,
    /// The type as written in the .msg file (e.g. `std_msgs/Header`, `float32[3]`).
    type_text: String,
    base: Base,
    array: Array,
    doc: Vec<String>,
}

#[derive(Debug, Clone)]
struct Constant {
    name: String,
    ros_type: String,
    value: String,
    doc: Vec<String>,
}

#[derive(Debug, Clone)]
struct Spec {
    package: String,
    name: String,
    text: String,
    doc: Vec<String>,
    fields: Vec<Field>,
    constants: Vec<Constant>,
}

fn fail(file: &str, line_no: usize, msg: &str) -> ! {
    panic!("lkmrl-msgs build.rs: {file}:{line_no}: {msg}");
}

fn is_field_name(s: &str) -> bool {
    let mut chars = s.chars();
    matches!(chars.next(), Some('a'..='z'))
        && chars.all(|c| c.is_ascii_lowercase() || c.is_ascii_digit() || c == '_')
        && !s.ends_with('_')
        && !s.contains("__")
}

fn is_constant_name(s: &str) -> bool {
    let mut chars = s.chars();
    matches!(chars.next(), Some('A'..='Z'))
        && chars.all(|c| c.is_ascii_uppercase() || c.is_ascii_digit() || c == '_')
}

fn is_type_name(s: &str) -> bool {
    let mut chars = s.chars();
    matches!(chars.next(), Some('A'..='Z')) && chars.all(|c| c.is_ascii_alphanumeric())
}

fn primitive(name: &str) -> Option<&'static str> {
    PRIMITIVES.iter().find(|(n, _)| *n == name).map(|(n, _)| *n)
}

fn parse_base(file: &str, line_no: usize, package: &str, text: &str) -> Base {
    if let Some(p) = primitive(text) {
        return Base::Primitive(p);
    }
    if text == "wstring" || text.starts_with("string<=") || text.starts_with("wstring<=") {
        fail(
            file,
            line_no,
            &format!("type `{text}` is not supported by the generator"),
        );
    }
    if text == "time" || text == "duration" || text == "Header" {
        fail(
            file,
            line_no,
            &format!("ROS 1 type `{text}`: use builtin_interfaces/ or std_msgs/"),
        );
    }
    let (pkg, name) = match text.split('/').collect::<Vec<_>>().as_slice() {
        [name] => (package.to_string(), name.to_string()),
        [pkg, name] => (pkg.to_string(), name.to_string()),
        [pkg, "msg", name] => (pkg.to_string(), name.to_string()),
        _ => fail(file, line_no, &format!("cannot parse type `{text}`")),
    };
    if !is_type_name(&name) {
        fail(file, line_no, &format!("bad message type name `{text}`"));
    }
    Base::Msg(pkg, name)
}

fn parse_array(file: &str, line_no: usize, suffix: &str) -> Array {
    // suffix is what was inside the brackets.
    if suffix.is_empty() {
        return Array::Unbounded;
    }
    if let Some(n) = suffix.strip_prefix("<=") {
        return match n.parse::<usize>() {
            Ok(_) => Array::Bounded,
            Err(_) => fail(file, line_no, &format!("bad array bound `[{suffix}]`")),
        };
    }
    match suffix.parse::<usize>() {
        Ok(n) if (1..=32).contains(&n) => Array::Fixed(n),
        Ok(n) => fail(
            file,
            line_no,
            &format!("fixed array of {n}: serde supports 1..=32 elements"),
        ),
        Err(_) => fail(file, line_no, &format!("bad array size `[{suffix}]`")),
    }
}

fn parse_msg(file: &str, package: &str, name: &str, text: &str) -> Spec {
    let mut spec = Spec {
        package: package.to_string(),
        name: name.to_string(),
        text: text.to_string(),
        doc: Vec::new(),
        fields: Vec::new(),
        constants: Vec::new(),
    };
    let mut pending: Vec<String> = Vec::new();
    // The first comment block (until the first blank line or declaration)
    // documents the message itself.
    let mut in_leading_block = true;
    for (i, raw) in text.lines().enumerate() {
        let line_no = i + 1;
        let trimmed = raw.trim();
        if trimmed.is_empty() {
            if in_leading_block && !pending.is_empty() {
                spec.doc = std::mem::take(&mut pending);
                in_leading_block = false;
            }
            pending.clear();
            continue;
        }
        if let Some(comment) = trimmed.strip_prefix('#') {
            pending.push(comment.strip_prefix(' ').unwrap_or(comment).to_string());
            continue;
        }
        in_leading_block = false;
        let code = match trimmed.find('#') {
            Some(pos) => trimmed[..pos].trim(),
            None => trimmed,
        };
        let (type_text, rest) = match code.split_once(char::is_whitespace) {
            Some((t, r)) => (t, r.trim()),
            None => fail(file, line_no, "expected `TYPE NAME`"),
        };
        let (base_text, array) = match type_text.find('[') {
            Some(pos) => {
                let Some(inner) = type_text[pos + 1..].strip_suffix(']') else {
                    fail(file, line_no, &format!("bad array type `{type_text}`"));
                };
                (&type_text[..pos], parse_array(file, line_no, inner))
            }
            None => (type_text, Array::None),
        };
        let base = parse_base(file, line_no, package, base_text);
        let doc = std::mem::take(&mut pending);
        if let Some((cname, value)) = rest.split_once('=') {
            let cname = cname.trim();
            let value = value.trim();
            let Base::Primitive(p) = base else {
                fail(file, line_no, "constants must have a primitive type");
            };
            if !matches!(array, Array::None) || p == "string" {
                fail(
                    file,
                    line_no,
                    "only numeric and bool constants are supported",
                );
            }
            if !is_constant_name(cname) {
                fail(
                    file,
                    line_no,
                    &format!("bad constant name `{cname}` (UPPER_CASE)"),
                );
            }
            spec.constants.push(Constant {
                name: cname.to_string(),
                ros_type: p.to_string(),
                value: value.to_string(),
                doc,
            });
            continue;
        }
        let mut tokens = rest.split_whitespace();
        let fname = tokens.next().unwrap_or_default();
        if tokens.next().is_some() {
            fail(
                file,
                line_no,
                "default values are not supported by the generator",
            );
        }
        if !is_field_name(fname) {
            fail(
                file,
                line_no,
                &format!("bad field name `{fname}` (lower_snake_case)"),
            );
        }
        if spec.fields.iter().any(|f| f.name == fname) {
            fail(file, line_no, &format!("duplicate field `{fname}`"));
        }
        spec.fields.push(Field {
            name: fname.to_string(),
            type_text: type_text.to_string(),
            base,
            array,
            doc,
        });
    }
    spec
}

fn rust_base(base: &Base, specs: &BTreeMap<(String, String), Spec>) -> String {
    match base {
        Base::Primitive(p) => PRIMITIVES
            .iter()
            .find(|(n, _)| n == p)
            .map(|(_, r)| r.to_string())
            .unwrap(),
        Base::Msg(pkg, name) => {
            if !specs.contains_key(&(pkg.clone(), name.clone())) {
                panic!(
                    "lkmrl-msgs build.rs: unknown message type `{pkg}/{name}`: \
                     add its definition to UPSTREAM in build.rs"
                );
            }
            name.clone()
        }
    }
}

fn rust_type(field: &Field, specs: &BTreeMap<(String, String), Spec>) -> String {
    let base = rust_base(&field.base, specs);
    match field.array {
        Array::None => base,
        Array::Fixed(n) => format!("[{base}; {n}]"),
        Array::Unbounded | Array::Bounded => format!("Vec<{base}>"),
    }
}

fn rust_const(c: &Constant, file: &str) -> (String, String) {
    let rust_ty = PRIMITIVES
        .iter()
        .find(|(n, _)| *n == c.ros_type)
        .map(|(_, r)| r.to_string())
        .unwrap();
    let value = match c.ros_type.as_str() {
        "bool" => match c.value.as_str() {
            "true" | "True" | "1" => "true".to_string(),
            "false" | "False" | "0" => "false".to_string(),
            v => fail(file, 0, &format!("bad bool constant `{v}`")),
        },
        "float32" | "float64" => {
            let v: f64 = c
                .value
                .parse()
                .unwrap_or_else(|_| fail(file, 0, &format!("bad float `{}`", c.value)));
            format!("{v:?}_{rust_ty}")
        }
        _ => {
            let v: i128 = c
                .value
                .parse()
                .unwrap_or_else(|_| fail(file, 0, &format!("bad integer `{}`", c.value)));
            // The Rust compiler rejects out-of-range literals for the type.
            format!("{v}_{rust_ty}")
        }
    };
    (rust_ty, value)
}

/// Dependencies of a spec as rosbag2 names them (`pkg/Name` as written in the
/// field type, resolved to the package), sorted like rosbag2's std::set.
fn dependencies(spec: &Spec) -> BTreeSet<(String, String)> {
    spec.fields
        .iter()
        .filter_map(|f| match &f.base {
            Base::Msg(p, n) => Some((p.clone(), n.clone())),
            Base::Primitive(_) => None,
        })
        .collect()
}

/// Full `ros2msg` text as rosbag2's LocalMessageDefinitionSource builds it:
/// the definition, then depth-first per new dependency a newline, a line of 80
/// `=`, `MSG: pkg/Name` and that dependency's text.
fn schema(spec: &Spec, specs: &BTreeMap<(String, String), Spec>) -> String {
    fn append(
        spec: &Spec,
        specs: &BTreeMap<(String, String), Spec>,
        seen: &mut BTreeSet<(String, String)>,
    ) -> String {
        let mut out = spec.text.clone();
        for dep in dependencies(spec) {
            if seen.insert(dep.clone()) {
                let dep_spec = &specs[&dep];
                out.push('\n');
                out.push_str(&"=".repeat(80));
                out.push('\n');
                let _ = writeln!(out, "MSG: {}/{}", dep.0, dep.1);
                out.push_str(&append(dep_spec, specs, seen));
            }
        }
        out
    }
    append(spec, specs, &mut BTreeSet::new())
}

fn doc_lines(out: &mut String, indent: &str, doc: &[String]) {
    for line in doc {
        if line.is_empty() {
            let _ = writeln!(out, "{indent}///");
        } else {
            // Keep rustdoc from reading .msg text as markdown code spans, and
            // make bare URLs links.
            let line = line
                .replace('`', "'")
                .split(' ')
                .map(|w| {
                    if w.starts_with("http://") || w.starts_with("https://") {
                        format!("<{w}>")
                    } else {
                        w.to_string()
                    }
                })
                .collect::<Vec<_>>()
                .join(" ");
            let _ = writeln!(out, "{indent}/// {line}");
        }
    }
}

fn generate(spec: &Spec, specs: &BTreeMap<(String, String), Spec>, file: &str) -> String {
    let mut out = String::new();
    let ros_type = format!("{}/msg/{}", spec.package, spec.name);
    let _ = writeln!(out, "/// `{ros_type}` (generated from `{file}`).");
    if !spec.doc.is_empty() {
        let _ = writeln!(out, "///");
        doc_lines(&mut out, "", &spec.doc);
    }
    let _ = writeln!(
        out,
        "#[derive(Debug, Clone, Default, PartialEq, serde::Serialize, serde::Deserialize)]"
    );
    let _ = writeln!(out, "pub struct {} {{", spec.name);
    for f in &spec.fields {
        if f.doc.is_empty() {
            let _ = writeln!(out, "    /// `{} {}`", f.type_text, f.name);
        } else {
            doc_lines(&mut out, "    ", &f.doc);
        }
        let ident = if RUST_KEYWORDS.contains(&f.name.as_str()) {
            format!("r#{}", f.name)
        } else {
            f.name.clone()
        };
        let _ = writeln!(out, "    pub {ident}: {},", rust_type(f, specs));
    }
    let _ = writeln!(out, "}}\n");

    if !spec.constants.is_empty() {
        let _ = writeln!(out, "impl {} {{", spec.name);
        for c in &spec.constants {
            doc_lines(&mut out, "    ", &c.doc);
            let _ = writeln!(out, "    /// `{} {}={}`", c.ros_type, c.name, c.value);
            let (ty, value) = rust_const(c, file);
            let _ = writeln!(out, "    pub const {}: {ty} = {value};", c.name);
        }
        let _ = writeln!(out, "}}\n");
    }

    let _ = writeln!(out, "impl crate::RosMessage for {} {{", spec.name);
    let _ = writeln!(out, "    const PACKAGE: &'static str = {:?};", spec.package);
    let _ = writeln!(out, "    const NAME: &'static str = {:?};", spec.name);
    let _ = writeln!(out, "    const ROS_TYPE: &'static str = {ros_type:?};");
    let _ = writeln!(
        out,
        "    const DDS_TYPE: &'static str = {:?};",
        format!("{}::msg::dds_::{}_", spec.package, spec.name)
    );
    let _ = writeln!(out, "    const DEFINITION: &'static str = {:?};", spec.text);
    let _ = writeln!(
        out,
        "    const SCHEMA: &'static str = {:?};",
        schema(spec, specs)
    );
    let _ = writeln!(out, "    const FIELDS: &'static [crate::FieldInfo] = &[");
    for f in &spec.fields {
        let _ = writeln!(
            out,
            "        crate::FieldInfo {{ name: {:?}, ros_type: {:?}, rust_type: {:?} }},",
            f.name,
            f.type_text,
            rust_type(f, specs)
        );
    }
    let _ = writeln!(out, "    ];");
    let _ = writeln!(
        out,
        "    const CONSTANTS: &'static [crate::ConstantInfo] = &["
    );
    for c in &spec.constants {
        let _ = writeln!(
            out,
            "        crate::ConstantInfo {{ name: {:?}, ros_type: {:?}, value: {:?} }},",
            c.name, c.ros_type, c.value
        );
    }
    let _ = writeln!(out, "    ];");
    let _ = writeln!(out, "}}\n");
    let _ = writeln!(out, "#[cfg(feature = \"ros2-client\")]");
    let _ = writeln!(out, "impl ros2_client::Message for {} {{}}\n", spec.name);
    out
}

fn main() {
    let manifest_dir = env::var("CARGO_MANIFEST_DIR").unwrap();
    let msg_dir = Path::new(&manifest_dir).join("msg");
    println!("cargo:rerun-if-changed=build.rs");
    println!("cargo:rerun-if-changed=msg");

    let mut specs: BTreeMap<(String, String), Spec> = BTreeMap::new();
    let mut files: BTreeMap<(String, String), String> = BTreeMap::new();
    for (pkg, name, text) in UPSTREAM {
        let file = format!("{pkg}/msg/{name}.msg");
        specs.insert(
            (pkg.to_string(), name.to_string()),
            parse_msg(&file, pkg, name, text),
        );
        files.insert((pkg.to_string(), name.to_string()), file);
    }

    let mut own: Vec<String> = Vec::new();
    let mut entries: Vec<_> = fs::read_dir(&msg_dir)
        .unwrap_or_else(|e| panic!("lkmrl-msgs build.rs: reading {}: {e}", msg_dir.display()))
        .map(|e| e.unwrap().path())
        .filter(|p| p.extension().is_some_and(|x| x == "msg"))
        .collect();
    entries.sort();
    for path in entries {
        println!("cargo:rerun-if-changed={}", path.display());
        let name = path.file_stem().unwrap().to_str().unwrap().to_string();
        let file = format!("msg/{name}.msg");
        if !is_type_name(&name) {
            panic!("lkmrl-msgs build.rs: {file}: message names are CamelCase");
        }
        let text = fs::read_to_string(&path).unwrap();
        specs.insert(
            (PACKAGE.to_string(), name.clone()),
            parse_msg(&file, PACKAGE, &name, &text),
        );
        files.insert((PACKAGE.to_string(), name.clone()), file);
        own.push(name);
    }
    if own.is_empty() {
        panic!(
            "lkmrl-msgs build.rs: no .msg files in {}",
            msg_dir.display()
        );
    }

    let mut out =
        String::from("// @generated by msgs/build.rs from msgs/msg/*.msg. Do not edit.\n\n");
    for (key, spec) in &specs {
        out.push_str(&generate(spec, &specs, &files[key]));
    }
    let _ = writeln!(
        out,
        "/// ROS type names of the messages of this package, in file-name order."
    );
    let _ = writeln!(out, "pub const MESSAGE_TYPES: &[&str] = &[");
    for name in &own {
        let _ = writeln!(out, "    \"{PACKAGE}/msg/{name}\",");
    }
    let _ = writeln!(out, "];\n");
    let _ = writeln!(
        out,
        "/// Calls `$m!(Type)` for each message of this package (file-name order)."
    );
    let _ = writeln!(out, "#[macro_export]");
    let _ = writeln!(out, "macro_rules! for_each_message {{");
    let _ = writeln!(out, "    ($m:ident) => {{");
    for name in &own {
        let _ = writeln!(out, "        $m!($crate::{name});");
    }
    let _ = writeln!(out, "    }};");
    let _ = writeln!(out, "}}\n");
    let _ = writeln!(
        out,
        "/// Calls `$m!(Type)` for each upstream message with a Rust type here \
         (`std_msgs/Header`, `diagnostic_msgs/DiagnosticArray`, ...)."
    );
    let _ = writeln!(out, "#[macro_export]");
    let _ = writeln!(out, "macro_rules! for_each_upstream_message {{");
    let _ = writeln!(out, "    ($m:ident) => {{");
    for (_, name, _) in UPSTREAM {
        let _ = writeln!(out, "        $m!($crate::{name});");
    }
    let _ = writeln!(out, "    }};");
    let _ = writeln!(out, "}}");

    let out_path = Path::new(&env::var("OUT_DIR").unwrap()).join("generated.rs");
    fs::write(&out_path, out).unwrap();
}
