//! The operations: a request read into a typed [`Request`], run on the
//! database's connection, answered as a typed [`Answer`]. Writes are in
//! `put.rs` and `import.rs`.

use std::collections::HashMap;
use std::sync::PoisonError;

use rusqlite::{params, Connection, OptionalExtension};
use serde_json::Value;
use wedgelight_plugin_api::store::{
    self, AnnotationQuery, Answer, Done, Dump, Found, History, HistoryEntry, Opened, Records,
    Request, Table, TabletQuery,
};
use wedgelight_plugin_api::PluginError;

use crate::put::{now, put};
use crate::schema::{connections, fail, immediate, open, SCHEMA_VERSION};

/// Answers one request (JSON already parsed): its version, database file
/// and operation are checked first, then the connection is opened (or
/// reused), then the operation's fields are read.
pub(crate) fn handle(req: &Value) -> Result<Answer, PluginError> {
    let (db, op) = store::envelope(req)?;
    let mut cache = connections().lock().unwrap_or_else(PoisonError::into_inner);
    if op == "close" {
        return close(&mut cache, db);
    }
    if !cache.contains_key(db) {
        let conn = open(db)?;
        cache.insert(db.to_owned(), conn);
    }
    let conn = cache
        .get(db)
        .ok_or_else(|| fail(db, "the connection was lost"))?;
    run(conn, db, Request::from_value(req)?)
}

/// The last connection to close checkpoints the WAL into the file, so the
/// file alone holds everything.
fn close(cache: &mut HashMap<String, Connection>, db: &str) -> Result<Answer, PluginError> {
    if let Some(conn) = cache.remove(db) {
        conn.close().map_err(|(_, e)| fail(db, e))?;
    }
    Ok(Answer::Done(Done {}))
}

fn run(conn: &Connection, db: &str, request: Request) -> Result<Answer, PluginError> {
    let listed = |records| Ok(Answer::Records(Records { records }));
    match request {
        Request::Open => Ok(Answer::Opened(Opened {
            schema_version: SCHEMA_VERSION as u64,
        })),
        // `handle` closes before it opens a connection; nothing is left to do.
        Request::Close => Ok(Answer::Done(Done {})),
        Request::PutTablet { tablet, author } => written(conn, db, Table::Tablets, tablet, author),
        Request::PutSide { side, author } => written(conn, db, Table::Sides, side, author),
        Request::PutCapture { capture, author } => {
            written(conn, db, Table::Captures, capture, author)
        }
        Request::PutAnnotation { annotation, author } => {
            written(conn, db, Table::Annotations, annotation, author)
        }
        Request::Import(import) => crate::import::import(conn, db, &import).map(Answer::Imported),
        Request::Get { table, id } => Ok(Answer::Found(Found {
            record: get_doc(conn, db, table, id)?,
        })),
        Request::FindTablets(query) => listed(find_tablets(conn, db, &query)?),
        Request::ListSides { tablet_id: Some(t) } => listed(records(
            conn,
            db,
            "SELECT doc FROM sides WHERE tablet_id = ?1 ORDER BY id",
            &[&t],
        )?),
        Request::ListSides { tablet_id: None } => {
            listed(records(conn, db, "SELECT doc FROM sides ORDER BY id", &[])?)
        }
        Request::ListCaptures { side_id } => listed(records(
            conn,
            db,
            "SELECT doc FROM captures WHERE side_id = ?1 ORDER BY id",
            &[&side_id],
        )?),
        Request::ListAnnotations(query) => listed(list_annotations(conn, db, &query)?),
        Request::Dump => dump(conn, db).map(Answer::Dump),
        Request::Delete { table, id, author } => {
            delete(conn, db, table, id, author.as_deref()).map(|()| Answer::Done(Done {}))
        }
        Request::History { table, id } => history(conn, db, table, id).map(Answer::History),
    }
}

fn written(
    conn: &Connection,
    db: &str,
    table: Table,
    record: Value,
    author: Option<String>,
) -> Result<Answer, PluginError> {
    put(conn, db, table, record, author.as_deref()).map(Answer::Written)
}

/// A record's text field, if it is a string.
pub(crate) fn str_field<'a>(v: &'a Value, key: &str) -> Option<&'a str> {
    v.get(key).and_then(Value::as_str)
}

/// A record's id field: absent or `null` is `None`.
pub(crate) fn id_field(v: &Value, key: &str) -> Result<Option<i64>, PluginError> {
    match v.get(key) {
        None | Some(Value::Null) => Ok(None),
        Some(x) => x
            .as_i64()
            .map(Some)
            .ok_or_else(|| PluginError::bad_input(format!("`{key}` must be a whole number"))),
    }
}

/// The stored record `id` of `table`, if there is one.
pub(crate) fn get_doc(
    conn: &Connection,
    db: &str,
    table: Table,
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
pub(crate) fn find_id(
    conn: &Connection,
    db: &str,
    sql: &str,
    key: &str,
) -> Result<Option<i64>, PluginError> {
    conn.query_row(sql, [key], |r| r.get(0))
        .optional()
        .map_err(|e| fail(db, e))
}

/// The records (the `doc` column) that `sql` selects.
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

/// A `LIKE` pattern matching `s` anywhere, its wildcards escaped.
fn like(s: &str) -> String {
    format!(
        "%{}%",
        s.replace('\\', "\\\\")
            .replace('%', "\\%")
            .replace('_', "\\_")
    )
}

/// Tablets by the first number given, else by text anywhere in the record, else all.
fn find_tablets(
    conn: &Connection,
    db: &str,
    query: &TabletQuery,
) -> Result<Vec<Value>, PluginError> {
    let numbers = [
        ("museum_number", &query.museum_number),
        ("collection_number", &query.collection_number),
        ("p_number", &query.p_number),
    ];
    if let Some((key, Some(v))) = numbers.into_iter().find(|(_, v)| v.is_some()) {
        let sql = format!("SELECT doc FROM tablets WHERE {key} = ?1 ORDER BY id");
        return records(conn, db, &sql, &[v]);
    }
    match &query.text {
        Some(t) => records(
            conn,
            db,
            "SELECT doc FROM tablets WHERE doc LIKE ?1 ESCAPE '\\' ORDER BY id",
            &[&like(t)],
        ),
        None => records(conn, db, "SELECT doc FROM tablets ORDER BY id", &[]),
    }
}

/// Annotations matching every filter given.
fn list_annotations(
    conn: &Connection,
    db: &str,
    query: &AnnotationQuery,
) -> Result<Vec<Value>, PluginError> {
    use rusqlite::types::Value as Sql;
    let mut sql = String::from(
        "SELECT a.doc FROM annotations a JOIN sides s ON s.id = a.side_id JOIN tablets t ON t.id = s.tablet_id WHERE 1 = 1",
    );
    let mut args: Vec<Sql> = Vec::new();
    if let Some(side) = query.side_id {
        sql.push_str(" AND a.side_id = ?");
        args.push(Sql::Integer(side));
    }
    if let Some(t) = &query.text {
        sql.push_str(" AND a.text LIKE ? ESCAPE '\\'");
        args.push(Sql::Text(like(t)));
    }
    for (value, column) in [
        (&query.museum_number, "t.museum_number"),
        (&query.p_number, "t.p_number"),
        (&query.w3c_id, "a.w3c_id"),
    ] {
        if let Some(v) = value {
            sql.push_str(&format!(" AND {column} = ?"));
            args.push(Sql::Text(v.clone()));
        }
    }
    sql.push_str(" ORDER BY a.id");
    let refs: Vec<&dyn rusqlite::ToSql> = args.iter().map(|a| a as &dyn rusqlite::ToSql).collect();
    records(conn, db, &sql, &refs)
}

/// Every record, in one read transaction: a consistent snapshot while others write.
fn dump(conn: &Connection, db: &str) -> Result<Dump, PluginError> {
    let tx = conn.unchecked_transaction().map_err(|e| fail(db, e))?;
    let all = |table: Table| {
        records(
            &tx,
            db,
            &format!("SELECT doc FROM {table} ORDER BY id"),
            &[],
        )
    };
    let dump = Dump {
        tablets: all(Table::Tablets)?,
        sides: all(Table::Sides)?,
        captures: all(Table::Captures)?,
        annotations: all(Table::Annotations)?,
    };
    tx.commit().map_err(|e| fail(db, e))?;
    Ok(dump)
}

/// Deletes a record, keeping it in the history.
fn delete(
    conn: &Connection,
    db: &str,
    table: Table,
    id: i64,
    author: Option<&str>,
) -> Result<(), PluginError> {
    let tx = immediate(conn, db)?;
    let old = get_doc(&tx, db, table, id)?
        .ok_or_else(|| PluginError::bad_input(format!("there is no {table} record {id}")))?;
    tx.execute(&format!("DELETE FROM {table} WHERE id = ?1"), [id])
        .map_err(|e| {
            fail(
                db,
                format!("cannot delete {table} record {id} ({e}); delete what refers to it first"),
            )
        })?;
    tx.execute(
        "INSERT INTO history (table_name, row_id, action, old_doc, new_doc, author, at) VALUES (?1, ?2, 'delete', ?3, NULL, ?4, ?5)",
        params![table.name(), id, old.to_string(), author, now()],
    )
    .map_err(|e| fail(db, e))?;
    tx.commit().map_err(|e| fail(db, e))
}

/// A record's edits, oldest first.
fn history(conn: &Connection, db: &str, table: Table, id: i64) -> Result<History, PluginError> {
    let mut stmt = conn
        .prepare("SELECT action, old_doc, new_doc, author, at FROM history WHERE table_name = ?1 AND row_id = ?2 ORDER BY id")
        .map_err(|e| fail(db, e))?;
    let rows = stmt
        .query_map(params![table.name(), id], |r| {
            Ok((
                r.get::<_, String>(0)?,
                r.get::<_, Option<String>>(1)?,
                r.get::<_, Option<String>>(2)?,
                r.get::<_, Option<String>>(3)?,
                r.get::<_, String>(4)?,
            ))
        })
        .map_err(|e| fail(db, e))?;
    // A record kept in the history that no longer parses shows as none.
    let parse = |t: Option<String>| t.and_then(|s| serde_json::from_str::<Value>(&s).ok());
    let mut entries = Vec::new();
    for row in rows {
        let (action, old, new, author, at) = row.map_err(|e| fail(db, e))?;
        entries.push(HistoryEntry {
            action,
            old: parse(old),
            new: parse(new),
            author,
            at,
        });
    }
    Ok(History { entries })
}
