//! YAML read from bag files (metadata.yaml, `offered_qos_profiles`),
//! checked before serde_yaml sees it. Its parser takes time superlinear in
//! the nesting depth of flow collections (measured with the release
//! `lkmrl-bag info`: `[[[…]]]` 20 000 deep in metadata.yaml took 0.58 s,
//! 100 000 deep 39 s), so a corrupt or hostile file could stall a reader;
//! real rosbag2 YAML nests a handful of levels.

/// Largest YAML text read (metadata.yaml of a bag with thousands of files
/// is well below this).
pub(crate) const MAX_BYTES: u64 = 16 << 20;

/// Deepest nesting of flow collections (`[`, `{`) accepted (serde_yaml's
/// own recursion limit for what it deserializes is 128).
pub(crate) const MAX_DEPTH: usize = 128;

/// Parses `text` after checking its size and nesting; `Err` is the reason.
pub(crate) fn parse<T: serde::de::DeserializeOwned>(text: &str) -> Result<T, String> {
    if text.len() as u64 > MAX_BYTES {
        return Err(format!(
            "{} bytes of YAML, more than the {MAX_BYTES} read",
            text.len()
        ));
    }
    check_depth(text)?;
    serde_yaml::from_str(text).map_err(|e| e.to_string())
}

/// `Err` when flow collections nest deeper than [`MAX_DEPTH`]. Brackets in
/// quoted scalars and comments do not count; a quote counts as opening a
/// scalar only where one can start (after `:`, `-`, `,`, `[`, `{`, a space
/// or at a line's start), so `it's` in a plain scalar is not one.
fn check_depth(text: &str) -> Result<(), String> {
    let b = text.as_bytes();
    let (mut depth, mut i) = (0usize, 0usize);
    let mut prev = b'\n';
    while i < b.len() {
        let c = b[i];
        match c {
            b'[' | b'{' => {
                depth += 1;
                if depth > MAX_DEPTH {
                    return Err(format!(
                        "collections nest deeper than {MAX_DEPTH} levels (at byte {i})"
                    ));
                }
            }
            b']' | b'}' => depth = depth.saturating_sub(1),
            b'#' if prev.is_ascii_whitespace() => {
                while i < b.len() && b[i] != b'\n' {
                    i += 1;
                }
                prev = b'\n';
                continue;
            }
            b'\'' | b'"'
                if matches!(prev, b':' | b'-' | b',' | b'[' | b'{')
                    || prev.is_ascii_whitespace() =>
            {
                i = skip_quoted(b, i);
                prev = c;
                continue;
            }
            _ => {}
        }
        prev = c;
        i += 1;
    }
    Ok(())
}

/// The index after the quoted scalar starting at `b[start]` (`'` doubles
/// itself, `"` escapes with `\`), or the end of the text.
fn skip_quoted(b: &[u8], start: usize) -> usize {
    let q = b[start];
    let mut i = start + 1;
    while i < b.len() {
        match b[i] {
            b'\\' if q == b'"' => i += 2,
            c if c == q => {
                if q == b'\'' && b.get(i + 1) == Some(&b'\'') {
                    i += 2;
                } else {
                    return i + 1;
                }
            }
            _ => i += 1,
        }
    }
    b.len()
}

#[cfg(test)]
mod tests {
    use super::*;

    fn nested(depth: usize) -> String {
        format!("a: {}{}\n", "[".repeat(depth), "]".repeat(depth))
    }

    #[test]
    fn deep_nesting_is_refused_before_parsing() {
        assert!(parse::<serde_yaml::Value>(&nested(100)).is_ok());
        assert!(check_depth(&nested(MAX_DEPTH)).is_ok());
        let e = parse::<serde_yaml::Value>(&nested(MAX_DEPTH + 1)).unwrap_err();
        assert!(e.contains("nest deeper than 128"), "{e}");
        // 100 000 levels: refused at once (serde_yaml alone: 39 s).
        assert!(parse::<serde_yaml::Value>(&nested(100_000)).is_err());
    }

    #[test]
    fn brackets_in_quotes_and_comments_do_not_count() {
        let deep = "[".repeat(200);
        for text in [
            format!("a: '{deep}'\n"),
            format!("a: \"{deep}\\\"\"\n"),
            format!("a: 'it''s {deep}'\n"),
            format!("a: b # {deep}\n"),
            format!("a: it's\nb: '{deep}'\n"),
        ] {
            assert!(check_depth(&text).is_ok(), "{text}");
            assert!(parse::<serde_yaml::Value>(&text).is_ok(), "{text}");
        }
    }

    #[test]
    fn oversized_text_is_refused() {
        let text = "#".repeat(MAX_BYTES as usize + 1);
        assert!(parse::<serde_yaml::Value>(&text)
            .unwrap_err()
            .contains("more than"));
    }
}
