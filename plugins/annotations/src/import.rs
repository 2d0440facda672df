//! `import`: tablets and annotations in one transaction, all or none.

use std::collections::BTreeMap;

use rusqlite::Connection;
use serde_json::{json, Map, Value};
use wedgelight_plugin_api::store::{Counts, Import, ImportAnnotation, Imported, Table, Written};
use wedgelight_plugin_api::PluginError;

use crate::ops::{find_id, get_doc, id_field, str_field};
use crate::put::put_tx;
use crate::schema::{fail, immediate};

/// The same error, said of one item of a batch.
fn within(what: &str, index: usize, e: PluginError) -> PluginError {
    PluginError {
        status: e.status,
        message: format!("{what} {}: {}", index + 1, e.message),
    }
}

/// What an import has done so far, per table.
type Tally = BTreeMap<Table, Counts>;

fn count(tally: &mut Tally, table: Table, done: Written) -> Written {
    tally.entry(table).or_default().add(done.action);
    done
}

/// Tablets and annotations in one transaction: all are written, or none.
/// Tablets are matched by museum number (with `merge`, their fields are
/// laid over the stored ones, see [`merged`]), annotations by W3C id; an
/// annotation goes on the side whose `source` is its target's, and a side
/// (on `tablet_id`, or on a new tablet) is made for a source not yet known.
pub(crate) fn import(conn: &Connection, db: &str, req: &Import) -> Result<Imported, PluginError> {
    let author = req.author.as_deref();
    let tx = immediate(conn, db)?;
    if let Some(t) = req.tablet_id {
        if get_doc(&tx, db, Table::Tablets, t)?.is_none() {
            return Err(PluginError::bad_input(format!(
                "there is no tablet {t} to put the new sides on"
            )));
        }
    }
    let mut tally = Tally::new();
    for (i, t) in req.tablets.iter().enumerate() {
        let done = import_tablet(&tx, db, t.clone(), req.merge, author)
            .map_err(|e| within("tablet", i, e))?;
        count(&mut tally, Table::Tablets, done);
    }
    let mut ids = Vec::with_capacity(req.annotations.len());
    for (i, a) in req.annotations.iter().enumerate() {
        let new = NewSides {
            tablet_id: req.tablet_id,
            author,
        };
        let done = import_annotation(&tx, db, a, new, &mut tally)
            .map_err(|e| within("annotation", i, e))?;
        ids.push(count(&mut tally, Table::Annotations, done).id);
    }
    tx.commit().map_err(|e| fail(db, e))?;
    Ok(Imported {
        counts: tally,
        annotation_ids: ids,
    })
}

/// One tablet, matched by museum number unless it names its `id`.
fn import_tablet(
    tx: &Connection,
    db: &str,
    mut t: Value,
    merge: bool,
    author: Option<&str>,
) -> Result<Written, PluginError> {
    let has_id = t.get("id").is_some_and(|v| !v.is_null());
    if let (Some(m), false) = (str_field(&t, "museum_number").map(str::to_owned), has_id) {
        let sql = "SELECT id FROM tablets WHERE museum_number = ?1 ORDER BY id";
        if let (Some(found), Some(obj)) = (find_id(tx, db, sql, &m)?, t.as_object_mut()) {
            obj.insert("id".into(), Value::from(found));
        }
    }
    if merge {
        t = merged(tx, db, t)?;
    }
    put_tx(tx, db, Table::Tablets, t, author, false)
}

/// Where the sides made for sources not yet known go, and who made them.
#[derive(Clone, Copy)]
struct NewSides<'a> {
    tablet_id: Option<i64>,
    author: Option<&'a str>,
}

/// One annotation, on the side of its source (made if need be).
fn import_annotation(
    tx: &Connection,
    db: &str,
    a: &ImportAnnotation,
    new: NewSides<'_>,
    tally: &mut Tally,
) -> Result<Written, PluginError> {
    let source = a
        .source
        .as_deref()
        .ok_or_else(|| PluginError::bad_input("it has no target `source`"))?;
    let mut record = a
        .record
        .clone()
        .ok_or_else(|| PluginError::bad_input("its `record` is missing"))?;
    let sql = "SELECT id FROM sides WHERE source = ?1 ORDER BY id";
    let side = match find_id(tx, db, sql, source)? {
        Some(s) => s,
        None => new_side(tx, db, source, new, tally)?,
    };
    if let Some(obj) = record.as_object_mut() {
        obj.insert("side_id".into(), Value::from(side));
    }
    put_tx(tx, db, Table::Annotations, record, new.author, false)
}

/// A side for `source`, on the import's tablet or on a new one.
fn new_side(
    tx: &Connection,
    db: &str,
    source: &str,
    new: NewSides<'_>,
    tally: &mut Tally,
) -> Result<i64, PluginError> {
    let tablet = match new.tablet_id {
        Some(t) => t,
        None => {
            let note = format!("Made by an annotation import for {source}; fill in its records.");
            let made = put_tx(
                tx,
                db,
                Table::Tablets,
                json!({ "notes": note }),
                new.author,
                false,
            )?;
            count(tally, Table::Tablets, made).id
        }
    };
    let side = json!({ "tablet_id": tablet, "source": source });
    let made = put_tx(tx, db, Table::Sides, side, new.author, false)?;
    Ok(count(tally, Table::Sides, made).id)
}

/// A partial record laid over the stored one (when it has an `id`): its
/// fields replace those stored, a `null` removes one, the rest stay.
fn merged(tx: &Connection, db: &str, partial: Value) -> Result<Value, PluginError> {
    let Value::Object(fields) = partial else {
        return Err(PluginError::bad_input("the record must be a JSON object"));
    };
    let mut out = match id_field(&Value::Object(fields.clone()), "id")? {
        Some(id) => match get_doc(tx, db, Table::Tablets, id)? {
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
