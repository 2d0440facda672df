//! Writing one record: checks, the stamps the store adds (ids, times, W3C
//! ids, a side's `source`), the searched columns and the history entry.

use std::sync::atomic::{AtomicU64, Ordering};

use rusqlite::{params, Connection};
use serde_json::{Map, Value};
use wedgelight_plugin_api::store::{Action, Table, Written};
use wedgelight_plugin_api::PluginError;

use crate::ops::{find_id, get_doc, id_field, str_field};
use crate::schema::{fail, immediate};

/// The time now, as RFC 3339 UTC to the second.
pub(crate) fn now() -> String {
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

/// The field of a record that names the record it belongs to.
fn parent_key(table: Table) -> Option<&'static str> {
    match table {
        Table::Sides => Some("tablet_id"),
        Table::Captures | Table::Annotations => Some("side_id"),
        Table::Tablets => None,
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

/// [`put_tx`] in a transaction of its own, for a record made here.
pub(crate) fn put(
    conn: &Connection,
    db: &str,
    table: Table,
    record: Value,
    author: Option<&str>,
) -> Result<Written, PluginError> {
    let tx = immediate(conn, db)?;
    let done = put_tx(&tx, db, table, record, author, true)?;
    tx.commit().map_err(|e| fail(db, e))?;
    Ok(done)
}

/// Inserts or updates a record inside the caller's transaction, keeping the
/// old one in the history. An annotation without `id` whose `w3c_id` is
/// already stored updates that annotation. A new annotation made here
/// (`made_here`) gets the time and the author as its `created` and `author`
/// unless it has them; an imported one keeps what its source said.
pub(crate) fn put_tx(
    tx: &Connection,
    db: &str,
    table: Table,
    mut record: Value,
    author: Option<&str>,
    made_here: bool,
) -> Result<Written, PluginError> {
    if !record.is_object() {
        return Err(PluginError::bad_input("the record must be a JSON object"));
    }
    let mut id = id_field(&record, "id")?;
    let parent_id = parent_id(table, &record)?;
    if table == Table::Annotations {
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
    if let Some(obj) = record.as_object_mut() {
        match table {
            Table::Sides => keep_source(obj, old.as_ref()),
            Table::Annotations => {
                let made = made_here.then_some((stamp.as_str(), author));
                keep_annotation_stamps(obj, old.as_ref(), made);
            }
            Table::Tablets | Table::Captures => {}
        }
    }
    if let (Some(o), Some(i)) = (&old, id) {
        if content(o) == content(&record) {
            return Ok(Written {
                id: i,
                action: Action::Unchanged,
            });
        }
    }
    let row = Row {
        db,
        table,
        id: match id {
            Some(i) => i,
            None => insert_row(tx, db, table, parent_id, &stamp)?,
        },
        parent_id,
        stamp: &stamp,
    };
    if let Some(obj) = record.as_object_mut() {
        obj.insert("id".into(), Value::from(row.id));
        obj.insert("updated".into(), Value::from(stamp.clone()));
    }
    let doc = record.to_string();
    save(tx, &row, &record, &doc)?;
    write_history(tx, &row, old.as_ref(), &doc, author)?;
    Ok(Written {
        id: row.id,
        action: if id.is_some() {
            Action::Updated
        } else {
            Action::Inserted
        },
    })
}

/// The id of the record a side, capture or annotation belongs to, which it must name.
fn parent_id(table: Table, record: &Value) -> Result<Option<i64>, PluginError> {
    let Some(key) = parent_key(table) else {
        return Ok(None);
    };
    let name = table.name();
    let singular = name.strip_suffix('s').unwrap_or(name);
    id_field(record, key)?
        .map(Some)
        .ok_or_else(|| PluginError::bad_input(format!("a {singular} record needs `{key}`")))
}

/// A side's `source`, the IRI its annotations target (W3C `target.source`):
/// a viewer's image URL when set, else a `urn:uuid:` of its own; an edit
/// that does not restate it keeps it.
fn keep_source(obj: &mut Map<String, Value>, old: Option<&Value>) {
    match old {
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

/// An annotation's W3C id, time of creation and author: an edit that does
/// not restate them keeps them; a new annotation gets a W3C id, and one
/// made here (`made`: the time now and the author) its time and author.
fn keep_annotation_stamps(
    obj: &mut Map<String, Value>,
    old: Option<&Value>,
    made: Option<(&str, Option<&str>)>,
) {
    match old {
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
            if let Some((stamp, author)) = made {
                obj.entry("created")
                    .or_insert_with(|| Value::from(stamp.to_owned()));
                if let Some(a) = author {
                    obj.entry("author").or_insert_with(|| Value::from(a));
                }
            }
        }
    }
}

/// A row being written.
struct Row<'a> {
    db: &'a str,
    table: Table,
    id: i64,
    parent_id: Option<i64>,
    /// The time of the write.
    stamp: &'a str,
}

/// A new, empty row (on its parent, if the table has one); its id.
fn insert_row(
    tx: &Connection,
    db: &str,
    table: Table,
    parent_id: Option<i64>,
    stamp: &str,
) -> Result<i64, PluginError> {
    match parent_key(table).zip(parent_id) {
        Some((key, pid)) => {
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
        }
        None => {
            tx.execute(
                &format!("INSERT INTO {table} (doc, updated) VALUES ('{{}}', ?1)"),
                params![stamp],
            )
            .map_err(|e| fail(db, e))?;
        }
    }
    Ok(tx.last_insert_rowid())
}

/// The record whole (`doc`) and the fields that are searched, as columns.
fn save(tx: &Connection, row: &Row<'_>, record: &Value, doc: &str) -> Result<(), PluginError> {
    let Row {
        db,
        table,
        id,
        parent_id,
        stamp,
    } = *row;
    tx.execute(
        &format!("UPDATE {table} SET doc = ?1, updated = ?2 WHERE id = ?3"),
        params![doc, stamp, id],
    )
    .map_err(|e| fail(db, e))?;
    let s = |key: &str| str_field(record, key);
    let columns = match table {
        Table::Tablets => tx.execute(
            "UPDATE tablets SET museum_number = ?1, p_number = ?2, collection_number = ?3, publication = ?4 WHERE id = ?5",
            params![s("museum_number"), s("p_number"), s("collection_number"), s("publication"), id],
        ),
        Table::Sides => tx.execute(
            "UPDATE sides SET tablet_id = ?1, source = ?2 WHERE id = ?3",
            params![parent_id, s("source"), id],
        ),
        Table::Captures => tx.execute(
            "UPDATE captures SET side_id = ?1 WHERE id = ?2",
            params![parent_id, id],
        ),
        Table::Annotations => tx.execute(
            "UPDATE annotations SET side_id = ?1, text = ?2, w3c_id = ?3 WHERE id = ?4",
            params![
                parent_id,
                record.pointer("/body/text").and_then(Value::as_str),
                s("w3c_id"),
                id
            ],
        ),
    };
    columns.map_err(|e| fail(db, format!("cannot save the {table} record {id} ({e})")))?;
    Ok(())
}

/// The edit, with the record before it (`None`: an insert).
fn write_history(
    tx: &Connection,
    row: &Row<'_>,
    old: Option<&Value>,
    doc: &str,
    author: Option<&str>,
) -> Result<(), PluginError> {
    tx.execute(
        "INSERT INTO history (table_name, row_id, action, old_doc, new_doc, author, at) VALUES (?1, ?2, ?3, ?4, ?5, ?6, ?7)",
        params![row.table.name(), row.id, if old.is_some() { "update" } else { "insert" }, old.map(Value::to_string), doc, author, row.stamp],
    )
    .map_err(|e| fail(row.db, e))?;
    Ok(())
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
