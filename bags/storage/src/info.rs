//! `lkmrl-bag info`: the summary `ros2 bag info` prints.

use crate::reader::BagReader;
use std::fmt::Write as _;

/// Civil date (UTC) of a Unix time in seconds: (year, month, day, h, m, s).
fn civil(secs: i64) -> (i64, u32, u32, u32, u32, u32) {
    let days = secs.div_euclid(86_400);
    let rem = secs.rem_euclid(86_400);
    // Howard Hinnant's days-from-civil inverse.
    let z = days + 719_468;
    let era = z.div_euclid(146_097);
    let doe = z - era * 146_097;
    let yoe = (doe - doe / 1460 + doe / 36_524 - doe / 146_096) / 365;
    let y = yoe + era * 400;
    let doy = doe - (365 * yoe + yoe / 4 - yoe / 100);
    let mp = (5 * doy + 2) / 153;
    let d = (doy - (153 * mp + 2) / 5 + 1) as u32;
    let m = if mp < 10 { mp + 3 } else { mp - 9 } as u32;
    let y = if m <= 2 { y + 1 } else { y };
    (
        y,
        m,
        d,
        (rem / 3600) as u32,
        ((rem % 3600) / 60) as u32,
        (rem % 60) as u32,
    )
}

/// `Dec 13 2026 08:52:58.123456789 (1765615978.123456789)` (UTC).
pub fn format_time(ns: u64) -> String {
    const MONTHS: [&str; 12] = [
        "Jan", "Feb", "Mar", "Apr", "May", "Jun", "Jul", "Aug", "Sep", "Oct", "Nov", "Dec",
    ];
    let secs = (ns / 1_000_000_000) as i64;
    let frac = ns % 1_000_000_000;
    let (y, mo, d, h, mi, s) = civil(secs);
    format!(
        "{} {d:02} {y} {h:02}:{mi:02}:{s:02}.{frac:09} ({secs}.{frac:09})",
        MONTHS[(mo - 1) as usize]
    )
}

/// `lkmrl_YYYY_MM_DD-HH_MM_SS` (UTC) for a time in ns since the epoch.
pub fn bag_name_for(ns: u64) -> String {
    let (y, mo, d, h, mi, s) = civil((ns / 1_000_000_000) as i64);
    format!("lkmrl_{y:04}_{mo:02}_{d:02}-{h:02}_{mi:02}_{s:02}")
}

fn human_size(bytes: u64) -> String {
    let units = ["B", "KiB", "MiB", "GiB", "TiB"];
    let mut v = bytes as f64;
    let mut u = 0;
    while v >= 1024.0 && u + 1 < units.len() {
        v /= 1024.0;
        u += 1;
    }
    if u == 0 {
        format!("{bytes} B")
    } else {
        format!("{v:.1} {}", units[u])
    }
}

/// The text `lkmrl-bag info` prints.
pub fn info_text(bag: &BagReader, verbose: bool) -> String {
    let mut out = String::new();
    let files = bag.files();
    let names: Vec<String> = files
        .iter()
        .map(|(p, _)| {
            p.file_name()
                .map(|n| n.to_string_lossy().into_owned())
                .unwrap_or_default()
        })
        .collect();
    let size: u64 = files.iter().map(|(_, s)| s).sum();
    let _ = writeln!(
        out,
        "Files:             {}",
        names.join("\n                   ")
    );
    let _ = writeln!(out, "Bag size:          {}", human_size(size));
    let _ = writeln!(out, "Storage id:        {}", bag.storage().identifier());
    if let Some(d) = bag.ros_distro() {
        let _ = writeln!(out, "ROS Distro:        {d}");
    }
    match bag.time_range() {
        Some((s, e)) => {
            let dur = e.saturating_sub(s);
            let _ = writeln!(
                out,
                "Duration:          {}.{:09}s",
                dur / 1_000_000_000,
                dur % 1_000_000_000
            );
            let _ = writeln!(out, "Start:             {}", format_time(s));
            let _ = writeln!(out, "End:               {}", format_time(e));
        }
        None => {
            let _ = writeln!(out, "Duration:          0.000000000s");
        }
    }
    let _ = writeln!(out, "Messages:          {}", bag.message_count());
    let mut first = true;
    for c in bag.connections() {
        let label = if first {
            "Topic information: "
        } else {
            "                   "
        };
        first = false;
        let _ = writeln!(
            out,
            "{label}Topic: {} | Type: {} | Count: {} | Serialization Format: {}",
            c.topic, c.type_name, c.message_count, c.serialization_format
        );
        if verbose {
            for q in &c.offered_qos_profiles {
                let _ = writeln!(
                    out,
                    "                     QoS: {} / {} / {} depth {}",
                    q.reliability.as_str(),
                    q.durability.as_str(),
                    q.history.as_str(),
                    q.depth
                );
            }
            let schema = match &c.schema {
                Some(s) => format!("{} ({} bytes)", s.encoding, s.text.len()),
                None => "none".into(),
            };
            let _ = writeln!(out, "                     Schema: {schema}");
        }
    }
    if bag.connections().is_empty() {
        let _ = writeln!(out, "Topic information: ");
    }
    out
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn dates() {
        assert!(format_time(0).starts_with("Jan 01 1970 00:00:00"));
        assert!(format_time(1_765_615_978_000_000_000).starts_with("Dec 13 2025 08:52:58"));
        assert!(format_time(951_782_400_000_000_000).starts_with("Feb 29 2000"));
    }
}
