//! rosbag2's sqlite3 storage (`.db3`), read only, schema versions 1–4:
//! `topics(id, name, type, serialization_format[, offered_qos_profiles
//! [, type_description_hash]])`, `messages(id, topic_id, timestamp, data)`,
//! and from version 4 `message_definitions(topic_type, encoding,
//! encoded_message_definition, ...)`. Messages stream in timestamp order,
//! as rosbag2 and rosbags read them.

use crate::error::{BagError, Result};
use crate::qos::qos_from_yaml_string;
use crate::storage::{
    FileConnection, FileSummary, MessageRef, Route, Routing, SchemaInfo, Storage,
};
use rusqlite::{Connection as Db, OpenFlags};
use std::collections::{BTreeMap, BTreeSet};
use std::path::Path;

/// An open `.db3` storage file.
pub(crate) struct SqliteStorage<'p> {
    path: &'p Path,
    db: Db,
}

impl<'p> Storage<'p> for SqliteStorage<'p> {
    fn open(path: &'p Path) -> Result<Self> {
        let db = Db::open_with_flags(
            path,
            OpenFlags::SQLITE_OPEN_READ_ONLY | OpenFlags::SQLITE_OPEN_NO_MUTEX,
        )
        .map_err(|source| BagError::Sqlite {
            path: path.to_path_buf(),
            what: "cannot open the database".into(),
            source,
        })?;
        let s = SqliteStorage { path, db };
        for table in ["topics", "messages"] {
            if !s.has_table(table)? {
                return Err(BagError::NotABag {
                    path: path.to_path_buf(),
                    reason: format!("the sqlite database has no `{table}` table (not a rosbag2 sqlite3 storage file)"),
                });
            }
        }
        Ok(s)
    }

    fn summary(&mut self) -> Result<FileSummary> {
        let cols = self.columns("topics")?;
        let has = |c: &str| cols.iter().any(|x| x == c);
        let qos_col = if has("offered_qos_profiles") {
            "offered_qos_profiles"
        } else {
            "''"
        };
        let hash_col = if has("type_description_hash") {
            "type_description_hash"
        } else {
            "''"
        };
        let sql = format!(
            "SELECT id, name, type, serialization_format, {qos_col}, {hash_col} FROM topics ORDER BY id"
        );
        let mut stmt = self.db.prepare(&sql).map_err(self.err("reading topics"))?;
        let rows = stmt
            .query_map([], |r| {
                Ok((
                    r.get::<_, i64>(0)?,
                    r.get::<_, String>(1)?,
                    r.get::<_, String>(2)?,
                    r.get::<_, String>(3)?,
                    r.get::<_, Option<String>>(4)?.unwrap_or_default(),
                    r.get::<_, Option<String>>(5)?.unwrap_or_default(),
                ))
            })
            .map_err(self.err("reading topics"))?
            .collect::<std::result::Result<Vec<_>, _>>()
            .map_err(self.err("reading topics"))?;

        let mut definitions = BTreeMap::new();
        if self.has_table("message_definitions")? {
            let mut stmt = self
                .db
                .prepare("SELECT topic_type, encoding, encoded_message_definition FROM message_definitions")
                .map_err(self.err("reading message_definitions"))?;
            let defs = stmt
                .query_map([], |r| {
                    Ok((
                        r.get::<_, String>(0)?,
                        r.get::<_, String>(1)?,
                        r.get::<_, String>(2)?,
                    ))
                })
                .map_err(self.err("reading message_definitions"))?
                .collect::<std::result::Result<Vec<_>, _>>()
                .map_err(self.err("reading message_definitions"))?;
            for (ty, enc, text) in defs {
                definitions.insert(ty, (enc, text));
            }
        }

        let mut stmt = self
            .db
            .prepare("SELECT topic_id, count(*), min(timestamp), max(timestamp) FROM messages GROUP BY topic_id")
            .map_err(self.err("counting messages"))?;
        // topic_id → (count, first timestamp, last timestamp).
        let counts = stmt
            .query_map([], |r| {
                Ok((
                    r.get::<_, i64>(0)?,
                    (
                        r.get::<_, i64>(1)?,
                        r.get::<_, i64>(2)?,
                        r.get::<_, i64>(3)?,
                    ),
                ))
            })
            .map_err(self.err("counting messages"))?
            .collect::<std::result::Result<BTreeMap<_, _>, _>>()
            .map_err(self.err("counting messages"))?;

        let mut out = FileSummary::default();
        for (id, name, ty, format, qos_text, hash) in rows {
            if id < 0 {
                return Err(BagError::other(
                    self.path,
                    format!("topic {name} has a negative id {id}"),
                ));
            }
            let qos = qos_from_yaml_string(&qos_text).map_err(|reason| BagError::Other {
                path: self.path.to_path_buf(),
                reason: format!("topic {name}: {reason}"),
            })?;
            let count = counts.get(&id).map_or(0, |c| c.0.max(0) as u64);
            let schema = definitions.get(&ty).and_then(|(enc, text)| {
                (!text.is_empty()).then(|| SchemaInfo {
                    name: ty.clone(),
                    encoding: enc.clone(),
                    text: text.clone(),
                })
            });
            out.connections.push(FileConnection {
                storage_id: id as u64,
                topic: name,
                type_name: ty,
                encoding: format,
                qos,
                type_description_hash: hash,
                schema,
                count,
            });
        }
        let listed: BTreeSet<u64> = out.connections.iter().map(|c| c.storage_id).collect();
        for (id, (_, min, max)) in &counts {
            if !u64::try_from(*id).is_ok_and(|id| listed.contains(&id)) {
                return Err(BagError::other(
                    self.path,
                    format!("messages reference topic id {id}, which is not in the topics table"),
                ));
            }
            let (min, max) = (*min.max(&0) as u64, *max.max(&0) as u64);
            out.start = Some(out.start.map_or(min, |s| s.min(min)));
            out.end = Some(out.end.map_or(max, |e| e.max(max)));
        }
        Ok(out)
    }

    fn stream<E, F>(self, routing: &Routing<'_>, n: &mut u64, f: &mut F) -> Result<(), E>
    where
        E: From<BagError>,
        F: FnMut(MessageRef<'_>) -> Result<(), E>,
    {
        let mut stmt = self
            .db
            .prepare("SELECT topic_id, timestamp, data FROM messages ORDER BY timestamp, id")
            .map_err(self.err("reading messages"))?;
        let mut rows = stmt.query([]).map_err(self.err("reading messages"))?;
        while let Some(row) = rows.next().map_err(self.err("reading messages"))? {
            let topic_id: i64 = row.get(0).map_err(self.err("reading messages"))?;
            let ts: i64 = row.get(1).map_err(self.err("reading messages"))?;
            let data = row
                .get_ref(2)
                .and_then(|v| v.as_blob().map_err(Into::into))
                .map_err(self.err("reading message data"))?;
            let route = u64::try_from(topic_id)
                .map(|i| routing.route(i))
                .unwrap_or(Route::Unknown);
            let connection = match route {
                Route::Deliver(c) => c,
                Route::Skip => continue,
                Route::Unknown => {
                    return Err(BagError::other(
                        self.path,
                        format!("a message references unknown topic id {topic_id}"),
                    )
                    .into())
                }
            };
            *n += 1;
            let t = ts.max(0) as u64;
            f(MessageRef {
                connection,
                log_time: t,
                publish_time: t,
                sequence: 0,
                data,
            })?;
        }
        Ok(())
    }
}

impl SqliteStorage<'_> {
    fn err(&self, what: &str) -> impl Fn(rusqlite::Error) -> BagError + '_ {
        let what = what.to_string();
        move |source| BagError::Sqlite {
            path: self.path.to_path_buf(),
            what: what.clone(),
            source,
        }
    }

    fn has_table(&self, name: &str) -> Result<bool> {
        self.db
            .query_row(
                "SELECT count(*) FROM sqlite_master WHERE type = 'table' AND name = ?1",
                [name],
                |r| r.get::<_, i64>(0),
            )
            .map(|n| n > 0)
            .map_err(self.err("reading the table list"))
    }

    fn columns(&self, table: &str) -> Result<Vec<String>> {
        let mut stmt = self
            .db
            .prepare(&format!("PRAGMA table_info({table})"))
            .map_err(self.err("reading the table layout"))?;
        let cols = stmt
            .query_map([], |r| r.get::<_, String>(1))
            .map_err(self.err("reading the table layout"))?
            .collect::<std::result::Result<Vec<_>, _>>()
            .map_err(self.err("reading the table layout"))?;
        Ok(cols)
    }
}
