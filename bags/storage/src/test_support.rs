//! Bags for tests (feature `test-support`): this library writes only MCAP,
//! but it reads rosbag2's sqlite3 storage too, so the tests (this crate's
//! and the tool's fuzz test) need sqlite3 bags made from known content.

use crate::error::{BagError, Result};
use crate::metadata::{BagMetadata, TopicStats};
use crate::qos::qos_to_yaml_string;
use crate::qos::QosProfile;
use crate::reader::BagReader;
use lkmrl_msgs::{ControlCommand, EpisodeStatus, Observation, PedestrianBelief, RosMessage};
use serde::de::DeserializeOwned;
use std::collections::BTreeMap;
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

/// The four topics of a node-suite recording.
#[derive(Debug, Clone, Copy)]
pub struct RecordingTopics<'a> {
    pub observation: &'a str,
    pub belief: &'a str,
    pub command: &'a str,
    pub status: &'a str,
}

/// Messages of one topic by (episode, step), each key once.
fn by_step<T: RosMessage + DeserializeOwned>(
    r: &BagReader,
    topic: &str,
    key: impl Fn(&T) -> (u32, u32),
) -> BTreeMap<(u32, u32), (u64, T)> {
    let c = r
        .connection(topic)
        .unwrap_or_else(|| panic!("no {topic} topic"));
    assert_eq!(c.type_name, T::ROS_TYPE, "{topic}");
    assert_eq!(
        c.schema.as_ref().map(|s| s.text.as_str()),
        Some(T::SCHEMA),
        "{topic}: the type's own schema"
    );
    assert_eq!(
        c.offered_qos_profiles,
        vec![QosProfile::reliable(10)],
        "{topic}"
    );
    let mut out = BTreeMap::new();
    let only = vec![topic.to_string()];
    let n = r
        .for_each_message::<BagError, _>(Some(&only), |m| {
            assert_eq!(
                m.connection.topic, topic,
                "the filter delivers only {topic}"
            );
            let msg: T = r.decode(m.connection, m.data, 0)?;
            let k = key(&msg);
            assert!(
                out.insert(k, (m.log_time, msg)).is_none(),
                "{topic}: {k:?} twice"
            );
            Ok(())
        })
        .unwrap();
    assert_eq!(n, c.message_count, "{topic}: the summary's count");
    out
}

/// Checks a bag shaped like a node-suite recording of `episodes` episodes
/// (what `lkmrl-bag synth` and the storage tests' sample bag write) and
/// the reader on it:
///
/// - exactly the four topics, each with its type, that type's schema and
///   the nodes' QoS (RELIABLE / VOLATILE / KEEP_LAST 10);
/// - every message decodes as its topic's type; per episode an
///   observation, a belief and a command for each step `0..n` and a status
///   after each step (`1..=n`), each exactly once, in log-time order within
///   the step; every status but the episode's last says RUNNING;
/// - a topic filter delivers exactly that topic's messages, as many as the
///   summary counts; `message_count` and `time_range` agree with them;
///   `read_all_sorted` is in log-time order;
/// - a missing topic is named in the error; `info` lists every topic with
///   its type and count.
pub fn check_recording_shaped(r: &BagReader, t: &RecordingTopics<'_>, episodes: u32) {
    let mut names: Vec<&str> = r.connections().iter().map(|c| c.topic.as_str()).collect();
    names.sort_unstable();
    let mut want = vec![t.observation, t.belief, t.command, t.status];
    want.sort_unstable();
    assert_eq!(names, want);
    let obs = by_step::<Observation>(r, t.observation, |m| (m.episode_id, m.step));
    let beliefs = by_step::<PedestrianBelief>(r, t.belief, |m| (m.episode_id, m.step));
    let commands = by_step::<ControlCommand>(r, t.command, |m| (m.episode_id, m.step));
    let statuses = by_step::<EpisodeStatus>(r, t.status, |m| (m.episode_id, m.step));
    let keys: Vec<(u32, u32)> = obs.keys().copied().collect();
    assert!(beliefs.keys().eq(keys.iter()), "a belief per observation");
    assert!(commands.keys().eq(keys.iter()), "a command per observation");
    assert!(
        statuses.keys().eq(keys
            .iter()
            .map(|(e, s)| (*e, s + 1))
            .collect::<Vec<_>>()
            .iter()),
        "a status after every step"
    );
    let ids: std::collections::BTreeSet<u32> = keys.iter().map(|k| k.0).collect();
    assert_eq!(ids, (0..episodes).collect(), "episode ids");
    for id in 0..episodes {
        let steps: Vec<u32> = keys.iter().filter(|k| k.0 == id).map(|k| k.1).collect();
        assert_eq!(
            steps,
            (0..steps.len() as u32).collect::<Vec<_>>(),
            "episode {id}: steps from 0"
        );
        let last = steps.len() as u32;
        for (&(_, s), (_, st)) in statuses.range((id, 1)..=(id, last)) {
            assert_eq!(
                st.outcome == EpisodeStatus::RUNNING,
                s < last,
                "episode {id} step {s}: {}",
                st.outcome
            );
        }
    }
    for k in &keys {
        let times = [
            obs[k].0,
            beliefs[k].0,
            commands[k].0,
            statuses[&(k.0, k.1 + 1)].0,
        ];
        assert!(times.windows(2).all(|w| w[0] <= w[1]), "{k:?}: {times:?}");
    }
    let total = (obs.len() + beliefs.len() + commands.len() + statuses.len()) as u64;
    assert_eq!(r.message_count(), total);
    let sorted = r.read_all_sorted(None).unwrap();
    assert_eq!(sorted.len() as u64, total);
    assert!(sorted.windows(2).all(|w| w[0].log_time <= w[1].log_time));
    assert_eq!(
        r.time_range(),
        Some((sorted[0].log_time, sorted[sorted.len() - 1].log_time))
    );
    // Asking for a topic that is not there names it.
    let e = err_text(r.read_all(Some(&["/nope".to_string()])));
    assert!(e.contains("/nope") && e.contains("not in the bag"), "{e}");
    let info = crate::info::info_text(r, true);
    for (topic, ty, n) in [
        (t.observation, Observation::ROS_TYPE, obs.len()),
        (t.belief, PedestrianBelief::ROS_TYPE, beliefs.len()),
        (t.command, ControlCommand::ROS_TYPE, commands.len()),
        (t.status, EpisodeStatus::ROS_TYPE, statuses.len()),
    ] {
        let line = format!("Topic: {topic} | Type: {ty} | Count: {n} | Serialization Format: cdr");
        assert!(info.contains(&line), "{line} in\n{info}");
    }
}
