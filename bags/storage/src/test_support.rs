//! Bags for tests (feature `test-support`): this library writes only MCAP,
//! but it reads rosbag2's sqlite3 storage too, so the tests (this crate's
//! and the tool's fuzz test) need sqlite3 bags made from known content.

use crate::error::{BagError, Result};
use crate::metadata::{BagMetadata, TopicStats};
use crate::qos::qos_to_yaml_string;
use crate::reader::BagReader;
use std::path::{Path, PathBuf};

/// rosbag2's sqlite3 schema, version 4 (what rosbag2 since Iron and rosbags
/// write): `schema`, `metadata`, `topics`, `message_definitions`, `messages`.
const SCHEMA_V4: &str = "
CREATE TABLE schema(schema_version INTEGER PRIMARY KEY, ros_distro TEXT NOT NULL);
INSERT INTO schema VALUES (4, 'kilted');
CREATE TABLE metadata(id INTEGER PRIMARY KEY, metadata_version INTEGER NOT NULL, metadata TEXT NOT NULL);
CREATE TABLE topics(id INTEGER PRIMARY KEY, name TEXT NOT NULL, type TEXT NOT NULL,
  serialization_format TEXT NOT NULL, offered_qos_profiles TEXT NOT NULL, type_description_hash TEXT NOT NULL);
CREATE TABLE message_definitions(id INTEGER PRIMARY KEY, topic_type TEXT NOT NULL, encoding TEXT NOT NULL,
  encoded_message_definition TEXT NOT NULL, type_description_hash TEXT NOT NULL);
CREATE TABLE messages(id INTEGER PRIMARY KEY, topic_id INTEGER NOT NULL, timestamp INTEGER NOT NULL, data BLOB NOT NULL);
CREATE INDEX timestamp_idx ON messages (timestamp ASC);
";

/// Copies every topic and message of `src` (log-time order) into a new
/// rosbag2 sqlite3 bag directory `dir`: `<dir name>_0.db3` (schema version
/// 4, topic ids 1, 2, ... in `src`'s connection order, schemas in
/// `message_definitions`) and a `metadata.yaml` (version 9, storage
/// `sqlite3`) that agrees with it. Returns the `.db3` path.
pub fn write_sqlite3_bag(src: &BagReader, dir: &Path) -> Result<PathBuf> {
    std::fs::create_dir(dir).map_err(|e| BagError::io(dir, "cannot create", e))?;
    let stem = dir
        .file_name()
        .map(|s| s.to_string_lossy().into_owned())
        .unwrap_or_else(|| "bag".into());
    let file_name = format!("{stem}_0.db3");
    let path = dir.join(&file_name);
    let sql = |what: &str| {
        let path = path.clone();
        let what = what.to_string();
        move |source| BagError::Sqlite { path, what, source }
    };
    let mut db = rusqlite::Connection::open(&path).map_err(sql("cannot create"))?;
    db.execute_batch(SCHEMA_V4)
        .map_err(sql("creating the tables"))?;
    let tx = db.transaction().map_err(sql("writing"))?;
    for (i, c) in src.connections().iter().enumerate() {
        let id = i as i64 + 1;
        tx.execute(
            "INSERT INTO topics VALUES (?1, ?2, ?3, ?4, ?5, ?6)",
            rusqlite::params![
                id,
                c.topic,
                c.type_name,
                c.serialization_format,
                qos_to_yaml_string(&c.offered_qos_profiles),
                c.type_description_hash
            ],
        )
        .map_err(sql("writing topics"))?;
        if let Some(s) = &c.schema {
            tx.execute(
                "INSERT INTO message_definitions VALUES (?1, ?2, ?3, ?4, '')",
                rusqlite::params![id, s.name, s.encoding, s.text],
            )
            .map_err(sql("writing message_definitions"))?;
        }
    }
    {
        let mut insert = tx
            .prepare("INSERT INTO messages(topic_id, timestamp, data) VALUES (?1, ?2, ?3)")
            .map_err(sql("writing messages"))?;
        for m in src.read_all_sorted(None)? {
            let timestamp = i64::try_from(m.log_time).map_err(|_| {
                BagError::other(
                    src.path(),
                    format!("log time {} does not fit sqlite3 storage", m.log_time),
                )
            })?;
            insert
                .execute(rusqlite::params![
                    m.connection as i64 + 1,
                    timestamp,
                    m.data
                ])
                .map_err(sql("writing messages"))?;
        }
    }
    tx.commit().map_err(sql("writing"))?;
    drop(db);

    let topics: Vec<TopicStats> = src
        .connections()
        .iter()
        .map(|c| TopicStats {
            name: c.topic.clone(),
            type_name: c.type_name.clone(),
            offered_qos_profiles: c.offered_qos_profiles.clone(),
            type_description_hash: c.type_description_hash.clone(),
            message_count: c.message_count,
        })
        .collect();
    let (start, end) = src.time_range().unzip();
    let mut meta = BagMetadata::for_mcap(&file_name, &topics, start, end);
    meta.storage_identifier = "sqlite3".into();
    meta.write(dir)?;
    Ok(path)
}

/// A fresh, empty folder `<base>/<name>-<pid>-<n>` for one test; `base`
/// (a test binary's own folder under `CARGO_TARGET_TMPDIR`) is emptied at
/// the first call, so folders of earlier runs do not pile up.
pub fn fresh_dir(base: &Path, name: &str) -> PathBuf {
    use std::sync::atomic::{AtomicU32, Ordering};
    static N: AtomicU32 = AtomicU32::new(0);
    static CLEAN: std::sync::Once = std::sync::Once::new();
    CLEAN.call_once(|| {
        let _ = std::fs::remove_dir_all(base);
    });
    let dir = base.join(format!(
        "{name}-{}-{}",
        std::process::id(),
        N.fetch_add(1, Ordering::SeqCst)
    ));
    let _ = std::fs::remove_dir_all(&dir);
    std::fs::create_dir_all(&dir)
        .unwrap_or_else(|e| panic!("cannot create {}: {e}", dir.display()));
    dir
}

/// The error text of a result that must fail (panics, for a test, on `Ok`).
pub fn err_text<T: std::fmt::Debug, E: std::fmt::Display>(r: std::result::Result<T, E>) -> String {
    match r {
        Ok(v) => panic!("expected an error, got {v:?}"),
        Err(e) => e.to_string(),
    }
}

/// Checks a bag shaped like a node-suite recording (four topics, one
/// message of each per step) and the reader on it: equal counts per topic,
/// a topic filter on `command_topic` (the third connection) delivering
/// only it, log-time order, a missing topic named in the error, and `info`.
pub fn check_recording_shaped(r: &BagReader, command_topic: &str) {
    assert_eq!(r.connections().len(), 4);
    let per_topic: Vec<u64> = r.connections().iter().map(|c| c.message_count).collect();
    assert!(per_topic.iter().all(|&n| n == per_topic[0] && n > 0));
    let only = vec![command_topic.to_string()];
    let n = r
        .for_each_message::<BagError, _>(Some(&only), |m| {
            assert_eq!(m.connection.topic, command_topic);
            Ok(())
        })
        .unwrap();
    assert_eq!(n, per_topic[2]);
    let sorted = r.read_all_sorted(None).unwrap();
    assert!(sorted.windows(2).all(|w| w[0].log_time <= w[1].log_time));
    // Asking for a topic that is not there names it.
    let e = err_text(r.read_all(Some(&["/nope".to_string()])));
    assert!(e.contains("/nope") && e.contains("not in the bag"), "{e}");
    assert!(crate::info::info_text(r, true).contains("Count: "));
}
