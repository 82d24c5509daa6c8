//! Generates the Rust message types from `msg/*.msg` (the single source of
//! truth, shared with the ROS 2 interface package in the same folder).
//!
//! Output: `$OUT_DIR/generated.rs`, included by `src/lib.rs`. For each message
//! it emits a serde struct with the fields in .msg order (doc comments taken
//! from the comment lines above each field), the constants as associated
//! consts, and an implementation of `RosMessage` (type names, verbatim
//! definition, full `ros2msg` schema with dependencies, field and constant
//! lists). The upstream messages (`std_msgs/Header`, `nav_msgs/Odometry`, ...)
//! come from verbatim copies of their definitions in `upstream/<pkg>/msg/`
//! and are generated the same way, one module per package.
//!
//! The generator only supports what these .msg files need, and stops the
//! build with a clear message on anything else (string or array default
//! values, wstring, bounded strings, unknown message types). Fixed arrays
//! longer than 32 (serde's limit, e.g. a `float64[36]` covariance) go through
//! `crate::big_array`.

use std::collections::{BTreeMap, BTreeSet};
use std::fmt::Write as _;
use std::path::Path;
use std::{env, fs};

const PACKAGE: &str = "lkmrl_msgs";

/// Verbatim copies of the upstream definitions (`upstream/<pkg>/msg/*.msg`,
/// versions and sources in `upstream/README.md`): the messages ours depend
/// on, those the nodes publish besides our own (`/diagnostics`, the
/// managed-node interface) and the standard messages a vehicle stack speaks
/// (odometry, object lists, control commands, markers). Each package becomes
/// a module of the crate (`lkmrl_msgs::geometry_msgs::Pose`).
const UPSTREAM_DIR: &str = "upstream";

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
    /// Default value as written in the .msg file (numeric or bool only).
    default: Option<String>,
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
        Ok(n) if n >= 1 => Array::Fixed(n),
        _ => fail(file, line_no, &format!("bad array size `[{suffix}]`")),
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
        let default = tokens.next().map(str::to_string);
        if tokens.next().is_some() {
            fail(file, line_no, "expected `TYPE NAME [DEFAULT]`");
        }
        if default.is_some()
            && (!matches!(array, Array::None)
                || !matches!(base, Base::Primitive(p) if p != "string"))
        {
            fail(
                file,
                line_no,
                "only numeric and bool default values are supported by the generator",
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
            default,
            doc,
        });
    }
    spec
}

/// Rust path of a message type: ours at the crate root, upstream ones in the
/// module of their package.
fn rust_path(pkg: &str, name: &str) -> String {
    if pkg == PACKAGE {
        format!("crate::{name}")
    } else {
        format!("crate::{pkg}::{name}")
    }
}

/// The Rust type of a field; `path` gives message types their full path (for
/// the generated code), else their bare name (for `FieldInfo`).
fn rust_type(field: &Field, specs: &BTreeMap<(String, String), Spec>, path: bool) -> String {
    let base = match &field.base {
        Base::Primitive(p) => primitive_rust(p).to_string(),
        Base::Msg(pkg, name) => {
            if !specs.contains_key(&(pkg.clone(), name.clone())) {
                panic!(
                    "lkmrl-msgs build.rs: unknown message type `{pkg}/{name}`: \
                     add its definition to upstream/{pkg}/msg/{name}.msg"
                );
            }
            if path {
                rust_path(pkg, name)
            } else {
                name.clone()
            }
        }
    };
    match field.array {
        Array::None => base,
        Array::Fixed(n) => format!("[{base}; {n}]"),
        Array::Unbounded | Array::Bounded => format!("Vec<{base}>"),
    }
}

fn primitive_rust(ros: &str) -> &'static str {
    PRIMITIVES
        .iter()
        .find(|(n, _)| *n == ros)
        .map(|(_, r)| *r)
        .unwrap()
}

/// serde implements arrays of at most 32 elements (and `Default` too).
fn is_big_array(field: &Field) -> bool {
    matches!(field.array, Array::Fixed(n) if n > 32)
}

/// A Rust literal of `ros_type` for the value written in a .msg file.
fn rust_literal(ros_type: &str, value: &str, file: &str) -> String {
    let rust_ty = primitive_rust(ros_type);
    match ros_type {
        "bool" => match value {
            "true" | "True" | "1" => "true".to_string(),
            "false" | "False" | "0" => "false".to_string(),
            v => fail(file, 0, &format!("bad bool value `{v}`")),
        },
        "float32" | "float64" => {
            let v: f64 = value
                .parse()
                .unwrap_or_else(|_| fail(file, 0, &format!("bad float `{value}`")));
            format!("{v:?}_{rust_ty}")
        }
        _ => {
            let v: i128 = value
                .parse()
                .unwrap_or_else(|_| fail(file, 0, &format!("bad integer `{value}`")));
            // The Rust compiler rejects out-of-range literals for the type.
            format!("{v}_{rust_ty}")
        }
    }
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
    // Default values and big arrays need a hand-made `Default`.
    let manual_default = spec
        .fields
        .iter()
        .any(|f| f.default.is_some() || is_big_array(f));
    let _ = writeln!(
        out,
        "#[derive(Debug, Clone, {}PartialEq, serde::Serialize, serde::Deserialize)]",
        if manual_default { "" } else { "Default, " }
    );
    let _ = writeln!(out, "pub struct {} {{", spec.name);
    for f in &spec.fields {
        if f.doc.is_empty() {
            let _ = writeln!(out, "    /// `{} {}`", f.type_text, f.name);
        } else {
            doc_lines(&mut out, "    ", &f.doc);
        }
        if is_big_array(f) {
            let _ = writeln!(out, "    #[serde(with = \"crate::big_array\")]");
        }
        let _ = writeln!(
            out,
            "    pub {}: {},",
            rust_ident(&f.name),
            rust_type(f, specs, true)
        );
    }
    let _ = writeln!(out, "}}\n");

    if manual_default {
        let _ = writeln!(out, "impl Default for {} {{", spec.name);
        let _ = writeln!(out, "    fn default() -> Self {{");
        let _ = writeln!(out, "        Self {{");
        for f in &spec.fields {
            let value = match (&f.default, &f.base) {
                (Some(v), Base::Primitive(p)) => rust_literal(p, v, file),
                _ if is_big_array(f) => "std::array::from_fn(|_| Default::default())".to_string(),
                _ => "Default::default()".to_string(),
            };
            let _ = writeln!(out, "            {}: {value},", rust_ident(&f.name));
        }
        let _ = writeln!(out, "        }}\n    }}\n}}\n");
    }

    if !spec.constants.is_empty() {
        let _ = writeln!(out, "impl {} {{", spec.name);
        for c in &spec.constants {
            doc_lines(&mut out, "    ", &c.doc);
            let _ = writeln!(out, "    /// `{} {}={}`", c.ros_type, c.name, c.value);
            let ty = primitive_rust(&c.ros_type);
            let value = rust_literal(&c.ros_type, &c.value, file);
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
            rust_type(f, specs, false)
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

fn rust_ident(name: &str) -> String {
    if RUST_KEYWORDS.contains(&name) {
        format!("r#{name}")
    } else {
        name.to_string()
    }
}

/// `.msg` files of a folder, sorted by name: (message name, path).
fn msg_files(dir: &Path) -> Vec<(String, std::path::PathBuf)> {
    let mut entries: Vec<_> = fs::read_dir(dir)
        .unwrap_or_else(|e| panic!("lkmrl-msgs build.rs: reading {}: {e}", dir.display()))
        .map(|e| e.unwrap().path())
        .filter(|p| p.extension().is_some_and(|x| x == "msg"))
        .map(|p| (p.file_stem().unwrap().to_str().unwrap().to_string(), p))
        .collect();
    entries.sort();
    for (name, path) in &entries {
        println!("cargo:rerun-if-changed={}", path.display());
        if !is_type_name(name) {
            panic!(
                "lkmrl-msgs build.rs: {}: message names are CamelCase",
                path.display()
            );
        }
    }
    entries
}

fn main() {
    let manifest_dir = env::var("CARGO_MANIFEST_DIR").unwrap();
    let msg_dir = Path::new(&manifest_dir).join("msg");
    let upstream_dir = Path::new(&manifest_dir).join(UPSTREAM_DIR);
    println!("cargo:rerun-if-changed=build.rs");
    println!("cargo:rerun-if-changed=msg");
    println!("cargo:rerun-if-changed={UPSTREAM_DIR}");

    let mut specs: BTreeMap<(String, String), Spec> = BTreeMap::new();
    let mut files: BTreeMap<(String, String), String> = BTreeMap::new();
    let mut packages: Vec<String> = fs::read_dir(&upstream_dir)
        .unwrap_or_else(|e| {
            panic!(
                "lkmrl-msgs build.rs: reading {}: {e}",
                upstream_dir.display()
            )
        })
        .map(|e| e.unwrap().path())
        .filter(|p| p.join("msg").is_dir())
        .map(|p| p.file_name().unwrap().to_str().unwrap().to_string())
        .collect();
    packages.sort();
    for pkg in &packages {
        println!("cargo:rerun-if-changed={UPSTREAM_DIR}/{pkg}/msg");
        for (name, path) in msg_files(&upstream_dir.join(pkg).join("msg")) {
            let file = format!("{UPSTREAM_DIR}/{pkg}/msg/{name}.msg");
            let text = fs::read_to_string(&path).unwrap();
            specs.insert(
                (pkg.clone(), name.clone()),
                parse_msg(&file, pkg, &name, &text),
            );
            files.insert((pkg.clone(), name), file);
        }
    }

    let mut own: Vec<String> = Vec::new();
    for (name, path) in msg_files(&msg_dir) {
        let file = format!("msg/{name}.msg");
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

    let mut out = String::from(
        "// @generated by msgs/build.rs from msgs/msg/*.msg and msgs/upstream/. Do not edit.\n\n",
    );
    for name in &own {
        let key = (PACKAGE.to_string(), name.clone());
        out.push_str(&generate(&specs[&key], &specs, &files[&key]));
    }
    for pkg in &packages {
        let _ = writeln!(
            out,
            "/// Messages of the upstream ROS 2 package `{pkg}` (verbatim definitions in \
             `msgs/{UPSTREAM_DIR}/{pkg}/msg/`)."
        );
        let _ = writeln!(out, "pub mod {pkg} {{");
        for ((p, _), spec) in specs.range((pkg.clone(), String::new())..) {
            if p != pkg {
                break;
            }
            out.push_str(&generate(
                spec,
                &specs,
                &files[&(p.clone(), spec.name.clone())],
            ));
        }
        let _ = writeln!(out, "}}\n");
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
        "/// ROS type names of the upstream messages with a Rust type here, by package."
    );
    let _ = writeln!(out, "pub const UPSTREAM_MESSAGE_TYPES: &[&str] = &[");
    for (pkg, name) in specs.keys().filter(|(p, _)| p != PACKAGE) {
        let _ = writeln!(out, "    \"{pkg}/msg/{name}\",");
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
         (`std_msgs/Header`, `nav_msgs/Odometry`, ...)."
    );
    let _ = writeln!(out, "#[macro_export]");
    let _ = writeln!(out, "macro_rules! for_each_upstream_message {{");
    let _ = writeln!(out, "    ($m:ident) => {{");
    for (pkg, name) in specs.keys().filter(|(p, _)| p != PACKAGE) {
        let _ = writeln!(out, "        $m!($crate::{pkg}::{name});");
    }
    let _ = writeln!(out, "    }};");
    let _ = writeln!(out, "}}");

    let out_path = Path::new(&env::var("OUT_DIR").unwrap()).join("generated.rs");
    fs::write(&out_path, out).unwrap();
}
