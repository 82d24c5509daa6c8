//! Salvages a recording whose writer died (SIGKILL, power loss): the MCAP
//! file has no summary, no footer and no end magic, and may end inside a
//! chunk. The mcap crate's streaming reader, told not to expect the end
//! magic, yields every message up to the first unreadable record; those are
//! rewritten into a complete file and `metadata.yaml` is regenerated.

use crate::error::{BagError, Result};
use crate::mcap_storage::linear_messages;
use crate::metadata::BagMetadata;
use crate::qos::qos_from_yaml_string;
use crate::reader::sniff;
use crate::storage::StorageKind;
use crate::writer::{BagWriter, TopicId, WriterOptions};
use std::collections::HashMap;
use std::path::{Path, PathBuf};

/// What [`recover`] did.
#[derive(Debug, Clone, Default)]
pub struct RecoverReport {
    /// The bag directory written.
    pub output: PathBuf,
    /// Input files read.
    pub inputs: Vec<PathBuf>,
    /// Messages salvaged.
    pub messages: u64,
    /// Per topic: (topic, count).
    pub per_topic: Vec<(String, u64)>,
    /// Messages of channels without a schema, dropped.
    pub dropped_schemaless: u64,
    /// Why reading stopped before the end of a file (one entry per file).
    pub stopped: Vec<String>,
    /// Originals kept (renamed), for an in-place recovery.
    pub backups: Vec<PathBuf>,
}

fn mcap_files_of(dir: &Path) -> Result<Vec<PathBuf>> {
    let yaml = dir.join("metadata.yaml");
    if let Ok(meta) = BagMetadata::read(&yaml) {
        let files: Vec<PathBuf> = meta
            .relative_file_paths
            .iter()
            .filter_map(|r| Path::new(r).file_name().map(|n| dir.join(n)))
            .filter(|p| p.exists())
            .collect();
        if !files.is_empty() {
            return Ok(files);
        }
    }
    let mut files: Vec<PathBuf> = std::fs::read_dir(dir)
        .map_err(|e| BagError::io(dir, "cannot list", e))?
        .filter_map(|e| e.ok().map(|e| e.path()))
        .filter(|p| p.extension().is_some_and(|x| x == "mcap"))
        .collect();
    files.sort();
    if files.is_empty() {
        return Err(BagError::NotABag {
            path: dir.to_path_buf(),
            reason: "no .mcap file to recover in this directory".into(),
        });
    }
    Ok(files)
}

/// Salvages `input` (a bag directory or an `.mcap` file).
///
/// With `output`, writes a new bag directory there. Without it, a directory
/// is repaired in place (originals renamed to `*.damaged` unless
/// `keep_backup` is false) and a bare file is salvaged into
/// `<file stem>.recovered/`.
pub fn recover(
    input: &Path,
    output: Option<&Path>,
    keep_backup: bool,
    opts: &WriterOptions,
    mut progress: impl FnMut(u64),
) -> Result<RecoverReport> {
    let is_dir = input.is_dir();
    let inputs = if is_dir {
        mcap_files_of(input)?
    } else if input.exists() {
        vec![input.to_path_buf()]
    } else {
        return Err(BagError::io(
            input,
            "cannot open",
            std::io::Error::from(std::io::ErrorKind::NotFound),
        ));
    };
    // Only MCAP recordings can be salvaged: refuse anything else before
    // writing (or, in place, renaming) a thing.
    for path in &inputs {
        match sniff(path)? {
            Some(StorageKind::Mcap) => {}
            Some(StorageKind::Sqlite3) => {
                return Err(BagError::other(
                    path,
                    "sqlite3 storage: recover salvages MCAP recordings only (a .db3 file has no footer to lose; open it as it is)",
                ))
            }
            None => {
                return Err(BagError::NotABag {
                    path: path.clone(),
                    reason: "the file does not start with the MCAP magic bytes: nothing to salvage"
                        .into(),
                })
            }
        }
    }
    let in_place = output.is_none() && is_dir;
    let (target, work): (PathBuf, PathBuf) = match output {
        Some(o) => (o.to_path_buf(), o.to_path_buf()),
        None if is_dir => {
            let name = input
                .file_name()
                .map(|n| n.to_string_lossy().into_owned())
                .unwrap_or_else(|| "bag".into());
            let tmp_root = input.join(".lkmrl-recover");
            let _ = std::fs::remove_dir_all(&tmp_root);
            std::fs::create_dir(&tmp_root)
                .map_err(|e| BagError::io(&tmp_root, "cannot create", e))?;
            (input.to_path_buf(), tmp_root.join(name))
        }
        None => {
            let stem = input
                .file_stem()
                .map(|n| n.to_string_lossy().into_owned())
                .unwrap_or_else(|| "bag".into());
            let o = input.with_file_name(format!("{stem}.recovered"));
            (o.clone(), o)
        }
    };

    let mut writer = BagWriter::create(&work, opts)?;
    let mut report = RecoverReport {
        output: target.clone(),
        inputs: inputs.clone(),
        ..Default::default()
    };
    for path in &inputs {
        let mut topics: HashMap<u16, Option<TopicId>> = HashMap::new();
        let salvaged_before = report.messages;
        let stop = linear_messages::<BagError, _>(path, |channel, m, data| {
            let id = match topics.get(&channel.id) {
                Some(id) => *id,
                None => {
                    let id = match &channel.schema {
                        None => None,
                        Some(schema) => {
                            let qos = channel
                                .metadata
                                .get("offered_qos_profiles")
                                .map(|t| qos_from_yaml_string(t).unwrap_or_default())
                                .unwrap_or_default();
                            Some(writer.add_topic(
                                &channel.topic,
                                &schema.name,
                                &String::from_utf8_lossy(&schema.data),
                                &qos,
                            )?)
                        }
                    };
                    topics.insert(channel.id, id);
                    id
                }
            };
            match id {
                Some(id) => {
                    writer.write_raw(id, m.log_time, m.publish_time, data)?;
                    report.messages += 1;
                    if report.messages.is_multiple_of(4096) {
                        progress(report.messages);
                    }
                }
                None => report.dropped_schemaless += 1,
            }
            Ok(())
        })?;
        if let Some(stop) = stop {
            report.stopped.push(format!(
                "{}: stopped after {} messages: {stop}",
                path.display(),
                report.messages - salvaged_before
            ));
        }
    }
    progress(report.messages);
    report.per_topic = writer
        .topic_stats()
        .into_iter()
        .map(|t| (t.name, t.message_count))
        .collect();
    let written_name = writer
        .mcap_path()
        .file_name()
        .map(PathBuf::from)
        .unwrap_or_default();
    writer.finish()?;

    if in_place {
        for path in &inputs {
            if keep_backup {
                let mut backup = path.clone().into_os_string();
                backup.push(".damaged");
                let backup = PathBuf::from(backup);
                std::fs::rename(path, &backup)
                    .map_err(|e| BagError::io(path, "cannot rename to .damaged", e))?;
                report.backups.push(backup);
            } else {
                std::fs::remove_file(path).map_err(|e| BagError::io(path, "cannot remove", e))?;
            }
        }
        for name in [written_name.as_path(), Path::new("metadata.yaml")] {
            let from = work.join(name);
            let to = target.join(name);
            std::fs::rename(&from, &to)
                .map_err(|e| BagError::io(&to, "cannot move into place", e))?;
        }
        let _ = std::fs::remove_dir_all(target.join(".lkmrl-recover"));
    }
    Ok(report)
}
