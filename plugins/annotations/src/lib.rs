//! The annotation store as a plugin: tablets, their sides and captures, and
//! annotations on regions of a side, in SQLite (rusqlite, bundled), with
//! versioned schema migrations, an edit history and WAL so that the kiosk
//! and the CLI can use one database at once.
//!
//! Requests and answers are JSON, `{"version": 1, "db": PATH, "op": ...}`:
//!
//! | op | fields | answer |
//! | --- | --- | --- |
//! | `open` | | `schema_version` |
//! | `put_tablet` / `put_side` / `put_capture` / `put_annotation` | the record (with `id` to update), `author` | `id` |
//! | `get` | `table`, `id` | `record` |
//! | `find_tablets` | `museum_number`, `p_number` or `text` | `records` |
//! | `list_sides` | `tablet_id` | `records` |
//! | `list_annotations` | `side_id` and/or `text` | `records` |
//! | `delete` | `table`, `id`, `author` | |
//! | `history` | `table`, `id` | `entries` (old and new record, author, time) |
//!
//! Records are stored whole as JSON (any Unicode survives), with the fields
//! that are searched also in columns.

use std::collections::HashMap;
use std::sync::{Mutex, OnceLock, PoisonError};

use rusqlite::{params, Connection, OptionalExtension};
use serde_json::{json, Map, Value};
use wedgelight_plugin_api::{export_plugins, AnnotationStore, Context, PluginError};

/// Schema migrations: entry `i` takes a database from version `i` to `i + 1`.
const MIGRATIONS: &[&str] = &[
    // Version 1.
    "CREATE TABLE tablets (
        id INTEGER PRIMARY KEY,
        museum_number TEXT,
        p_number TEXT,
        doc TEXT NOT NULL,
        updated TEXT NOT NULL
     );
     CREATE INDEX tablets_museum ON tablets(museum_number);
     CREATE INDEX tablets_p ON tablets(p_number);
     CREATE TABLE sides (
        id INTEGER PRIMARY KEY,
        tablet_id INTEGER NOT NULL REFERENCES tablets(id),
        doc TEXT NOT NULL,
        updated TEXT NOT NULL
     );
     CREATE TABLE captures (
        id INTEGER PRIMARY KEY,
        side_id INTEGER NOT NULL REFERENCES sides(id),
        doc TEXT NOT NULL,
        updated TEXT NOT NULL
     );
     CREATE TABLE annotations (
        id INTEGER PRIMARY KEY,
        side_id INTEGER NOT NULL REFERENCES sides(id),
        text TEXT,
        doc TEXT NOT NULL,
        updated TEXT NOT NULL
     );
     CREATE INDEX annotations_side ON annotations(side_id);
     CREATE TABLE history (
        id INTEGER PRIMARY KEY,
        table_name TEXT NOT NULL,
        row_id INTEGER NOT NULL,
        action TEXT NOT NULL,
        old_doc TEXT,
        new_doc TEXT,
        author TEXT,
        at TEXT NOT NULL
     );
     CREATE INDEX history_row ON history(table_name, row_id);",
];

/// The schema version this build writes.
pub const SCHEMA_VERSION: usize = MIGRATIONS.len();

fn connections() -> &'static Mutex<HashMap<String, Connection>> {
    static C: OnceLock<Mutex<HashMap<String, Connection>>> = OnceLock::new();
    C.get_or_init(|| Mutex::new(HashMap::new()))
}

fn fail(db: &str, e: impl std::fmt::Display) -> PluginError {
    PluginError::failed(format!("annotation database {db}: {e}"))
}

/// Opens (creating if need be) and upgrades the database.
fn open(path: &str) -> Result<Connection, PluginError> {
    let conn = Connection::open(path).map_err(|e| fail(path, e))?;
    conn.busy_timeout(std::time::Duration::from_secs(10))
        .map_err(|e| fail(path, e))?;
    conn.pragma_update(None, "journal_mode", "WAL")
        .map_err(|e| fail(path, e))?;
    conn.pragma_update(None, "foreign_keys", "ON")
        .map_err(|e| fail(path, e))?;
    let version: usize = conn
        .query_row("PRAGMA user_version", [], |r| r.get::<_, i64>(0))
        .map_err(|e| fail(path, format!("it is not a SQLite database ({e})")))?
        as usize;
    if version > SCHEMA_VERSION {
        return Err(fail(
            path,
            format!("it has schema version {version}, newer than this build's {SCHEMA_VERSION}; update Wedgelight"),
        ));
    }
    for (v, sql) in MIGRATIONS.iter().enumerate().skip(version) {
        let tx = conn.unchecked_transaction().map_err(|e| fail(path, e))?;
        tx.execute_batch(sql)
            .map_err(|e| fail(path, format!("upgrading to schema {}: {e}", v + 1)))?;
        tx.pragma_update(None, "user_version", (v + 1) as i64)
            .map_err(|e| fail(path, e))?;
        tx.commit().map_err(|e| fail(path, e))?;
    }
    Ok(conn)
}

fn now() -> String {
    let secs = std::time::SystemTime::now()
        .duration_since(std::time::UNIX_EPOCH)
        .map_or(0, |d| d.as_secs());
    let (days, rem) = (secs / 86_400, secs % 86_400);
    // Civil date from days since 1970 (Howard Hinnant's algorithm).
    let z = days as i64 + 719_468;
    let era = z.div_euclid(146_097);
    let doe = z.rem_euclid(146_097);
    let yoe = (doe - doe / 1460 + doe / 36_524 - doe / 146_096) / 365;
    let doy = doe - (365 * yoe + yoe / 4 - yoe / 100);
    let mp = (5 * doy + 2) / 153;
    let d = doy - (153 * mp + 2) / 5 + 1;
    let m = if mp < 10 { mp + 3 } else { mp - 9 };
    let y = yoe + era * 400 + i64::from(m <= 2);
    format!(
        "{y:04}-{m:02}-{d:02}T{:02}:{:02}:{:02}Z",
        rem / 3600,
        rem / 60 % 60,
        rem % 60
    )
}

const TABLES: [&str; 4] = ["tablets", "sides", "captures", "annotations"];

fn str_field<'a>(v: &'a Value, key: &str) -> Option<&'a str> {
    v.get(key).and_then(Value::as_str)
}

fn id_field(v: &Value, key: &str) -> Result<Option<i64>, PluginError> {
    match v.get(key) {
        None | Some(Value::Null) => Ok(None),
        Some(x) => x
            .as_i64()
            .map(Some)
            .ok_or_else(|| PluginError::bad_input(format!("`{key}` must be a whole number"))),
    }
}

fn get_doc(
    conn: &Connection,
    db: &str,
    table: &str,
    id: i64,
) -> Result<Option<Value>, PluginError> {
    let sql = format!("SELECT doc FROM {table} WHERE id = ?1");
    let doc: Option<String> = conn
        .query_row(&sql, [id], |r| r.get(0))
        .optional()
        .map_err(|e| fail(db, e))?;
    doc.map(|d| {
        serde_json::from_str(&d)
            .map_err(|e| fail(db, format!("record {table} {id} is damaged: {e}")))
    })
    .transpose()
}

/// Inserts or updates a record, keeping the old one in the history.
fn put(
    conn: &Connection,
    db: &str,
    table: &str,
    mut record: Value,
    author: Option<&str>,
) -> Result<i64, PluginError> {
    if !record.is_object() {
        return Err(PluginError::bad_input("the record must be a JSON object"));
    }
    let id = id_field(&record, "id")?;
    let parent = match table {
        "sides" => Some("tablet_id"),
        "captures" | "annotations" => Some("side_id"),
        _ => None,
    };
    let parent_id = match parent {
        Some(key) => Some(id_field(&record, key)?.ok_or_else(|| {
            PluginError::bad_input(format!(
                "a {} record needs `{key}`",
                &table[..table.len() - 1]
            ))
        })?),
        None => None,
    };
    if table == "annotations" {
        check_annotation(&record)?;
    }
    let stamp = now();
    let tx = conn.unchecked_transaction().map_err(|e| fail(db, e))?;
    let old = match id {
        Some(i) => Some(get_doc(&tx, db, table, i)?.ok_or_else(|| {
            PluginError::bad_input(format!("there is no {table} record {i} to update"))
        })?),
        None => None,
    };
    let row_id = match (id, parent.zip(parent_id)) {
        (Some(i), _) => i,
        (None, Some((key, pid))) => {
            tx.execute(
                &format!("INSERT INTO {table} (doc, updated, {key}) VALUES ('{{}}', ?1, ?2)"),
                params![stamp, pid],
            )
            .map_err(|e| {
                fail(
                    db,
                    format!("cannot add the {table} record ({e}); does its {key} exist?"),
                )
            })?;
            tx.last_insert_rowid()
        }
        (None, None) => {
            tx.execute(
                &format!("INSERT INTO {table} (doc, updated) VALUES ('{{}}', ?1)"),
                params![stamp],
            )
            .map_err(|e| fail(db, e))?;
            tx.last_insert_rowid()
        }
    };
    if let Some(obj) = record.as_object_mut() {
        obj.insert("id".into(), Value::from(row_id));
        obj.insert("updated".into(), Value::from(stamp.clone()));
    }
    let doc = record.to_string();
    tx.execute(
        &format!("UPDATE {table} SET doc = ?1, updated = ?2 WHERE id = ?3"),
        params![doc, stamp, row_id],
    )
    .map_err(|e| fail(db, e))?;
    match table {
        "tablets" => {
            tx.execute(
                "UPDATE tablets SET museum_number = ?1, p_number = ?2 WHERE id = ?3",
                params![
                    str_field(&record, "museum_number"),
                    str_field(&record, "p_number"),
                    row_id
                ],
            )
            .map_err(|e| fail(db, e))?;
        }
        "sides" | "captures" | "annotations" => {
            let key = parent.unwrap_or("side_id");
            tx.execute(
                &format!("UPDATE {table} SET {key} = ?1 WHERE id = ?2"),
                params![parent_id, row_id],
            )
            .map_err(|e| fail(db, e))?;
            if table == "annotations" {
                let text = record.pointer("/body/text").and_then(Value::as_str);
                tx.execute(
                    "UPDATE annotations SET text = ?1 WHERE id = ?2",
                    params![text, row_id],
                )
                .map_err(|e| fail(db, e))?;
            }
        }
        _ => {}
    }
    tx.execute(
        "INSERT INTO history (table_name, row_id, action, old_doc, new_doc, author, at) VALUES (?1, ?2, ?3, ?4, ?5, ?6, ?7)",
        params![table, row_id, if old.is_some() { "update" } else { "insert" }, old.map(|o| o.to_string()), doc, author, stamp],
    )
    .map_err(|e| fail(db, e))?;
    tx.commit().map_err(|e| fail(db, e))?;
    Ok(row_id)
}

/// An annotation has a region (box or polygon) and a body with text.
fn check_annotation(a: &Value) -> Result<(), PluginError> {
    let region = a.get("region").ok_or_else(|| {
        PluginError::bad_input("an annotation needs a `region` (a box or a polygon)")
    })?;
    let numbers = |v: &Value| {
        v.as_array()
            .is_some_and(|xs| xs.iter().all(Value::is_number))
    };
    let ok = match (region.get("box"), region.get("polygon")) {
        (Some(b), None) => numbers(b) && b.as_array().is_some_and(|x| x.len() == 4),
        (None, Some(p)) => p.as_array().is_some_and(|pts| {
            pts.len() >= 3
                && pts
                    .iter()
                    .all(|q| numbers(q) && q.as_array().is_some_and(|x| x.len() == 2))
        }),
        _ => false,
    };
    if !ok {
        return Err(PluginError::bad_input(
            "an annotation's region must be {\"box\": [x, y, w, h]} or {\"polygon\": [[x, y], ...]} with at least 3 points, in image pixels",
        ));
    }
    let kind = a.pointer("/body/kind").and_then(Value::as_str);
    if !matches!(kind, Some("reading" | "transliteration" | "comment"))
        || a.pointer("/body/text").and_then(Value::as_str).is_none()
    {
        return Err(PluginError::bad_input(
            "an annotation's body needs `kind` (reading, transliteration or comment) and `text`",
        ));
    }
    Ok(())
}

fn records(
    conn: &Connection,
    db: &str,
    sql: &str,
    args: &[&dyn rusqlite::ToSql],
) -> Result<Vec<Value>, PluginError> {
    let mut stmt = conn.prepare(sql).map_err(|e| fail(db, e))?;
    let rows = stmt
        .query_map(args, |r| r.get::<_, String>(0))
        .map_err(|e| fail(db, e))?;
    rows.map(|r| {
        let text = r.map_err(|e| fail(db, e))?;
        serde_json::from_str(&text).map_err(|e| fail(db, format!("a record is damaged: {e}")))
    })
    .collect()
}

fn table_arg(req: &Value) -> Result<&str, PluginError> {
    let t = str_field(req, "table").ok_or_else(|| PluginError::bad_input("`table` is missing"))?;
    TABLES.iter().find(|&&x| x == t).copied().ok_or_else(|| {
        PluginError::bad_input(format!(
            "table {t:?} is not one of tablets, sides, captures, annotations"
        ))
    })
}

fn like(s: &str) -> String {
    format!(
        "%{}%",
        s.replace('\\', "\\\\")
            .replace('%', "\\%")
            .replace('_', "\\_")
    )
}

fn handle(req: &Value) -> Result<Value, PluginError> {
    if req.get("version").and_then(Value::as_u64)
        != Some(u64::from(wedgelight_plugin_api::JSON_VERSION))
    {
        return Err(PluginError::bad_input(format!(
            "the request must carry \"version\": {}",
            wedgelight_plugin_api::JSON_VERSION
        )));
    }
    let db = str_field(req, "db")
        .ok_or_else(|| PluginError::bad_input("`db` (the database file) is missing"))?;
    let op = str_field(req, "op").ok_or_else(|| PluginError::bad_input("`op` is missing"))?;
    let mut cache = connections().lock().unwrap_or_else(PoisonError::into_inner);
    if !cache.contains_key(db) {
        let conn = open(db)?;
        cache.insert(db.to_owned(), conn);
    }
    let conn = cache
        .get(db)
        .ok_or_else(|| fail(db, "the connection was lost"))?;
    let author = str_field(req, "author");
    let record = |key: &str| {
        req.get(key)
            .cloned()
            .ok_or_else(|| PluginError::bad_input(format!("`{key}` is missing")))
    };
    let answer = match op {
        "open" => json!({ "schema_version": SCHEMA_VERSION }),
        "put_tablet" => json!({ "id": put(conn, db, "tablets", record("tablet")?, author)? }),
        "put_side" => json!({ "id": put(conn, db, "sides", record("side")?, author)? }),
        "put_capture" => json!({ "id": put(conn, db, "captures", record("capture")?, author)? }),
        "put_annotation" => {
            json!({ "id": put(conn, db, "annotations", record("annotation")?, author)? })
        }
        "get" => {
            let table = table_arg(req)?;
            let id =
                id_field(req, "id")?.ok_or_else(|| PluginError::bad_input("`id` is missing"))?;
            json!({ "record": get_doc(conn, db, table, id)? })
        }
        "find_tablets" => {
            let found = if let Some(m) = str_field(req, "museum_number") {
                records(
                    conn,
                    db,
                    "SELECT doc FROM tablets WHERE museum_number = ?1 ORDER BY id",
                    &[&m],
                )?
            } else if let Some(p) = str_field(req, "p_number") {
                records(
                    conn,
                    db,
                    "SELECT doc FROM tablets WHERE p_number = ?1 ORDER BY id",
                    &[&p],
                )?
            } else if let Some(t) = str_field(req, "text") {
                records(
                    conn,
                    db,
                    "SELECT doc FROM tablets WHERE doc LIKE ?1 ESCAPE '\\' ORDER BY id",
                    &[&like(t)],
                )?
            } else {
                records(conn, db, "SELECT doc FROM tablets ORDER BY id", &[])?
            };
            json!({ "records": found })
        }
        "list_sides" => {
            let t = id_field(req, "tablet_id")?
                .ok_or_else(|| PluginError::bad_input("`tablet_id` is missing"))?;
            json!({ "records": records(conn, db, "SELECT doc FROM sides WHERE tablet_id = ?1 ORDER BY id", &[&t])? })
        }
        "list_annotations" => {
            let side = id_field(req, "side_id")?;
            let text = str_field(req, "text").map(like);
            let found = match (side, text) {
                (Some(s), Some(t)) => records(conn, db, "SELECT doc FROM annotations WHERE side_id = ?1 AND text LIKE ?2 ESCAPE '\\' ORDER BY id", &[&s, &t])?,
                (Some(s), None) => records(conn, db, "SELECT doc FROM annotations WHERE side_id = ?1 ORDER BY id", &[&s])?,
                (None, Some(t)) => records(conn, db, "SELECT doc FROM annotations WHERE text LIKE ?1 ESCAPE '\\' ORDER BY id", &[&t])?,
                (None, None) => records(conn, db, "SELECT doc FROM annotations ORDER BY id", &[])?,
            };
            json!({ "records": found })
        }
        "delete" => {
            let table = table_arg(req)?;
            let id =
                id_field(req, "id")?.ok_or_else(|| PluginError::bad_input("`id` is missing"))?;
            let tx = conn.unchecked_transaction().map_err(|e| fail(db, e))?;
            let old = get_doc(&tx, db, table, id)?.ok_or_else(|| {
                PluginError::bad_input(format!("there is no {table} record {id}"))
            })?;
            tx.execute(&format!("DELETE FROM {table} WHERE id = ?1"), [id])
                .map_err(|e| fail(db, format!("cannot delete {table} record {id} ({e}); delete what refers to it first")))?;
            tx.execute(
                "INSERT INTO history (table_name, row_id, action, old_doc, new_doc, author, at) VALUES (?1, ?2, 'delete', ?3, NULL, ?4, ?5)",
                params![table, id, old.to_string(), author, now()],
            )
            .map_err(|e| fail(db, e))?;
            tx.commit().map_err(|e| fail(db, e))?;
            json!({})
        }
        "history" => {
            let table = table_arg(req)?;
            let id =
                id_field(req, "id")?.ok_or_else(|| PluginError::bad_input("`id` is missing"))?;
            let mut stmt = conn
                .prepare("SELECT action, old_doc, new_doc, author, at FROM history WHERE table_name = ?1 AND row_id = ?2 ORDER BY id")
                .map_err(|e| fail(db, e))?;
            let rows = stmt
                .query_map(params![table, id], |r| {
                    Ok((
                        r.get::<_, String>(0)?,
                        r.get::<_, Option<String>>(1)?,
                        r.get::<_, Option<String>>(2)?,
                        r.get::<_, Option<String>>(3)?,
                        r.get::<_, String>(4)?,
                    ))
                })
                .map_err(|e| fail(db, e))?;
            let mut entries = Vec::new();
            for row in rows {
                let (action, old, new, who, at) = row.map_err(|e| fail(db, e))?;
                let parse =
                    |t: Option<String>| t.and_then(|s| serde_json::from_str::<Value>(&s).ok());
                entries.push(json!({ "action": action, "old": parse(old), "new": parse(new), "author": who, "at": at }));
            }
            json!({ "entries": entries })
        }
        other => {
            return Err(PluginError::bad_input(format!(
                "operation {other:?} is not known"
            )))
        }
    };
    let mut out = match answer {
        Value::Object(m) => m,
        _ => Map::new(),
    };
    out.insert(
        "version".into(),
        Value::from(wedgelight_plugin_api::JSON_VERSION),
    );
    Ok(Value::Object(out))
}

struct Store;

impl AnnotationStore for Store {
    fn handle(&self, request_json: &str, _ctx: &Context<'_>) -> Result<String, PluginError> {
        let req: Value = serde_json::from_str(request_json)
            .map_err(|e| PluginError::bad_input(format!("the request is not JSON: {e}")))?;
        handle(&req).map(|v| v.to_string())
    }
}

export_plugins! {
    annotation_store "annotations", "Tablets, sides, captures and annotations in SQLite, with history" => Store,
}
