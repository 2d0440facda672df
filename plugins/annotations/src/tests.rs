//! The store driven through its `AnnotationStore` trait with the typed
//! messages, as the host drives it, on databases in temporary folders.

use serde_json::{json, Value};
use wedgelight_plugin_api::store::{
    self, Action, AnnotationQuery, Answer, Import, ImportAnnotation, Request, Table, TabletQuery,
};
use wedgelight_plugin_api::{in_process, AnnotationStore, PluginError, Status};

use crate::Store;

/// One database file in its own folder, asked through the trait.
struct Db {
    _dir: tempfile::TempDir,
    path: String,
}

impl Db {
    fn new() -> Self {
        let dir = tempfile::tempdir().expect("temporary folder");
        let path = dir
            .path()
            .join("store.sqlite")
            .to_str()
            .expect("utf-8")
            .to_owned();
        Self { _dir: dir, path }
    }

    fn raw(&self, json: &str) -> Result<String, PluginError> {
        in_process(None, None, |ctx| Store.handle(json, ctx))
    }

    fn ask(&self, req: &Request) -> Result<Answer, PluginError> {
        let text = self.raw(&store::request_json(&self.path, req).expect("request JSON"))?;
        Ok(Answer::from_json(req, &text).expect("an answer of the request's kind"))
    }

    fn put(&self, table: Table, record: Value, author: &str) -> (i64, Action) {
        match self.ask(&Request::put(table, record, Some(author.into()))) {
            Ok(Answer::Written(w)) => (w.id, w.action),
            other => panic!("put {table}: {other:?}"),
        }
    }

    fn records(&self, req: &Request) -> Vec<Value> {
        match self.ask(req) {
            Ok(Answer::Records(r)) => r.records,
            other => panic!("{req:?}: {other:?}"),
        }
    }

    fn dump(&self) -> store::Dump {
        match self.ask(&Request::Dump) {
            Ok(Answer::Dump(d)) => d,
            other => panic!("dump: {other:?}"),
        }
    }
}

impl Drop for Db {
    fn drop(&mut self) {
        let _ = self.ask(&Request::Close);
    }
}

fn annotation(side: i64, text: &str) -> Value {
    json!({ "side_id": side, "region": { "box": [1, 2, 30, 40] },
        "body": { "kind": "transliteration", "text": text, "language": "akk-Latn" } })
}

#[test]
fn records_are_put_found_listed_and_their_edits_kept() {
    let db = Db::new();
    assert!(matches!(
        db.ask(&Request::Open),
        Ok(Answer::Opened(o)) if o.schema_version == crate::SCHEMA_VERSION as u64
    ));
    let tablet =
        json!({ "museum_number": "BM 92668", "p_number": "P123456", "period": "Old Babylonian" });
    let (t, action) = db.put(Table::Tablets, tablet.clone(), "kiosk");
    assert_eq!(action, Action::Inserted);
    // The same record again: nothing written.
    let again = db.put(Table::Tablets, json!({ "id": t, "museum_number": "BM 92668", "p_number": "P123456", "period": "Old Babylonian" }), "kiosk");
    assert_eq!(again, (t, Action::Unchanged));
    let (side, _) = db.put(
        Table::Sides,
        json!({ "tablet_id": t, "side": "obverse" }),
        "kiosk",
    );
    let text = "a-na ᵈUTU-ši-ḫa-ṣi-ir qí-bí-ma ša₂";
    let (a, _) = db.put(Table::Annotations, annotation(side, text), "M. Šulgi");

    let by_p = db.records(&Request::FindTablets(TabletQuery {
        p_number: Some("P123456".into()),
        ..TabletQuery::default()
    }));
    assert_eq!(by_p.len(), 1);
    assert_eq!(by_p[0]["period"], "Old Babylonian");
    let by_text = db.records(&Request::FindTablets(TabletQuery {
        text: Some("Babylon".into()),
        ..TabletQuery::default()
    }));
    assert_eq!(by_text, by_p);
    let none = db.records(&Request::FindTablets(TabletQuery {
        museum_number: Some("BM 1".into()),
        text: Some("Babylon".into()),
        ..TabletQuery::default()
    }));
    assert!(none.is_empty(), "a museum number given wins over text");

    let sides = db.records(&Request::ListSides { tablet_id: Some(t) });
    assert_eq!(sides.len(), 1);
    assert!(
        sides[0]["source"]
            .as_str()
            .is_some_and(|s| s.starts_with("urn:uuid:")),
        "a side gets a source of its own: {}",
        sides[0]
    );
    let found = db.records(&Request::ListAnnotations(AnnotationQuery {
        text: Some("ḫa-ṣi".into()),
        museum_number: Some("BM 92668".into()),
        ..AnnotationQuery::default()
    }));
    assert_eq!(found.len(), 1);
    assert_eq!(found[0]["body"]["text"], text, "Unicode survives unchanged");
    assert_eq!(
        found[0]["author"], "M. Šulgi",
        "made here: the author is kept"
    );
    assert!(found[0]["w3c_id"].is_string() && found[0]["created"].is_string());

    // An edit keeps the old text in the history, and the W3C id.
    let mut edited = annotation(side, "erased");
    edited["id"] = json!(a);
    assert_eq!(
        db.put(Table::Annotations, edited, "editor"),
        (a, Action::Updated)
    );
    let Ok(Answer::History(h)) = db.ask(&Request::History {
        table: Table::Annotations,
        id: a,
    }) else {
        panic!("no history");
    };
    let said: Vec<(&str, Option<&str>)> = h
        .entries
        .iter()
        .map(|e| (e.action.as_str(), e.author.as_deref()))
        .collect();
    assert_eq!(
        said,
        [("insert", Some("M. Šulgi")), ("update", Some("editor"))]
    );
    assert_eq!(
        h.entries[1].old.as_ref().map(|o| &o["body"]["text"]),
        Some(&json!(text))
    );
    let Ok(Answer::Found(got)) = db.ask(&Request::Get {
        table: Table::Annotations,
        id: a,
    }) else {
        panic!("no record");
    };
    let got = got.record.expect("stored");
    assert_eq!(got["body"]["text"], "erased");
    assert_eq!(got["w3c_id"], found[0]["w3c_id"]);
    let Ok(Answer::Found(missing)) = db.ask(&Request::Get {
        table: Table::Tablets,
        id: 999,
    }) else {
        panic!("no answer");
    };
    assert_eq!(missing.record, None);
}

#[test]
fn an_import_with_one_bad_item_writes_nothing_and_names_the_item() {
    let db = Db::new();
    let good = |w3c: &str| {
        ImportAnnotation::new(
            "https://example.org/obverse.png".into(),
            json!({ "w3c_id": w3c, "region": { "box": [0, 0, 5, 5] }, "body": { "kind": "reading", "text": "DIŠ" } }),
        )
    };
    let mut bad = good("urn:x:3");
    bad.source = None;
    let import = Import {
        tablets: vec![json!({ "museum_number": "BM 1" })],
        annotations: vec![good("urn:x:1"), good("urn:x:2"), bad],
        author: Some("importer".into()),
        ..Import::default()
    };
    let e = db
        .ask(&Request::Import(import.clone()))
        .expect_err("refused");
    assert_eq!(e.status, Status::BadInput);
    assert_eq!(e.message, "annotation 3: it has no target `source`");
    let d = db.dump();
    assert!(
        d.tablets.is_empty() && d.sides.is_empty() && d.annotations.is_empty(),
        "nothing written: {d:?}"
    );

    // Without the bad item all is written: the tablet, a new tablet and side
    // for the unknown source, the two annotations; again, all unchanged.
    let mut fixed = import;
    fixed.annotations.pop();
    let Ok(Answer::Imported(done)) = db.ask(&Request::Import(fixed.clone())) else {
        panic!("not imported");
    };
    assert_eq!(done.counts(Table::Tablets).inserted, 2);
    assert_eq!(done.counts(Table::Sides).inserted, 1);
    assert_eq!(done.counts(Table::Annotations).inserted, 2);
    assert_eq!(done.annotation_ids.len(), 2);
    let Ok(Answer::Imported(again)) = db.ask(&Request::Import(fixed)) else {
        panic!("not imported");
    };
    assert_eq!(again.counts(Table::Annotations).unchanged, 2);
    assert_eq!(again.counts(Table::Tablets).unchanged, 1);
    assert_eq!(again.counts(Table::Sides), store::Counts::default());
    assert_eq!(again.annotation_ids, done.annotation_ids);
}

#[test]
fn bad_requests_are_refused_in_one_sentence() {
    let db = Db::new();
    let said = |json: Value| db.raw(&json.to_string()).expect_err("refused").message;
    let path = db.path.clone();
    assert_eq!(
        said(json!({ "version": 7, "db": path, "op": "open" })),
        "the request must carry \"version\": 1"
    );
    assert_eq!(
        said(json!({ "version": 1, "db": path, "op": "frobnicate" })),
        "operation \"frobnicate\" is not known"
    );
    assert_eq!(
        said(json!({ "version": 1, "db": path, "op": "put_side" })),
        "`side` is missing"
    );
    assert_eq!(
        said(json!({ "version": 1, "db": path, "op": "put_side", "side": { "side": "reverse" } })),
        "a side record needs `tablet_id`"
    );
    let e = db
        .ask(&Request::put(
            Table::Annotations,
            json!({ "side_id": 1, "region": { "box": [1, 2] }, "body": { "kind": "comment", "text": "x" } }),
            None,
        ))
        .expect_err("refused");
    assert!(e.message.contains("region"), "{}", e.message);
    assert!(db
        .raw("{")
        .expect_err("not JSON")
        .message
        .starts_with("the request is not JSON"));
}

#[test]
fn a_file_that_is_no_database_is_refused_and_left_as_it_was() {
    let dir = tempfile::tempdir().expect("tmp");
    let path = dir.path().join("notes.sqlite");
    let text = "plain text, not a database, long enough to pass for a header page ".repeat(10);
    std::fs::write(&path, &text).expect("write");
    let req = store::request_json(path.to_str().expect("utf-8"), &Request::Open).expect("json");
    let e = in_process(None, None, |ctx| Store.handle(&req, ctx)).expect_err("refused");
    assert!(
        e.message.contains("notes.sqlite") && e.message.contains("not a SQLite database"),
        "{}",
        e.message
    );
    assert_eq!(std::fs::read_to_string(&path).expect("read"), text);
}

/// A version 1 file, made by the first migration alone, opens at the
/// current version with its data and a W3C id for every annotation.
#[test]
fn a_version_1_file_is_upgraded_in_place() {
    let db = Db::new();
    {
        let c = rusqlite::Connection::open(&db.path).expect("open");
        c.execute_batch(crate::MIGRATIONS[0]).expect("v1");
        c.pragma_update(None, "user_version", 1).expect("version");
        c.execute_batch(
            "INSERT INTO tablets (id, museum_number, doc, updated) VALUES (1, 'BM 1', '{\"id\":1,\"museum_number\":\"BM 1\"}', 't');
             INSERT INTO sides (id, tablet_id, doc, updated) VALUES (1, 1, '{\"id\":1,\"tablet_id\":1}', 't');
             INSERT INTO annotations (id, side_id, text, doc, updated) VALUES (1, 1, 'x', '{\"id\":1,\"side_id\":1}', 't');",
        )
        .expect("rows");
    }
    let listed = db.records(&Request::ListAnnotations(AnnotationQuery {
        side_id: Some(1),
        ..AnnotationQuery::default()
    }));
    assert_eq!(listed.len(), 1);
    assert!(listed[0]["w3c_id"]
        .as_str()
        .is_some_and(|w| w.starts_with("urn:uuid:") && w.len() == 45));
    let c = rusqlite::Connection::open(&db.path).expect("open");
    let version: i64 = c
        .query_row("PRAGMA user_version", [], |r| r.get(0))
        .expect("version");
    assert_eq!(version, crate::SCHEMA_VERSION as i64);
}
