//! The annotation store's messages, typed: what a host asks ([`Request`])
//! and what the store answers ([`Answer`]), shared by the `annotations`
//! plugin and the app so that neither spells an operation by hand.
//!
//! On the wire a request is one JSON object,
//! `{"version": 1, "db": PATH, "op": "find_tablets", ...fields}` (see
//! [`request_json`]), and an answer is the operation's object with
//! `"version"` added ([`answer_json`]). The spelling is the one stores and
//! hosts built before these types used, so either side may be older.
//!
//! Reading a request is as forgiving as it always was, and refuses in the
//! same sentences: a text field that is not a string counts as absent, an
//! id must be a whole number, a missing field is "`name` is missing".

use std::collections::BTreeMap;

use serde::{Deserialize, Serialize};
use serde_json::{Map, Value};

use crate::{PluginError, JSON_VERSION};

/// The id the annotation store plugin registers.
pub const PLUGIN_ID: &str = "annotations";

/// A table of the store.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash, PartialOrd, Ord, Serialize, Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum Table {
    Tablets,
    Sides,
    Captures,
    Annotations,
}

impl Table {
    /// Every table, in the order they depend on each other.
    pub const ALL: [Self; 4] = [
        Self::Tablets,
        Self::Sides,
        Self::Captures,
        Self::Annotations,
    ];

    /// Its name on the wire and in SQL.
    #[must_use]
    pub fn name(self) -> &'static str {
        match self {
            Self::Tablets => "tablets",
            Self::Sides => "sides",
            Self::Captures => "captures",
            Self::Annotations => "annotations",
        }
    }

    /// The table named `name`, if any.
    #[must_use]
    pub fn from_name(name: &str) -> Option<Self> {
        Self::ALL.into_iter().find(|t| t.name() == name)
    }
}

impl std::fmt::Display for Table {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.write_str(self.name())
    }
}

/// Which tablets `find_tablets` returns: by the first of museum number,
/// collection number and P-number given, else those whose record holds
/// `text`, else all.
#[derive(Debug, Clone, Default, PartialEq, Serialize, Deserialize)]
pub struct TabletQuery {
    #[serde(
        default,
        deserialize_with = "de::text",
        skip_serializing_if = "Option::is_none"
    )]
    pub museum_number: Option<String>,
    #[serde(
        default,
        deserialize_with = "de::text",
        skip_serializing_if = "Option::is_none"
    )]
    pub collection_number: Option<String>,
    #[serde(
        default,
        deserialize_with = "de::text",
        skip_serializing_if = "Option::is_none"
    )]
    pub p_number: Option<String>,
    #[serde(
        default,
        deserialize_with = "de::text",
        skip_serializing_if = "Option::is_none"
    )]
    pub text: Option<String>,
}

/// Which annotations `list_annotations` returns: those matching every
/// filter given (`text` as a substring of the body's text).
#[derive(Debug, Clone, Default, PartialEq, Serialize, Deserialize)]
pub struct AnnotationQuery {
    #[serde(
        default,
        deserialize_with = "de::side_id",
        skip_serializing_if = "Option::is_none"
    )]
    pub side_id: Option<i64>,
    #[serde(
        default,
        deserialize_with = "de::text",
        skip_serializing_if = "Option::is_none"
    )]
    pub text: Option<String>,
    #[serde(
        default,
        deserialize_with = "de::text",
        skip_serializing_if = "Option::is_none"
    )]
    pub museum_number: Option<String>,
    #[serde(
        default,
        deserialize_with = "de::text",
        skip_serializing_if = "Option::is_none"
    )]
    pub p_number: Option<String>,
    #[serde(
        default,
        deserialize_with = "de::text",
        skip_serializing_if = "Option::is_none"
    )]
    pub w3c_id: Option<String>,
}

/// One annotation of an import: the image its target names (W3C
/// `target.source`) and the record to store. Read from any JSON value; a
/// part that is missing (or of the wrong type) is `None`, and the store
/// refuses the item then, naming it.
#[derive(Debug, Clone, Default, PartialEq, Serialize, Deserialize)]
#[serde(from = "Value")]
pub struct ImportAnnotation {
    #[serde(skip_serializing_if = "Option::is_none")]
    pub source: Option<String>,
    /// A JSON object.
    #[serde(skip_serializing_if = "Option::is_none")]
    pub record: Option<Value>,
}

impl ImportAnnotation {
    /// An annotation record for the side whose `source` is `source`.
    #[must_use]
    pub fn new(source: String, record: Value) -> Self {
        Self {
            source: Some(source),
            record: Some(record),
        }
    }
}

impl From<Value> for ImportAnnotation {
    fn from(v: Value) -> Self {
        Self {
            source: v.get("source").and_then(Value::as_str).map(str::to_owned),
            record: v.get("record").filter(|r| r.is_object()).cloned(),
        }
    }
}

/// Tablets and annotations written in one transaction, all or none.
#[derive(Debug, Clone, Default, PartialEq, Serialize, Deserialize)]
pub struct Import {
    /// Tablet records, matched by museum number.
    #[serde(
        default,
        deserialize_with = "de::tablets",
        skip_serializing_if = "Vec::is_empty"
    )]
    pub tablets: Vec<Value>,
    /// Annotations, matched by W3C id, each on the side of its source.
    #[serde(
        default,
        deserialize_with = "de::annotations",
        skip_serializing_if = "Vec::is_empty"
    )]
    pub annotations: Vec<ImportAnnotation>,
    /// The tablet that gets the sides made for sources not yet known
    /// (without it, each such source gets a new tablet).
    #[serde(
        default,
        deserialize_with = "de::tablet_id",
        skip_serializing_if = "Option::is_none"
    )]
    pub tablet_id: Option<i64>,
    #[serde(
        default,
        deserialize_with = "de::text",
        skip_serializing_if = "Option::is_none"
    )]
    pub author: Option<String>,
    /// Lay each tablet's fields over the stored record (a `null` removes
    /// one) instead of replacing it.
    #[serde(
        default,
        deserialize_with = "de::flag",
        skip_serializing_if = "is_false"
    )]
    pub merge: bool,
}

/// What a host asks of an annotation store (the `"op"` of a request and its fields).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(tag = "op", rename_all = "snake_case")]
pub enum Request {
    /// Opens (creating or upgrading) the database; answers [`Opened`].
    Open,
    /// Closes the connection, which checkpoints the WAL into the file; the
    /// next request reopens it. Answers [`Done`].
    Close,
    /// Inserts a tablet, or updates the one with the record's `id`; answers [`Written`].
    PutTablet {
        tablet: Value,
        #[serde(
            default,
            deserialize_with = "de::text",
            skip_serializing_if = "Option::is_none"
        )]
        author: Option<String>,
    },
    /// A side (its record needs `tablet_id`); answers [`Written`].
    PutSide {
        side: Value,
        #[serde(
            default,
            deserialize_with = "de::text",
            skip_serializing_if = "Option::is_none"
        )]
        author: Option<String>,
    },
    /// A capture (its record needs `side_id`); answers [`Written`].
    PutCapture {
        capture: Value,
        #[serde(
            default,
            deserialize_with = "de::text",
            skip_serializing_if = "Option::is_none"
        )]
        author: Option<String>,
    },
    /// An annotation (its record needs `side_id`, a `region` and a `body`);
    /// answers [`Written`].
    PutAnnotation {
        annotation: Value,
        #[serde(
            default,
            deserialize_with = "de::text",
            skip_serializing_if = "Option::is_none"
        )]
        author: Option<String>,
    },
    /// One record; answers [`Found`].
    Get {
        #[serde(deserialize_with = "de::table")]
        table: Table,
        #[serde(deserialize_with = "de::id")]
        id: i64,
    },
    /// Answers [`Records`].
    FindTablets(TabletQuery),
    /// The sides of a tablet, or every side; answers [`Records`].
    ListSides {
        #[serde(
            default,
            deserialize_with = "de::tablet_id",
            skip_serializing_if = "Option::is_none"
        )]
        tablet_id: Option<i64>,
    },
    /// The captures of a side; answers [`Records`].
    ListCaptures {
        #[serde(deserialize_with = "de::required_side_id")]
        side_id: i64,
    },
    /// Answers [`Records`].
    ListAnnotations(AnnotationQuery),
    /// Answers [`Imported`].
    Import(Import),
    /// Every record, read at one instant; answers [`Dump`].
    Dump,
    /// Deletes a record (kept in the history); answers [`Done`].
    Delete {
        #[serde(deserialize_with = "de::table")]
        table: Table,
        #[serde(deserialize_with = "de::id")]
        id: i64,
        #[serde(
            default,
            deserialize_with = "de::text",
            skip_serializing_if = "Option::is_none"
        )]
        author: Option<String>,
    },
    /// A record's edits, oldest first; answers [`History`].
    History {
        #[serde(deserialize_with = "de::table")]
        table: Table,
        #[serde(deserialize_with = "de::id")]
        id: i64,
    },
}

impl Request {
    /// Every operation's name, as `"op"` spells it.
    pub const OPS: [&'static str; 15] = [
        "open",
        "close",
        "put_tablet",
        "put_side",
        "put_capture",
        "put_annotation",
        "get",
        "find_tablets",
        "list_sides",
        "list_captures",
        "list_annotations",
        "import",
        "dump",
        "delete",
        "history",
    ];

    /// Stores `record` in `table`: the `put_*` request of that table.
    #[must_use]
    pub fn put(table: Table, record: Value, author: Option<String>) -> Self {
        match table {
            Table::Tablets => Self::PutTablet {
                tablet: record,
                author,
            },
            Table::Sides => Self::PutSide {
                side: record,
                author,
            },
            Table::Captures => Self::PutCapture {
                capture: record,
                author,
            },
            Table::Annotations => Self::PutAnnotation {
                annotation: record,
                author,
            },
        }
    }

    /// Reads a request's operation and fields (after [`envelope`]), with
    /// the store's one-sentence refusals.
    pub fn from_value(request: &Value) -> Result<Self, PluginError> {
        let op = request.get("op").and_then(Value::as_str).unwrap_or("");
        if !Self::OPS.contains(&op) {
            return Err(PluginError::bad_input(format!(
                "operation {op:?} is not known"
            )));
        }
        Self::deserialize(request).map_err(|e| {
            let said = e.to_string();
            // serde's own sentence for an absent field, in the store's words.
            let missing = said
                .strip_prefix("missing field `")
                .and_then(|rest| rest.strip_suffix('`'));
            PluginError::bad_input(match missing {
                Some(field) => format!("`{field}` is missing"),
                None => said,
            })
        })
    }
}

/// The database file and the operation's name a request is for, checked in
/// the order a store always checked them.
pub fn envelope(request: &Value) -> Result<(&str, &str), PluginError> {
    if request.get("version").and_then(Value::as_u64) != Some(u64::from(JSON_VERSION)) {
        return Err(PluginError::bad_input(format!(
            "the request must carry \"version\": {JSON_VERSION}"
        )));
    }
    let db = request
        .get("db")
        .and_then(Value::as_str)
        .ok_or_else(|| PluginError::bad_input("`db` (the database file) is missing"))?;
    let op = request
        .get("op")
        .and_then(Value::as_str)
        .ok_or_else(|| PluginError::bad_input("`op` is missing"))?;
    Ok((db, op))
}

/// The JSON a host sends: `request` with the JSON version and the database file.
pub fn request_json(db: &str, request: &Request) -> Result<String, serde_json::Error> {
    let mut fields = object(serde_json::to_value(request)?);
    fields.insert("version".into(), Value::from(JSON_VERSION));
    fields.insert("db".into(), Value::from(db));
    Ok(Value::Object(fields).to_string())
}

/// The JSON a store answers: `answer` with the JSON version.
pub fn answer_json(answer: &Answer) -> Result<String, serde_json::Error> {
    let mut fields = object(serde_json::to_value(answer)?);
    fields.insert("version".into(), Value::from(JSON_VERSION));
    Ok(Value::Object(fields).to_string())
}

fn object(v: Value) -> Map<String, Value> {
    match v {
        Value::Object(m) => m,
        _ => Map::new(),
    }
}

/// `open`'s answer.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
pub struct Opened {
    /// The schema version of the file, now the store's own.
    pub schema_version: u64,
}

/// What a write did.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum Action {
    Inserted,
    Updated,
    /// The record was already stored exactly so: no write, no history entry.
    Unchanged,
}

/// A `put_*`'s answer: the record's id and what was done.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
pub struct Written {
    pub id: i64,
    pub action: Action,
}

/// How many records of one table an import inserted, updated or left.
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq, Serialize, Deserialize)]
pub struct Counts {
    #[serde(default, skip_serializing_if = "is_zero")]
    pub inserted: u64,
    #[serde(default, skip_serializing_if = "is_zero")]
    pub updated: u64,
    #[serde(default, skip_serializing_if = "is_zero")]
    pub unchanged: u64,
}

impl Counts {
    /// One more record that had `action` done.
    pub fn add(&mut self, action: Action) {
        match action {
            Action::Inserted => self.inserted += 1,
            Action::Updated => self.updated += 1,
            Action::Unchanged => self.unchanged += 1,
        }
    }
}

/// `import`'s answer.
#[derive(Debug, Clone, Default, PartialEq, Eq, Serialize, Deserialize)]
pub struct Imported {
    /// Per table written; a table with nothing done is absent.
    #[serde(default)]
    pub counts: BTreeMap<Table, Counts>,
    /// The ids of the annotations, in the order given.
    #[serde(default)]
    pub annotation_ids: Vec<i64>,
}

impl Imported {
    /// The counts of `table` (zeros where nothing was done).
    #[must_use]
    pub fn counts(&self, table: Table) -> Counts {
        self.counts.get(&table).copied().unwrap_or_default()
    }
}

/// `get`'s answer: the record, `None` if there is none with that id.
#[derive(Debug, Clone, Default, PartialEq, Serialize, Deserialize)]
pub struct Found {
    #[serde(default)]
    pub record: Option<Value>,
}

/// The answer of `find_tablets` and the `list_*` operations, in id order.
#[derive(Debug, Clone, Default, PartialEq, Serialize, Deserialize)]
pub struct Records {
    #[serde(default)]
    pub records: Vec<Value>,
}

/// `dump`'s answer: every record, read at one instant.
#[derive(Debug, Clone, Default, PartialEq, Serialize, Deserialize)]
pub struct Dump {
    #[serde(default)]
    pub tablets: Vec<Value>,
    #[serde(default)]
    pub sides: Vec<Value>,
    #[serde(default)]
    pub captures: Vec<Value>,
    #[serde(default)]
    pub annotations: Vec<Value>,
}

/// One edit of a record.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct HistoryEntry {
    /// `insert`, `update` or `delete`.
    pub action: String,
    /// The record before (`None` for an insert).
    pub old: Option<Value>,
    /// The record after (`None` for a delete).
    pub new: Option<Value>,
    pub author: Option<String>,
    /// When, as RFC 3339 UTC.
    pub at: String,
}

/// `history`'s answer, oldest first.
#[derive(Debug, Clone, Default, PartialEq, Serialize, Deserialize)]
pub struct History {
    #[serde(default)]
    pub entries: Vec<HistoryEntry>,
}

/// The answer of `close` and `delete`: nothing but success.
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq, Serialize, Deserialize)]
pub struct Done {}

/// What an annotation store answers. On the wire an answer carries no name
/// of its own: which one it is follows from the request ([`Answer::from_json`]).
#[derive(Debug, Clone, PartialEq, Serialize)]
#[serde(untagged)]
pub enum Answer {
    Opened(Opened),
    Written(Written),
    Imported(Imported),
    Found(Found),
    Records(Records),
    Dump(Dump),
    History(History),
    Done(Done),
}

impl Answer {
    /// Reads the answer a store gave to `request`.
    pub fn from_json(request: &Request, json: &str) -> Result<Self, serde_json::Error> {
        use serde_json::from_str;
        Ok(match request {
            Request::Open => Self::Opened(from_str(json)?),
            Request::Close | Request::Delete { .. } => Self::Done(from_str(json)?),
            Request::PutTablet { .. }
            | Request::PutSide { .. }
            | Request::PutCapture { .. }
            | Request::PutAnnotation { .. } => Self::Written(from_str(json)?),
            Request::Get { .. } => Self::Found(from_str(json)?),
            Request::FindTablets(_)
            | Request::ListSides { .. }
            | Request::ListCaptures { .. }
            | Request::ListAnnotations(_) => Self::Records(from_str(json)?),
            Request::Import(_) => Self::Imported(from_str(json)?),
            Request::Dump => Self::Dump(from_str(json)?),
            Request::History { .. } => Self::History(from_str(json)?),
        })
    }
}

#[allow(clippy::trivially_copy_pass_by_ref)] // serde's `skip_serializing_if` passes a reference
fn is_zero(n: &u64) -> bool {
    *n == 0
}

#[allow(clippy::trivially_copy_pass_by_ref)]
fn is_false(b: &bool) -> bool {
    !*b
}

/// Field readers that keep a store's long-standing leniency and its words.
mod de {
    use serde::de::Error;
    use serde::{Deserialize, Deserializer};
    use serde_json::Value;

    use super::{ImportAnnotation, Table};

    /// A string, or absent: any other value counts as absent.
    pub fn text<'de, D: Deserializer<'de>>(d: D) -> Result<Option<String>, D::Error> {
        Ok(match Value::deserialize(d)? {
            Value::String(s) => Some(s),
            _ => None,
        })
    }

    /// `true` only for `true`.
    pub fn flag<'de, D: Deserializer<'de>>(d: D) -> Result<bool, D::Error> {
        Ok(Value::deserialize(d)?.as_bool().unwrap_or(false))
    }

    fn optional_id<E: Error>(v: &Value, key: &str) -> Result<Option<i64>, E> {
        match v {
            Value::Null => Ok(None),
            x => x
                .as_i64()
                .map(Some)
                .ok_or_else(|| E::custom(format!("`{key}` must be a whole number"))),
        }
    }

    fn required_id<E: Error>(v: &Value, key: &str) -> Result<i64, E> {
        optional_id(v, key)?.ok_or_else(|| E::custom(format!("`{key}` is missing")))
    }

    pub fn id<'de, D: Deserializer<'de>>(d: D) -> Result<i64, D::Error> {
        required_id(&Value::deserialize(d)?, "id")
    }

    pub fn required_side_id<'de, D: Deserializer<'de>>(d: D) -> Result<i64, D::Error> {
        required_id(&Value::deserialize(d)?, "side_id")
    }

    pub fn side_id<'de, D: Deserializer<'de>>(d: D) -> Result<Option<i64>, D::Error> {
        optional_id(&Value::deserialize(d)?, "side_id")
    }

    pub fn tablet_id<'de, D: Deserializer<'de>>(d: D) -> Result<Option<i64>, D::Error> {
        optional_id(&Value::deserialize(d)?, "tablet_id")
    }

    pub fn table<'de, D: Deserializer<'de>>(d: D) -> Result<Table, D::Error> {
        match Value::deserialize(d)? {
            Value::String(t) => Table::from_name(&t).ok_or_else(|| {
                D::Error::custom(format!(
                    "table {t:?} is not one of tablets, sides, captures, annotations"
                ))
            }),
            _ => Err(D::Error::custom("`table` is missing")),
        }
    }

    fn list<E: Error>(v: Value, key: &str) -> Result<Vec<Value>, E> {
        match v {
            Value::Null => Ok(Vec::new()),
            Value::Array(a) => Ok(a),
            _ => Err(E::custom(format!("`{key}` must be an array"))),
        }
    }

    pub fn tablets<'de, D: Deserializer<'de>>(d: D) -> Result<Vec<Value>, D::Error> {
        list(Value::deserialize(d)?, "tablets")
    }

    pub fn annotations<'de, D: Deserializer<'de>>(d: D) -> Result<Vec<ImportAnnotation>, D::Error> {
        let items = list(Value::deserialize(d)?, "annotations")?;
        Ok(items.into_iter().map(ImportAnnotation::from).collect())
    }
}

#[cfg(test)]
mod tests {
    use serde_json::json;

    use super::*;

    fn wire(req: &Request) -> Value {
        serde_json::from_str(&request_json("t.sqlite", req).expect("json")).expect("json")
    }

    /// The JSON the two hosts wrote by hand before these types, operation
    /// by operation: the same objects.
    #[test]
    fn requests_are_spelt_as_before() {
        let base = |op: &str, mut fields: Value| {
            fields["version"] = json!(1);
            fields["db"] = json!("t.sqlite");
            fields["op"] = json!(op);
            fields
        };
        let tablet = json!({ "museum_number": "BM 1" });
        let cases = [
            (Request::Open, base("open", json!({}))),
            (Request::Close, base("close", json!({}))),
            (
                Request::put(Table::Tablets, tablet.clone(), Some("kiosk".into())),
                base("put_tablet", json!({ "tablet": tablet, "author": "kiosk" })),
            ),
            (
                Request::put(Table::Sides, json!({ "tablet_id": 1 }), None),
                base("put_side", json!({ "side": { "tablet_id": 1 } })),
            ),
            (
                Request::put(Table::Captures, json!({}), None),
                base("put_capture", json!({ "capture": {} })),
            ),
            (
                Request::put(Table::Annotations, json!({}), Some("M".into())),
                base("put_annotation", json!({ "annotation": {}, "author": "M" })),
            ),
            (
                Request::Get {
                    table: Table::Annotations,
                    id: 3,
                },
                base("get", json!({ "table": "annotations", "id": 3 })),
            ),
            (
                Request::FindTablets(TabletQuery {
                    museum_number: Some("BM 1".into()),
                    ..TabletQuery::default()
                }),
                base("find_tablets", json!({ "museum_number": "BM 1" })),
            ),
            (
                Request::FindTablets(TabletQuery::default()),
                base("find_tablets", json!({})),
            ),
            (
                Request::ListSides { tablet_id: Some(2) },
                base("list_sides", json!({ "tablet_id": 2 })),
            ),
            (
                Request::ListCaptures { side_id: 4 },
                base("list_captures", json!({ "side_id": 4 })),
            ),
            (
                Request::ListAnnotations(AnnotationQuery {
                    side_id: Some(4),
                    text: Some("ša₂".into()),
                    museum_number: Some("BM 1".into()),
                    p_number: Some("P1".into()),
                    w3c_id: Some("urn:x".into()),
                }),
                base(
                    "list_annotations",
                    json!({ "side_id": 4, "text": "ša₂", "museum_number": "BM 1", "p_number": "P1", "w3c_id": "urn:x" }),
                ),
            ),
            (
                Request::Import(Import {
                    annotations: vec![ImportAnnotation::new("urn:s".into(), json!({ "a": 1 }))],
                    tablet_id: Some(7),
                    author: Some("me".into()),
                    ..Import::default()
                }),
                base(
                    "import",
                    json!({ "annotations": [{ "source": "urn:s", "record": { "a": 1 } }], "tablet_id": 7, "author": "me" }),
                ),
            ),
            (
                Request::Import(Import {
                    tablets: vec![tablet.clone()],
                    merge: true,
                    ..Import::default()
                }),
                base("import", json!({ "tablets": [tablet], "merge": true })),
            ),
            (Request::Dump, base("dump", json!({}))),
            (
                Request::Delete {
                    table: Table::Sides,
                    id: 1,
                    author: None,
                },
                base("delete", json!({ "table": "sides", "id": 1 })),
            ),
            (
                Request::History {
                    table: Table::Annotations,
                    id: 9,
                },
                base("history", json!({ "table": "annotations", "id": 9 })),
            ),
        ];
        let mut ops: Vec<String> = Vec::new();
        for (req, want) in cases {
            assert_eq!(wire(&req), want, "{req:?}");
            assert_eq!(Request::from_value(&want).expect("reads back"), req);
            ops.push(want["op"].as_str().expect("op").to_owned());
        }
        ops.dedup();
        assert_eq!(ops, Request::OPS, "every operation is spelt once, in OPS");
    }

    #[test]
    fn requests_are_read_as_leniently_and_refused_in_the_same_words_as_before() {
        let read = |v: Value| Request::from_value(&v).map_err(|e| e.message);
        assert_eq!(
            read(json!({ "op": "find_tablets", "museum_number": 5, "text": "x" })),
            Ok(Request::FindTablets(TabletQuery {
                text: Some("x".into()),
                ..TabletQuery::default()
            }))
        );
        assert_eq!(
            read(json!({ "op": "list_sides", "tablet_id": null })),
            Ok(Request::ListSides { tablet_id: None })
        );
        assert_eq!(
            read(json!({ "op": "import", "tablets": null, "merge": "yes", "annotations": [5] })),
            Ok(Request::Import(Import {
                annotations: vec![ImportAnnotation::default()],
                ..Import::default()
            }))
        );
        for (v, said) in [
            (
                json!({ "op": "frobnicate" }),
                "operation \"frobnicate\" is not known",
            ),
            (json!({ "op": "put_tablet" }), "`tablet` is missing"),
            (
                json!({ "op": "get", "table": "tablets" }),
                "`id` is missing",
            ),
            (
                json!({ "op": "get", "table": "tablets", "id": null }),
                "`id` is missing",
            ),
            (
                json!({ "op": "get", "table": "tablets", "id": 1.5 }),
                "`id` must be a whole number",
            ),
            (json!({ "op": "get", "id": 1 }), "`table` is missing"),
            (
                json!({ "op": "get", "table": 3, "id": 1 }),
                "`table` is missing",
            ),
            (
                json!({ "op": "history", "table": "rows", "id": 1 }),
                "table \"rows\" is not one of tablets, sides, captures, annotations",
            ),
            (json!({ "op": "list_captures" }), "`side_id` is missing"),
            (
                json!({ "op": "list_annotations", "side_id": "4" }),
                "`side_id` must be a whole number",
            ),
            (
                json!({ "op": "import", "tablets": {} }),
                "`tablets` must be an array",
            ),
            (
                json!({ "op": "import", "annotations": 1 }),
                "`annotations` must be an array",
            ),
            (
                json!({ "op": "import", "tablet_id": "BM 1" }),
                "`tablet_id` must be a whole number",
            ),
        ] {
            assert_eq!(read(v.clone()), Err(said.to_owned()), "{v}");
        }
    }

    #[test]
    fn the_envelope_is_checked_first() {
        let said = |v: Value| {
            envelope(&v)
                .map(|(db, op)| (db.to_owned(), op.to_owned()))
                .map_err(|e| e.message)
        };
        assert_eq!(
            said(json!({ "version": 2, "db": "x", "op": "open" })),
            Err("the request must carry \"version\": 1".into())
        );
        assert_eq!(
            said(json!({ "version": 1, "op": "open" })),
            Err("`db` (the database file) is missing".into())
        );
        assert_eq!(
            said(json!({ "version": 1, "db": "x" })),
            Err("`op` is missing".into())
        );
        assert_eq!(
            said(json!({ "version": 1, "db": "x", "op": "dump" })),
            Ok(("x".to_owned(), "dump".to_owned()))
        );
    }

    #[test]
    fn answers_carry_the_version_and_read_back_per_request() {
        let mut counts = BTreeMap::new();
        counts.insert(
            Table::Annotations,
            Counts {
                inserted: 2,
                ..Counts::default()
            },
        );
        let imported = Answer::Imported(Imported {
            counts,
            annotation_ids: vec![4, 5],
        });
        let text = answer_json(&imported).expect("json");
        assert_eq!(
            text,
            r#"{"annotation_ids":[4,5],"counts":{"annotations":{"inserted":2}},"version":1}"#
        );
        assert_eq!(
            Answer::from_json(&Request::Import(Import::default()), &text).expect("reads"),
            imported
        );
        assert_eq!(
            answer_json(&Answer::Done(Done {})).expect("json"),
            r#"{"version":1}"#
        );
        assert_eq!(
            answer_json(&Answer::Found(Found { record: None })).expect("json"),
            r#"{"record":null,"version":1}"#
        );
        assert_eq!(
            answer_json(&Answer::Written(Written {
                id: 3,
                action: Action::Unchanged
            }))
            .expect("json"),
            r#"{"action":"unchanged","id":3,"version":1}"#
        );
        let entry = HistoryEntry {
            action: "insert".into(),
            old: None,
            new: Some(json!({ "id": 1 })),
            author: None,
            at: "2026-01-01T00:00:00Z".into(),
        };
        assert_eq!(
            answer_json(&Answer::History(History {
                entries: vec![entry]
            }))
            .expect("json"),
            r#"{"entries":[{"action":"insert","at":"2026-01-01T00:00:00Z","author":null,"new":{"id":1},"old":null}],"version":1}"#
        );
    }
}
