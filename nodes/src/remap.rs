//! ROS 2 name remapping (`--ros-args -r FROM:=TO`, as `ros2 run` and
//! `ros2 launch` pass it), for the topics of every node.
//!
//! Semantics of rcl's remapping (design article "Remapping Names"), for topic
//! names: both sides are expanded to fully qualified names against the
//! node's namespace (`name` → `/ns/name`, `/abs` stays, `~/x` →
//! `/ns/node/x`), and a topic whose expanded name equals a rule's expanded
//! FROM takes the rule's expanded TO. The first matching rule wins; a rule
//! prefixed `node:` applies only to the node of that name. `__ns` and
//! `__node` are the node's namespace and name (handled in `cli`).
//!
//! The rules are process-wide, as rcl's global arguments are: set once at
//! start-up ([`set_global`]) and read where topics are created.

use std::sync::OnceLock;

/// A malformed remapping rule or name.
#[derive(Debug, Clone, PartialEq, Eq, thiserror::Error)]
pub enum RemapError {
    /// No `:=`.
    #[error("bad remapping `{0}` (expected FROM:=TO)")]
    Syntax(String),
    /// A side is not a valid ROS name.
    #[error("bad name `{name}` in remapping `{rule}`: {why}")]
    Name {
        rule: String,
        name: String,
        why: &'static str,
    },
}

#[derive(Debug, Clone, PartialEq, Eq)]
struct Rule {
    /// Only for the node of this name (`node:from:=to`).
    node: Option<String>,
    from: String,
    to: String,
}

/// An ordered list of topic remapping rules.
#[derive(Debug, Clone, Default, PartialEq, Eq)]
pub struct Remappings {
    rules: Vec<Rule>,
}

static GLOBAL: OnceLock<Remappings> = OnceLock::new();

/// Makes `rules` the process's remappings; the first call wins (start-up).
pub fn set_global(rules: Remappings) {
    let _ = GLOBAL.set(rules);
}

/// The process's remappings (none before [`set_global`]).
pub fn global() -> &'static Remappings {
    static NONE: Remappings = Remappings { rules: Vec::new() };
    GLOBAL.get().unwrap_or(&NONE)
}

/// Checks a name as rcl does: `/`-separated tokens of letters, digits and
/// `_`, not starting with a digit, no `__`; `~` only as the first token.
fn check_name(name: &str) -> Result<(), &'static str> {
    let body = name.strip_prefix('/').unwrap_or(name);
    let body = match body.strip_prefix('~') {
        Some(rest) if !name.starts_with('/') => {
            if rest.is_empty() {
                return Ok(());
            }
            rest.strip_prefix('/')
                .ok_or("`~` must be followed by `/`")?
        }
        _ => body,
    };
    if body.is_empty() {
        return Err("empty name");
    }
    for token in body.split('/') {
        let mut chars = token.chars();
        match chars.next() {
            None => return Err("empty token (double or trailing `/`)"),
            Some(c) if c.is_ascii_digit() => return Err("a token starts with a digit"),
            Some(c) if !(c.is_ascii_alphabetic() || c == '_') => return Err("bad character"),
            _ => {}
        }
        if !chars.all(|c| c.is_ascii_alphanumeric() || c == '_') {
            return Err("bad character (letters, digits, `_` and `/` only)");
        }
        if token.contains("__") {
            return Err("`__` is reserved");
        }
    }
    Ok(())
}

/// Fully qualified form of `name` for a node `node` in `namespace` (`/` or
/// `/a/b`).
pub fn expand(namespace: &str, node: &str, name: &str) -> String {
    let ns = namespace.trim_end_matches('/');
    if name.starts_with('/') {
        name.to_string()
    } else if let Some(rest) = name.strip_prefix('~') {
        format!("{ns}/{node}{rest}")
    } else {
        format!("{ns}/{name}")
    }
}

impl Remappings {
    /// Parses rules `FROM:=TO` or `NODE:FROM:=TO` (without `__ns`/`__node`).
    pub fn parse<S: AsRef<str>>(rules: &[S]) -> Result<Remappings, RemapError> {
        let mut out = Vec::new();
        for rule in rules {
            let rule = rule.as_ref();
            let (lhs, to) = rule
                .split_once(":=")
                .ok_or_else(|| RemapError::Syntax(rule.to_string()))?;
            let (node, from) = match lhs.split_once(':') {
                Some((node, from)) => (Some(node.to_string()), from),
                None => (None, lhs),
            };
            for name in [from, to] {
                check_name(name).map_err(|why| RemapError::Name {
                    rule: rule.to_string(),
                    name: name.to_string(),
                    why,
                })?;
            }
            out.push(Rule {
                node,
                from: from.to_string(),
                to: to.to_string(),
            });
        }
        Ok(Remappings { rules: out })
    }

    /// No rules.
    pub fn is_empty(&self) -> bool {
        self.rules.is_empty()
    }

    /// The fully qualified name a node `node` in `namespace` uses for topic
    /// `name` after remapping.
    pub fn resolve(&self, namespace: &str, node: &str, name: &str) -> String {
        let full = expand(namespace, node, name);
        self.rules
            .iter()
            .filter(|r| r.node.as_deref().is_none_or(|n| n == node))
            .find(|r| expand(namespace, node, &r.from) == full)
            .map_or(full, |r| expand(namespace, node, &r.to))
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn relative_absolute_and_private_names() {
        let r = Remappings::parse(&[
            "observation:=/vehicle/obs",
            "/diagnostics:=diag",
            "~/transition_event:=/events",
            "policy:control_command:=cmd",
        ])
        .unwrap();
        assert_eq!(
            r.resolve("/lkmrl", "inference", "observation"),
            "/vehicle/obs"
        );
        // `/lkmrl/observation` is the same topic as the relative name.
        assert_eq!(
            r.resolve("/lkmrl", "policy", "/lkmrl/observation"),
            "/vehicle/obs"
        );
        // TO is relative: expanded against the node's namespace.
        assert_eq!(r.resolve("/lkmrl", "policy", "/diagnostics"), "/lkmrl/diag");
        assert_eq!(r.resolve("/", "policy", "/diagnostics"), "/diag");
        assert_eq!(
            r.resolve("/lkmrl", "policy", "/lkmrl/policy/transition_event"),
            "/events"
        );
        // Node-specific rule.
        assert_eq!(
            r.resolve("/lkmrl", "policy", "control_command"),
            "/lkmrl/cmd"
        );
        assert_eq!(
            r.resolve("/lkmrl", "simulator", "control_command"),
            "/lkmrl/control_command"
        );
        // Unmatched names are only expanded.
        assert_eq!(r.resolve("/", "x", "scene"), "/scene");
    }

    #[test]
    fn first_rule_wins() {
        let r = Remappings::parse(&["a:=b", "a:=c"]).unwrap();
        assert_eq!(r.resolve("/n", "x", "a"), "/n/b");
    }

    #[test]
    fn bad_rules_are_refused_with_the_reason() {
        assert_eq!(
            Remappings::parse(&["observation"]).unwrap_err(),
            RemapError::Syntax("observation".into())
        );
        for bad in [
            "a:=", "a:=b//c", "a:=1b", "a:=b-c", "a:=/b/", "a__b:=c", "a:=~x",
        ] {
            let e = Remappings::parse(&[bad]).unwrap_err();
            assert!(matches!(e, RemapError::Name { .. }), "{bad}: {e:?}");
            assert!(e.to_string().contains(bad), "{e}");
        }
        assert!(Remappings::parse(&["~:=/x", "/a/b_c:=d9"]).is_ok());
    }
}
