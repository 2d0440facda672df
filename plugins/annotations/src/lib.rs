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
//! | `put_tablet` / `put_side` / `put_capture` / `put_annotation` | the record (with `id` to update), `author` | `id`, `action` |
//! | `get` | `table`, `id` | `record` |
//! | `find_tablets` | `museum_number`, `collection_number`, `p_number` or `text` | `records` |
//! | `list_sides` | `tablet_id` (all sides without it) | `records` |
//! | `list_captures` | `side_id` | `records` |
//! | `list_annotations` | any of `side_id`, `text`, `museum_number`, `p_number`, `w3c_id` | `records` |
//! | `import` | `tablets`, `annotations` (`{"source", "record"}`), `tablet_id`, `author` | counts; all or nothing |
//! | `dump` | | `tablets`, `sides`, `annotations`, read at one instant |
//! | `delete` | `table`, `id`, `author` | |
//! | `close` | | (the connection is closed; the next request reopens it) |
//! | `history` | `table`, `id` | `entries` (old and new record, author, time) |
//!
//! Records are stored whole as JSON (any Unicode survives), with the fields
//! that are searched also in columns. Every write runs in an immediate
//! transaction, so concurrent writers (threads or processes) wait for each
//! other (up to the busy timeout) instead of failing or losing a write.
//!
//! A file is checked before anything is written to it: one that is not a
//! SQLite database, or a damaged one, is refused with a sentence naming it
//! and left byte for byte as it was.

use std::collections::HashMap;
use std::path::Path;
use std::sync::atomic::{AtomicU64, Ordering};
use std::sync::{Mutex, OnceLock, PoisonError};
use std::time::Duration;

use rusqlite::{params, Connection, OptionalExtension, Transaction, TransactionBehavior};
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
    // Version 2: the KU Leuven tablet numbers as columns, the image a side's
    // annotations target (W3C `target.source`) and a W3C id for every
    // annotation (a `urn:uuid:` for sides and annotations made under 1).
    "ALTER TABLE tablets ADD COLUMN collection_number TEXT;
     ALTER TABLE tablets ADD COLUMN publication TEXT;
     UPDATE tablets SET collection_number = json_extract(doc, '$.collection_number'),
                        publication = json_extract(doc, '$.publication');
     CREATE INDEX tablets_collection ON tablets(collection_number);
     ALTER TABLE sides ADD COLUMN source TEXT;
     UPDATE sides SET doc = json_set(doc, '$.source', 'urn:uuid:' || substr(r.h, 1, 8) || '-'
            || substr(r.h, 9, 4) || '-4' || substr(r.h, 14, 3) || '-a' || substr(r.h, 18, 3) || '-'
            || substr(r.h, 21, 12))
        FROM (SELECT id, lower(hex(randomblob(16))) AS h FROM sides) AS r
        WHERE sides.id = r.id AND json_extract(sides.doc, '$.source') IS NULL;
     UPDATE sides SET source = json_extract(doc, '$.source');
     CREATE INDEX sides_source ON sides(source);
     CREATE INDEX sides_tablet ON sides(tablet_id);
     CREATE INDEX captures_side ON captures(side_id);
     ALTER TABLE annotations ADD COLUMN w3c_id TEXT;
     UPDATE annotations SET doc = json_set(doc, '$.w3c_id', 'urn:uuid:' || substr(r.h, 1, 8) || '-'
            || substr(r.h, 9, 4) || '-4' || substr(r.h, 14, 3) || '-a' || substr(r.h, 18, 3) || '-'
            || substr(r.h, 21, 12))
        FROM (SELECT id, lower(hex(randomblob(16))) AS h FROM annotations) AS r
        WHERE annotations.id = r.id AND json_extract(annotations.doc, '$.w3c_id') IS NULL;
     UPDATE annotations SET w3c_id = json_extract(doc, '$.w3c_id');
     CREATE UNIQUE INDEX annotations_w3c ON annotations(w3c_id);",
];

/// The schema version this build writes.
pub const SCHEMA_VERSION: usize = MIGRATIONS.len();

/// How long a writer waits for another (the kiosk, another CLI run) to finish.
const BUSY_TIMEOUT: Duration = Duration::from_secs(30);

/// The first 16 bytes of every SQLite database file.
const SQLITE_HEADER: &[u8; 16] = b"SQLite format 3\0";

fn connections() -> &'static Mutex<HashMap<String, Connection>> {
    static C: OnceLock<Mutex<HashMap<String, Connection>>> = OnceLock::new();
    C.get_or_init(|| Mutex::new(HashMap::new()))
}

fn fail(db: &str, e: impl std::fmt::Display) -> PluginError {
    PluginError::failed(format!("annotation database {db}: {e}"))
}

/// The same error, said of one item of a batch.
fn within(what: &str, index: usize, e: PluginError) -> PluginError {
    PluginError {
        status: e.status,
        message: format!("{what} {}: {}", index + 1, e.message),
    }
}

/// A write transaction that takes the write lock at once, so that it waits
/// (busy timeout) for other writers instead of failing part-way.
fn immediate<'c>(conn: &'c Connection, db: &str) -> Result<Transaction<'c>, PluginError> {
    Transaction::new_unchecked(conn, TransactionBehavior::Immediate).map_err(|e| fail(db, e))
}

/// Refuses, before SQLite opens it, a file that is not a SQLite database.
fn check_file(path: &str) -> Result<(), PluginError> {
    use std::io::Read;
    let p = Path::new(path);
    let meta = match std::fs::metadata(p) {
        Err(e) if e.kind() == std::io::ErrorKind::NotFound => {
            return match p.parent().filter(|d| !d.as_os_str().is_empty()) {
                Some(d) if !d.is_dir() => Err(fail(
                    path,
                    format!(
                        "it cannot be created, folder {} does not exist",
                        d.display()
                    ),
                )),
                _ => Ok(()),
            };
        }
        Err(e) => return Err(fail(path, format!("it cannot be read ({e})"))),
        Ok(m) => m,
    };
    if meta.is_dir() {
        return Err(fail(path, "it is a folder, not a database file"));
    }
    if meta.len() == 0 {
        return Ok(()); // SQLite's own new, empty database.
    }
    let mut head = [0u8; 16];
    let read = std::fs::File::open(p).and_then(|mut f| f.read_exact(&mut head));
    if let Err(e) = read {
        if e.kind() != std::io::ErrorKind::UnexpectedEof {
            return Err(fail(path, format!("it cannot be read ({e})")));
        }
    }
    if &head != SQLITE_HEADER || meta.len() < 512 {
        return Err(fail(
            path,
            "it is not a SQLite database (it does not start with the SQLite header); the file was left untouched",
        ));
    }
    Ok(())
}

fn user_version(conn: &Connection, db: &str) -> Result<usize, PluginError> {
    conn.query_row("PRAGMA user_version", [], |r| r.get::<_, i64>(0))
        .map(|v| usize::try_from(v).unwrap_or(usize::MAX))
        .map_err(|e| fail(db, e))
}

/// Opens (creating if need be) and upgrades the database. Nothing is
/// written before the file has been read and checked whole.
fn open(path: &str) -> Result<Connection, PluginError> {
    check_file(path)?;
    let conn =
        Connection::open(path).map_err(|e| fail(path, format!("it cannot be opened ({e})")))?;
    conn.busy_timeout(BUSY_TIMEOUT).map_err(|e| fail(path, e))?;
    let check: String = conn
        .query_row("PRAGMA quick_check(1)", [], |r| r.get(0))
        .map_err(|e| {
            fail(
                path,
                format!("it is not a usable SQLite database ({e}); the file was left untouched"),
            )
        })?;
    if check != "ok" {
        return Err(fail(
            path,
            format!("it is a damaged SQLite database ({check}); the file was left untouched"),
        ));
    }
    let version = user_version(&conn, path)?;
    if version > SCHEMA_VERSION {
        return Err(fail(
            path,
            format!("it has schema version {version}, newer than this build's {SCHEMA_VERSION}; update Wedgelight"),
        ));
    }
    conn.pragma_update(None, "journal_mode", "WAL")
        .map_err(|e| fail(path, e))?;
    conn.pragma_update(None, "foreign_keys", "ON")
        .map_err(|e| fail(path, e))?;
    if version < SCHEMA_VERSION {
        let tx = immediate(&conn, path)?;
        // Another process may have upgraded it while we waited for the lock.
        let from = user_version(&tx, path)?;
        for (v, sql) in MIGRATIONS.iter().enumerate().skip(from) {
            tx.execute_batch(sql).map_err(|e| {
                fail(
                    path,
                    format!("upgrading from schema {v} to {} failed ({e})", v + 1),
                )
            })?;
        }
        tx.pragma_update(None, "user_version", SCHEMA_VERSION as i64)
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

/// A random (version 4) `urn:uuid:`, the W3C id of an annotation made here.
fn new_w3c_id() -> String {
    use std::hash::{BuildHasher, Hasher};
    static COUNTER: AtomicU64 = AtomicU64::new(0);
    let nanos = std::time::SystemTime::now()
        .duration_since(std::time::UNIX_EPOCH)
        .map_or(0, |d| d.as_nanos());
    let n = COUNTER.fetch_add(1, Ordering::Relaxed);
    // std's hasher keys are random per process and per instance.
    let word = |salt: u64| {
        let mut h = std::collections::hash_map::RandomState::new().build_hasher();
        h.write_u128(nanos);
        h.write_u32(std::process::id());
        h.write_u64(n);
        h.write_u64(salt);
        h.finish()
    };
    let a = (word(1) & 0xffff_ffff_ffff_0fff) | 0x4000;
    let b = (word(2) & 0x3fff_ffff_ffff_ffff) | 0x8000_0000_0000_0000;
    format!(
        "urn:uuid:{:08x}-{:04x}-{:04x}-{:04x}-{:012x}",
        a >> 32,
        (a >> 16) & 0xffff,
        a & 0xffff,
        b >> 48,
        b & 0xffff_ffff_ffff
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

/// The first row's id that `sql` (one text parameter) finds.
fn find_id(conn: &Connection, db: &str, sql: &str, key: &str) -> Result<Option<i64>, PluginError> {
    conn.query_row(sql, [key], |r| r.get(0))
        .optional()
        .map_err(|e| fail(db, e))
}

/// What a write did.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
enum Action {
    Inserted,
    Updated,
    /// The record was already stored exactly so: no write, no history entry.
    Unchanged,
}

impl Action {
    fn name(self) -> &'static str {
        match self {
            Self::Inserted => "inserted",
            Self::Updated => "updated",
            Self::Unchanged => "unchanged",
        }
    }
}

fn parent_key(table: &str) -> Option<&'static str> {
    match table {
        "sides" => Some("tablet_id"),
        "captures" | "annotations" => Some("side_id"),
        _ => None,
    }
}

/// A record without what the store stamps on it, for comparisons.
fn content(v: &Value) -> Value {
    let mut v = v.clone();
    if let Some(o) = v.as_object_mut() {
        o.remove("id");
        o.remove("updated");
    }
    v
}

/// Inserts or updates a record inside the caller's transaction, keeping the
/// old one in the history. An annotation without `id` whose `w3c_id` is
/// already stored updates that annotation. A new annotation made here
/// (`made_here`) gets the time and the author as its `created` and `author`
/// unless it has them; an imported one keeps what its source said.
fn put_tx(
    tx: &Connection,
    db: &str,
    table: &str,
    mut record: Value,
    author: Option<&str>,
    made_here: bool,
) -> Result<(i64, Action), PluginError> {
    if !record.is_object() {
        return Err(PluginError::bad_input("the record must be a JSON object"));
    }
    let mut id = id_field(&record, "id")?;
    let parent = parent_key(table);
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
        if let (None, Some(w3c)) = (id, str_field(&record, "w3c_id")) {
            id = find_id(tx, db, "SELECT id FROM annotations WHERE w3c_id = ?1", w3c)?;
        }
    }
    let stamp = now();
    let old = match id {
        Some(i) => Some(get_doc(tx, db, table, i)?.ok_or_else(|| {
            PluginError::bad_input(format!("there is no {table} record {i} to update"))
        })?),
        None => None,
    };
    if let (Some(obj), "sides") = (record.as_object_mut(), table) {
        // The IRI its annotations target (W3C `target.source`): a viewer's
        // image URL when set, else a `urn:uuid:` of its own.
        match &old {
            Some(o) => {
                if let (false, Some(v)) = (obj.contains_key("source"), o.get("source")) {
                    obj.insert("source".into(), v.clone());
                }
            }
            None => {
                obj.entry("source")
                    .or_insert_with(|| Value::from(new_w3c_id()));
            }
        }
    }
    if let (Some(obj), true) = (record.as_object_mut(), table == "annotations") {
        match &old {
            // An edit that does not restate them keeps the W3C id, the time
            // of creation and the author.
            Some(o) => {
                for key in ["w3c_id", "created", "author"] {
                    if let (false, Some(v)) = (obj.contains_key(key), o.get(key)) {
                        obj.insert(key.into(), v.clone());
                    }
                }
            }
            None => {
                obj.entry("w3c_id")
                    .or_insert_with(|| Value::from(new_w3c_id()));
                if made_here {
                    obj.entry("created")
                        .or_insert_with(|| Value::from(stamp.clone()));
                    if let Some(a) = author {
                        obj.entry("author").or_insert_with(|| Value::from(a));
                    }
                }
            }
        }
    }
    if let (Some(o), Some(i)) = (&old, id) {
        if content(o) == content(&record) {
            return Ok((i, Action::Unchanged));
        }
    }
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
    let s = |key: &str| str_field(&record, key);
    let columns = match table {
        "tablets" => tx.execute(
            "UPDATE tablets SET museum_number = ?1, p_number = ?2, collection_number = ?3, publication = ?4 WHERE id = ?5",
            params![s("museum_number"), s("p_number"), s("collection_number"), s("publication"), row_id],
        ),
        "sides" => tx.execute(
            "UPDATE sides SET tablet_id = ?1, source = ?2 WHERE id = ?3",
            params![parent_id, s("source"), row_id],
        ),
        "captures" => tx.execute(
            "UPDATE captures SET side_id = ?1 WHERE id = ?2",
            params![parent_id, row_id],
        ),
        _ => tx.execute(
            "UPDATE annotations SET side_id = ?1, text = ?2, w3c_id = ?3 WHERE id = ?4",
            params![
                parent_id,
                record.pointer("/body/text").and_then(Value::as_str),
                s("w3c_id"),
                row_id
            ],
        ),
    };
    columns.map_err(|e| fail(db, format!("cannot save the {table} record {row_id} ({e})")))?;
    tx.execute(
        "INSERT INTO history (table_name, row_id, action, old_doc, new_doc, author, at) VALUES (?1, ?2, ?3, ?4, ?5, ?6, ?7)",
        params![table, row_id, if old.is_some() { "update" } else { "insert" }, old.map(|o| o.to_string()), doc, author, stamp],
    )
    .map_err(|e| fail(db, e))?;
    Ok((
        row_id,
        if id.is_some() {
            Action::Updated
        } else {
            Action::Inserted
        },
    ))
}

/// [`put_tx`] in a transaction of its own.
fn put(
    conn: &Connection,
    db: &str,
    table: &str,
    record: Value,
    author: Option<&str>,
) -> Result<(i64, Action), PluginError> {
    let tx = immediate(conn, db)?;
    let done = put_tx(&tx, db, table, record, author, true)?;
    tx.commit().map_err(|e| fail(db, e))?;
    Ok(done)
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
    if a.get("w3c_id").is_some_and(|w| !w.is_string()) {
        return Err(PluginError::bad_input(
            "an annotation's `w3c_id` must be a string (an IRI)",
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

/// Annotations matching every filter given.
fn list_annotations(conn: &Connection, db: &str, req: &Value) -> Result<Vec<Value>, PluginError> {
    use rusqlite::types::Value as Sql;
    let mut sql = String::from(
        "SELECT a.doc FROM annotations a JOIN sides s ON s.id = a.side_id JOIN tablets t ON t.id = s.tablet_id WHERE 1 = 1",
    );
    let mut args: Vec<Sql> = Vec::new();
    if let Some(side) = id_field(req, "side_id")? {
        sql.push_str(" AND a.side_id = ?");
        args.push(Sql::Integer(side));
    }
    if let Some(t) = str_field(req, "text") {
        sql.push_str(" AND a.text LIKE ? ESCAPE '\\'");
        args.push(Sql::Text(like(t)));
    }
    for (key, column) in [
        ("museum_number", "t.museum_number"),
        ("p_number", "t.p_number"),
        ("w3c_id", "a.w3c_id"),
    ] {
        if let Some(v) = str_field(req, key) {
            sql.push_str(&format!(" AND {column} = ?"));
            args.push(Sql::Text(v.to_owned()));
        }
    }
    sql.push_str(" ORDER BY a.id");
    let refs: Vec<&dyn rusqlite::ToSql> = args.iter().map(|a| a as &dyn rusqlite::ToSql).collect();
    records(conn, db, &sql, &refs)
}

/// A partial record laid over the stored one (when it has an `id`): its
/// fields replace those stored, a `null` removes one, the rest stay.
fn merged(tx: &Connection, db: &str, partial: Value) -> Result<Value, PluginError> {
    let Value::Object(fields) = partial else {
        return Err(PluginError::bad_input("the record must be a JSON object"));
    };
    let mut out = match id_field(&Value::Object(fields.clone()), "id")? {
        Some(id) => match get_doc(tx, db, "tablets", id)? {
            Some(Value::Object(old)) => old,
            _ => Map::new(),
        },
        None => Map::new(),
    };
    for (k, v) in fields {
        if v.is_null() {
            out.remove(&k);
        } else {
            out.insert(k, v);
        }
    }
    Ok(Value::Object(out))
}

/// Tablets and annotations in one transaction: all are written, or none.
/// Tablets are matched by museum number (with `merge`, their fields are
/// laid over the stored ones, see [`merged`]), annotations by W3C id; an
/// annotation goes on the side whose `source` is its target's, and a side
/// (on `tablet_id`, or on a new tablet) is made for a source not yet known.
fn import(conn: &Connection, db: &str, req: &Value) -> Result<Value, PluginError> {
    let list = |key: &str| match req.get(key) {
        None | Some(Value::Null) => Ok(&[][..]),
        Some(Value::Array(a)) => Ok(a.as_slice()),
        Some(_) => Err(PluginError::bad_input(format!("`{key}` must be an array"))),
    };
    let (tablets, annotations) = (list("tablets")?, list("annotations")?);
    let tablet_id = id_field(req, "tablet_id")?;
    let author = str_field(req, "author");
    let merge = req.get("merge").and_then(Value::as_bool).unwrap_or(false);
    let tx = immediate(conn, db)?;
    if let Some(t) = tablet_id {
        if get_doc(&tx, db, "tablets", t)?.is_none() {
            return Err(PluginError::bad_input(format!(
                "there is no tablet {t} to put the new sides on"
            )));
        }
    }
    let mut counts: HashMap<&str, HashMap<&str, u64>> = HashMap::new();
    let mut count = |table: &'static str, action: Action| {
        *counts
            .entry(table)
            .or_default()
            .entry(action.name())
            .or_default() += 1;
    };
    for (i, t) in tablets.iter().enumerate() {
        let mut t = t.clone();
        let has_id = t.get("id").is_some_and(|v| !v.is_null());
        if let (Some(m), false) = (str_field(&t, "museum_number").map(str::to_owned), has_id) {
            let sql = "SELECT id FROM tablets WHERE museum_number = ?1 ORDER BY id";
            let found = find_id(&tx, db, sql, &m).map_err(|e| within("tablet", i, e))?;
            if let (Some(found), Some(obj)) = (found, t.as_object_mut()) {
                obj.insert("id".into(), Value::from(found));
            }
        }
        if merge {
            t = merged(&tx, db, t).map_err(|e| within("tablet", i, e))?;
        }
        let (_, action) =
            put_tx(&tx, db, "tablets", t, author, false).map_err(|e| within("tablet", i, e))?;
        count("tablets", action);
    }
    let mut ids = Vec::with_capacity(annotations.len());
    for (i, a) in annotations.iter().enumerate() {
        let mut one = || -> Result<(i64, Action), PluginError> {
            let source = str_field(a, "source")
                .ok_or_else(|| PluginError::bad_input("it has no target `source`"))?;
            let mut record = a
                .get("record")
                .filter(|r| r.is_object())
                .cloned()
                .ok_or_else(|| PluginError::bad_input("its `record` is missing"))?;
            let sql = "SELECT id FROM sides WHERE source = ?1 ORDER BY id";
            let side = match find_id(&tx, db, sql, source)? {
                Some(s) => s,
                None => {
                    let tablet = match tablet_id {
                        Some(t) => t,
                        None => {
                            let note = format!(
                                "Made by an annotation import for {source}; fill in its records."
                            );
                            let (t, action) = put_tx(
                                &tx,
                                db,
                                "tablets",
                                json!({ "notes": note }),
                                author,
                                false,
                            )?;
                            count("tablets", action);
                            t
                        }
                    };
                    let side = json!({ "tablet_id": tablet, "source": source });
                    let (s, action) = put_tx(&tx, db, "sides", side, author, false)?;
                    count("sides", action);
                    s
                }
            };
            if let Some(obj) = record.as_object_mut() {
                obj.insert("side_id".into(), Value::from(side));
            }
            put_tx(&tx, db, "annotations", record, author, false)
        };
        let (id, action) = one().map_err(|e| within("annotation", i, e))?;
        count("annotations", action);
        ids.push(id);
    }
    tx.commit().map_err(|e| fail(db, e))?;
    Ok(json!({ "counts": counts, "annotation_ids": ids }))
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
    if op == "close" {
        // The last connection to close checkpoints the WAL into the file,
        // so the file alone holds everything.
        if let Some(conn) = cache.remove(db) {
            conn.close().map_err(|(_, e)| fail(db, e))?;
        }
        return Ok(json!({ "version": wedgelight_plugin_api::JSON_VERSION }));
    }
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
    let written = |(id, action): (i64, Action)| json!({ "id": id, "action": action.name() });
    let answer = match op {
        "open" => json!({ "schema_version": SCHEMA_VERSION }),
        "put_tablet" => written(put(conn, db, "tablets", record("tablet")?, author)?),
        "put_side" => written(put(conn, db, "sides", record("side")?, author)?),
        "put_capture" => written(put(conn, db, "captures", record("capture")?, author)?),
        "put_annotation" => written(put(conn, db, "annotations", record("annotation")?, author)?),
        "import" => import(conn, db, req)?,
        "get" => {
            let table = table_arg(req)?;
            let id =
                id_field(req, "id")?.ok_or_else(|| PluginError::bad_input("`id` is missing"))?;
            json!({ "record": get_doc(conn, db, table, id)? })
        }
        "find_tablets" => {
            let mut found = None;
            for key in ["museum_number", "collection_number", "p_number"] {
                if let (None, Some(v)) = (&found, str_field(req, key)) {
                    let sql = format!("SELECT doc FROM tablets WHERE {key} = ?1 ORDER BY id");
                    found = Some(records(conn, db, &sql, &[&v])?);
                }
            }
            let found = match (found, str_field(req, "text")) {
                (Some(f), _) => f,
                (None, Some(t)) => records(
                    conn,
                    db,
                    "SELECT doc FROM tablets WHERE doc LIKE ?1 ESCAPE '\\' ORDER BY id",
                    &[&like(t)],
                )?,
                (None, None) => records(conn, db, "SELECT doc FROM tablets ORDER BY id", &[])?,
            };
            json!({ "records": found })
        }
        "list_sides" => match id_field(req, "tablet_id")? {
            Some(t) => {
                json!({ "records": records(conn, db, "SELECT doc FROM sides WHERE tablet_id = ?1 ORDER BY id", &[&t])? })
            }
            None => {
                json!({ "records": records(conn, db, "SELECT doc FROM sides ORDER BY id", &[])? })
            }
        },
        "list_captures" => {
            let s = id_field(req, "side_id")?
                .ok_or_else(|| PluginError::bad_input("`side_id` is missing"))?;
            json!({ "records": records(conn, db, "SELECT doc FROM captures WHERE side_id = ?1 ORDER BY id", &[&s])? })
        }
        "list_annotations" => json!({ "records": list_annotations(conn, db, req)? }),
        "dump" => {
            // One read transaction: a consistent snapshot while others write.
            let tx = conn.unchecked_transaction().map_err(|e| fail(db, e))?;
            let all = |table: &str| {
                records(
                    &tx,
                    db,
                    &format!("SELECT doc FROM {table} ORDER BY id"),
                    &[],
                )
            };
            let answer = json!({
                "tablets": all("tablets")?,
                "sides": all("sides")?,
                "captures": all("captures")?,
                "annotations": all("annotations")?,
            });
            tx.commit().map_err(|e| fail(db, e))?;
            answer
        }
        "delete" => {
            let table = table_arg(req)?;
            let id =
                id_field(req, "id")?.ok_or_else(|| PluginError::bad_input("`id` is missing"))?;
            let tx = immediate(conn, db)?;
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
