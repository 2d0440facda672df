//! The annotation database end to end, through the real `wedgelight db`
//! binary and the `annotations` plugin: schema upgrade from version 1,
//! W3C Web Annotation round trips with Unicode, concurrent writers in
//! separate processes, damaged files left untouched, all-or-nothing imports
//! with errors naming the item, tablet records as CSV.

use std::ffi::OsString;
use std::path::{Path, PathBuf};
use std::process::{Command, Output};

use serde_json::{json, Value};
use wedgelight_plugin_api::{Kind, Origin, PluginHost};
use wedgelight_tests::{assert_one_sentence_error, binary};

/// Transliterations with every character the issue names, and then some:
/// emoji, right-to-left text, and a decomposed š (s + U+030C) that must not
/// be normalised.
const AKKADIAN: &str = "a-na ᵈUTU-ši-ḫa-ṣi-ir qí-bí-ma ša₂ ṭup-pí ₃ DIŠ";
const MIXED: &str = "📜 שלום עליכם مرحبا — s\u{30C}a₂ «ḪA»";

fn db(file: &Path, args: &[&str]) -> Output {
    let mut all: Vec<OsString> = vec!["db".into(), "--db".into(), file.into()];
    all.extend(args.iter().map(OsString::from));
    Command::new(binary())
        .args(all)
        .output()
        .expect("run wedgelight db")
}

fn ok(out: &Output) -> String {
    assert!(
        out.status.success(),
        "wedgelight db failed: {}",
        String::from_utf8_lossy(&out.stderr)
    );
    String::from_utf8_lossy(&out.stdout).into_owned()
}

fn write_json(path: &Path, v: &Value) {
    std::fs::write(path, serde_json::to_string_pretty(v).expect("json")).expect("write");
}

fn export(file: &Path, out: &Path) -> Value {
    ok(&db(
        file,
        &["export", "--out", out.to_str().expect("utf-8")],
    ));
    serde_json::from_str(&std::fs::read_to_string(out).expect("export file")).expect("json")
}

fn annotations(file: &Path) -> Vec<Value> {
    serde_json::from_str(&ok(&db(file, &["list", "annotations", "--json"]))).expect("json")
}

fn annotation(id: &str, source: &str, selector: Value, text: &str, motivation: &str) -> Value {
    json!({
        "id": id, "type": "Annotation", "motivation": motivation,
        "body": {"type": "TextualBody", "value": text, "language": "akk-Latn"},
        "target": {"source": source, "selector": selector},
    })
}

/// A page as OpenLIME or a IIIF viewer might write it.
fn sample_page() -> Value {
    let obv = "https://iiif.example.org/BM92668/obverse/full/max/0/default.jpg";
    let rev = "https://iiif.example.org/BM92668/reverse/full/max/0/default.jpg";
    json!({
        "@context": "http://www.w3.org/ns/anno.jsonld",
        "type": "AnnotationPage",
        "items": [
            {
                "id": "https://annotations.example.org/BM92668/1", "type": "Annotation",
                "motivation": "transcribing",
                "creator": {"id": "https://orcid.org/0000-0000-0000-0001", "type": "Person", "name": "Ṣilli-Šamaš"},
                "created": "2024-03-01T09:30:00Z",
                "label": "obverse, line 1",
                "body": {"type": "TextualBody", "value": AKKADIAN, "language": "akk-Latn", "format": "text/plain"},
                "target": {"source": obv, "type": "Image", "selector": {"type": "FragmentSelector",
                    "conformsTo": "http://www.w3.org/TR/media-frags/", "value": "xywh=pixel:120,80,860,64"}},
                "wedgelight": {"light": {"style": "npr-raking", "lights": [[0.71, 0.0, 0.71]]}}
            },
            {
                "id": "urn:uuid:6f1c1e9a-0000-4000-a000-000000000002", "type": "Annotation",
                "motivation": ["identifying", "tagging"],
                "body": {"type": "TextualBody", "value": "ᵈ", "purpose": "identifying", "language": "akk-Xsux"},
                "target": {"source": obv, "selector": {"type": "SvgSelector",
                    "value": "<svg xmlns=\"http://www.w3.org/2000/svg\"><polygon points=\"10,10 40,12.5 30,44\"/></svg>"}}
            },
            {
                "id": "urn:x:comment", "type": "Annotation", "motivation": "commenting",
                "body": {"type": "TextualBody", "value": MIXED, "language": "he"},
                "target": {"source": rev, "selector": [
                    {"type": "TextQuoteSelector", "exact": "ignored alternative"},
                    {"type": "FragmentSelector", "value": "xywh=5,6,70,80"}
                ]}
            }
        ]
    })
}

#[test]
fn export_then_import_gives_the_same_records_and_every_character_survives() {
    let dir = tempfile::tempdir().expect("tmp");
    let (a, b) = (dir.path().join("a.sqlite"), dir.path().join("b.sqlite"));
    let page = sample_page();
    write_json(&dir.path().join("in.json"), &page);
    let said = ok(&db(
        &a,
        &[
            "import",
            dir.path().join("in.json").to_str().expect("utf-8"),
        ],
    ));
    assert!(said.contains("3 new"), "{said}");
    let first = export(&a, &dir.path().join("a.json"));
    assert_eq!(first["@context"], "http://www.w3.org/ns/anno.jsonld");
    assert_eq!(first["type"], "AnnotationPage");
    let items = first["items"].as_array().expect("items");
    assert_eq!(items.len(), 3);
    // What went in comes out: ids, motivations, bodies, sources, selectors,
    // and the properties the store does not model.
    let original = page["items"].as_array().expect("items");
    for (got, want) in items.iter().zip(original).take(2) {
        assert_eq!(got, want, "the annotation comes back as it went in");
    }
    assert_eq!(items[2]["body"]["value"].as_str(), Some(MIXED));
    assert_eq!(
        items[2]["target"]["selector"],
        json!({"type": "FragmentSelector", "value": "xywh=5,6,70,80"})
    );
    assert_eq!(items[0]["body"]["value"].as_str(), Some(AKKADIAN));
    assert!(std::fs::read_to_string(dir.path().join("a.json"))
        .expect("read")
        .contains("s\u{30C}a₂"));

    // Into a fresh database and out again: the same page, byte for byte.
    ok(&db(
        &b,
        &["import", dir.path().join("a.json").to_str().expect("utf-8")],
    ));
    let second = export(&b, &dir.path().join("b.json"));
    assert_eq!(first, second);
    assert_eq!(
        std::fs::read(dir.path().join("a.json")).expect("a"),
        std::fs::read(dir.path().join("b.json")).expect("b")
    );

    // Importing the export into the first database changes nothing.
    let again = ok(&db(
        &a,
        &["import", dir.path().join("a.json").to_str().expect("utf-8")],
    ));
    assert!(again.contains("0 new, 0 updated, 3 unchanged"), "{again}");
    assert_eq!(annotations(&a).len(), 3);

    // Two target sources, two sides; the records keep the text exactly.
    let sides = ok(&db(&a, &["list", "sides", "--json"]));
    assert_eq!(
        serde_json::from_str::<Value>(&sides)
            .expect("json")
            .as_array()
            .map(Vec::len),
        Some(2)
    );
    let stored = annotations(&a);
    assert_eq!(stored[0]["body"]["kind"], "transliteration");
    assert_eq!(stored[1]["body"]["kind"], "reading");
    assert_eq!(stored[2]["body"]["kind"], "comment");
    assert_eq!(
        stored[1]["region"],
        json!({"polygon": [[10, 10], [40, 12.5], [30, 44]]})
    );
    assert_eq!(stored[2]["region"], json!({"box": [5, 6, 70, 80]}));
    // Search by text finds the Unicode.
    let found = ok(&db(
        &a,
        &["list", "annotations", "--text", "ṭup-pí", "--json"],
    ));
    let found: Vec<Value> = serde_json::from_str(&found).expect("json");
    assert_eq!(found.len(), 1);
    assert_eq!(found[0]["body"]["text"].as_str(), Some(AKKADIAN));
    let found = ok(&db(
        &a,
        &["list", "annotations", "--text", "שלום", "--json"],
    ));
    assert_eq!(
        serde_json::from_str::<Vec<Value>>(&found)
            .expect("json")
            .len(),
        1
    );
}

#[test]
fn an_edit_on_import_keeps_the_old_text_in_the_history() {
    let dir = tempfile::tempdir().expect("tmp");
    let file = dir.path().join("t.sqlite");
    let input = dir.path().join("in.json");
    let sel = json!({"type": "FragmentSelector", "value": "xywh=1,2,3,4"});
    write_json(
        &input,
        &annotation("urn:x:1", "img", sel.clone(), "ša₂", "transcribing"),
    );
    ok(&db(
        &file,
        &[
            "import",
            input.to_str().expect("utf-8"),
            "--author",
            "first",
        ],
    ));
    write_json(
        &input,
        &annotation("urn:x:1", "img", sel, "ša₃", "transcribing"),
    );
    let said = ok(&db(
        &file,
        &[
            "import",
            input.to_str().expect("utf-8"),
            "--author",
            "second",
        ],
    ));
    assert!(said.contains("0 new, 1 updated"), "{said}");
    let shown = ok(&db(&file, &["show", "annotation", "urn:x:1", "--json"]));
    let shown: Value = serde_json::from_str(&shown).expect("json");
    assert_eq!(shown["annotation"]["body"]["text"], "ša₃");
    let history = shown["history"].as_array().expect("history");
    assert_eq!(history.len(), 2);
    assert_eq!(history[1]["old"]["body"]["text"], "ša₂");
    assert_eq!(history[1]["new"]["body"]["text"], "ša₃");
    assert_eq!(history[1]["author"], "second");
    let text = ok(&db(&file, &["show", "annotation", "1"]));
    assert!(text.contains("\"ša₂\" -> \"ša₃\""), "{text}");
}

/// Version 1's schema: the plugin's first migration, the same file.
const V1_SCHEMA: &str = include_str!("../../plugins/annotations/migrations/0001.sql");

fn make_v1(path: &Path) {
    let c = rusqlite::Connection::open(path).expect("open");
    c.pragma_update(None, "journal_mode", "WAL").expect("wal");
    c.execute_batch(V1_SCHEMA).expect("v1 schema");
    c.pragma_update(None, "user_version", 1).expect("version");
    let at = "2025-01-01T00:00:00Z";
    let tablet = json!({"id": 1, "museum_number": "BM 92668", "p_number": "P123456",
        "collection_number": "1896,0612.1", "publication": "CT 2 19", "period": "Old Babylonian",
        "genre": "letter", "dimensions_mm": [52.0, 38.5, 21.0], "updated": at});
    let side = json!({"id": 1, "tablet_id": 1, "side": "obverse", "capture_folder": "cap/obv", "updated": at});
    let ann = json!({"id": 1, "side_id": 1, "region": {"polygon": [[10, 10], [40, 12], [30, 44]]},
        "body": {"kind": "transliteration", "text": AKKADIAN, "language": "akk-Latn"}, "updated": at});
    c.execute("INSERT INTO tablets (id, museum_number, p_number, doc, updated) VALUES (1, 'BM 92668', 'P123456', ?1, ?2)",
        rusqlite::params![tablet.to_string(), at]).expect("tablet");
    c.execute(
        "INSERT INTO sides (id, tablet_id, doc, updated) VALUES (1, 1, ?1, ?2)",
        rusqlite::params![side.to_string(), at],
    )
    .expect("side");
    c.execute(
        "INSERT INTO annotations (id, side_id, text, doc, updated) VALUES (1, 1, ?1, ?2, ?3)",
        rusqlite::params![AKKADIAN, ann.to_string(), at],
    )
    .expect("annotation");
    c.execute("INSERT INTO history (table_name, row_id, action, old_doc, new_doc, author, at) VALUES ('annotations', 1, 'insert', NULL, ?1, 'kiosk', ?2)",
        rusqlite::params![ann.to_string(), at]).expect("history");
}

#[test]
fn a_version_1_database_opens_and_upgrades_with_its_data() {
    let dir = tempfile::tempdir().expect("tmp");
    let file = dir.path().join("old.sqlite");
    make_v1(&file);
    let shown = ok(&db(&file, &["show", "tablet", "BM 92668", "--json"]));
    let shown: Value = serde_json::from_str(&shown).expect("json");
    assert_eq!(shown["tablet"]["period"], "Old Babylonian");
    assert_eq!(shown["sides"][0]["side"]["capture_folder"], "cap/obv");
    let ann = &shown["sides"][0]["annotations"][0];
    assert_eq!(ann["body"]["text"].as_str(), Some(AKKADIAN));
    let w3c_id = ann["w3c_id"]
        .as_str()
        .expect("the upgrade gives every annotation a W3C id");
    assert!(
        w3c_id.starts_with("urn:uuid:") && w3c_id.len() == 45,
        "{w3c_id}"
    );

    // The file itself is at version 2, with the new columns filled in.
    let c = rusqlite::Connection::open(&file).expect("open");
    let version: i64 = c
        .query_row("PRAGMA user_version", [], |r| r.get(0))
        .expect("version");
    assert_eq!(version, 2);
    let (coll, publ): (String, String) = c
        .query_row(
            "SELECT collection_number, publication FROM tablets WHERE id = 1",
            [],
            |r| Ok((r.get(0)?, r.get(1)?)),
        )
        .expect("v2 columns");
    assert_eq!((coll.as_str(), publ.as_str()), ("1896,0612.1", "CT 2 19"));
    let col: String = c
        .query_row("SELECT w3c_id FROM annotations WHERE id = 1", [], |r| {
            r.get(0)
        })
        .expect("w3c column");
    assert_eq!(col, w3c_id);
    let source: String = c
        .query_row("SELECT source FROM sides WHERE id = 1", [], |r| r.get(0))
        .expect("source column");
    assert!(source.starts_with("urn:uuid:"));
    drop(c);

    // The v1 history is still there; the new columns are searched; the
    // annotation exports with the id the upgrade gave it.
    let hist = ok(&db(&file, &["show", "annotation", "1", "--json"]));
    let hist: Value = serde_json::from_str(&hist).expect("json");
    assert_eq!(hist["history"][0]["author"], "kiosk");
    let by_p = ok(&db(
        &file,
        &["list", "annotations", "--p-number", "P123456", "--json"],
    ));
    assert_eq!(
        serde_json::from_str::<Vec<Value>>(&by_p)
            .expect("json")
            .len(),
        1
    );
    let page = export(&file, &dir.path().join("out.json"));
    assert_eq!(page["items"][0]["id"].as_str(), Some(w3c_id));
    assert_eq!(
        page["items"][0]["target"]["source"].as_str(),
        Some(source.as_str())
    );
    assert_eq!(page["items"][0]["motivation"], "transcribing");
    // Opening again does not upgrade twice or change the ids.
    let again = export(&file, &dir.path().join("again.json"));
    assert_eq!(page, again);
}

#[test]
fn a_newer_schema_is_refused_and_left_alone() {
    let dir = tempfile::tempdir().expect("tmp");
    let file = dir.path().join("future.sqlite");
    make_v1(&file);
    {
        let c = rusqlite::Connection::open(&file).expect("open");
        c.pragma_update(None, "user_version", 9).expect("version");
        c.pragma_update(None, "journal_mode", "DELETE")
            .expect("no wal");
    }
    let before = std::fs::read(&file).expect("read");
    let out = db(&file, &["list"]);
    assert_one_sentence_error(&out, "schema version 9");
    assert_one_sentence_error(&out, "future.sqlite");
    assert_eq!(std::fs::read(&file).expect("read"), before);
}

#[test]
fn a_damaged_or_foreign_file_gives_one_sentence_and_is_kept_byte_for_byte() {
    let dir = tempfile::tempdir().expect("tmp");
    // Not a database at all.
    let garbage = dir.path().join("garbage.sqlite");
    let bytes: Vec<u8> = (0..8192u32)
        .map(|i| (i.wrapping_mul(2_654_435_761) >> 13) as u8)
        .collect();
    std::fs::write(&garbage, &bytes).expect("write");
    let (x_json, x_csv) = (dir.path().join("x.json"), dir.path().join("x.csv"));
    let (x_json, x_csv) = (
        x_json.to_str().expect("utf-8"),
        x_csv.to_str().expect("utf-8"),
    );
    for args in [
        &["list"][..],
        &["export", "--out", x_json],
        &["tablets", "export", "--out", x_csv],
    ] {
        let out = db(&garbage, args);
        assert_one_sentence_error(&out, "garbage.sqlite");
        assert_one_sentence_error(&out, "not a SQLite database");
        assert_eq!(
            std::fs::read(&garbage).expect("read"),
            bytes,
            "the file is untouched"
        );
    }
    assert!(!dir.path().join("garbage.sqlite-wal").exists());
    assert!(!dir.path().join("x.json").exists() && !dir.path().join("x.csv").exists());

    // A real database with a page overwritten.
    let damaged = dir.path().join("damaged.sqlite");
    let input = dir.path().join("in.json");
    write_json(&input, &sample_page());
    ok(&db(&damaged, &["import", input.to_str().expect("utf-8")]));
    assert!(
        !dir.path().join("damaged.sqlite-wal").exists(),
        "the WAL is checkpointed on exit"
    );
    let mut bytes = std::fs::read(&damaged).expect("read");
    let page_size = usize::from(u16::from_be_bytes([bytes[16], bytes[17]]));
    assert!(bytes.len() >= 3 * page_size);
    for b in &mut bytes[page_size..3 * page_size] {
        *b = 0xA5;
    }
    std::fs::write(&damaged, &bytes).expect("write");
    for args in [
        &["list", "annotations"][..],
        &["import", input.to_str().expect("utf-8")],
    ] {
        let out = db(&damaged, args);
        assert_one_sentence_error(&out, "damaged.sqlite");
        assert_one_sentence_error(&out, "left untouched");
        assert_eq!(
            std::fs::read(&damaged).expect("read"),
            bytes,
            "the file is untouched"
        );
    }
}

#[test]
fn bad_import_files_name_the_item_and_import_nothing() {
    let dir = tempfile::tempdir().expect("tmp");
    let file = dir.path().join("t.sqlite");
    let good = dir.path().join("good.json");
    write_json(&good, &sample_page());
    ok(&db(&file, &["import", good.to_str().expect("utf-8")]));
    let before = export(&file, &dir.path().join("before.json"));

    let ok_item = |id: &str| {
        annotation(
            id,
            "img",
            json!({"type": "FragmentSelector", "value": "xywh=1,2,3,4"}),
            "new ša₂",
            "commenting",
        )
    };
    let mut no_target = ok_item("urn:bad:target");
    no_target.as_object_mut().expect("object").remove("target");
    let unknown_selector = annotation(
        "urn:bad:selector",
        "img",
        json!({"type": "TextQuoteSelector", "exact": "DIŠ"}),
        "x",
        "commenting",
    );
    let mut not_textual = ok_item("urn:bad:body");
    not_textual["body"] = json!({"type": "Image", "id": "https://x/y.png"});
    let percent = annotation(
        "urn:bad:percent",
        "img",
        json!({"type": "FragmentSelector", "value": "xywh=percent:1,2,3,4"}),
        "x",
        "commenting",
    );
    let mut no_source = ok_item("urn:bad:source");
    no_source["target"]
        .as_object_mut()
        .expect("object")
        .remove("source");
    let cases: Vec<(&str, String, Vec<&str>)> = vec![
        ("broken.json", "{\"type\": \"AnnotationPage\",\n \"items\": [\n   {\"id\": 1,,}\n]}".into(), vec!["not valid JSON", "line 3"]),
        ("no_target.json", json!([ok_item("urn:ok:1"), no_target, ok_item("urn:ok:2")]).to_string(), vec!["item 2", "urn:bad:target", "no target"]),
        ("selector.json", json!({"type": "AnnotationPage", "items": [ok_item("urn:ok:1"), ok_item("urn:ok:2"), unknown_selector]}).to_string(), vec!["item 3", "TextQuoteSelector", "not known"]),
        ("body.json", json!({"type": "AnnotationCollection", "first": {"type": "AnnotationPage", "items": [not_textual]}}).to_string(), vec!["item 1", "TextualBody"]),
        ("percent.json", json!([ok_item("urn:ok:1"), percent]).to_string(), vec!["item 2", "percent"]),
        ("source.json", json!([no_source]).to_string(), vec!["item 1", "no `source`"]),
        ("duplicate.json", json!([ok_item("urn:ok:1"), ok_item("urn:ok:1")]).to_string(), vec!["item 2", "same id as item 1"]),
        ("page.json", json!({"type": "AnnotationPage"}).to_string(), vec!["no `items`"]),
        ("manifest.json", json!({"type": "Manifest", "items": []}).to_string(), vec!["Manifest"]),
    ];
    for (name, text, needles) in &cases {
        let path = dir.path().join(name);
        std::fs::write(&path, text).expect("write");
        let out = db(&file, &["import", path.to_str().expect("utf-8")]);
        assert_one_sentence_error(&out, name);
        assert_one_sentence_error(&out, "nothing was imported");
        for n in needles {
            assert_one_sentence_error(&out, n);
        }
        assert_eq!(
            export(&file, &dir.path().join("after.json")),
            before,
            "{name}: nothing was imported"
        );
    }
    // Several bad items: the first is named, the others counted.
    let path = dir.path().join("several.json");
    write_json(
        &path,
        &json!([
            ok_item("urn:ok:1"),
            unknown_selector_of("a"),
            unknown_selector_of("b")
        ]),
    );
    let out = db(&file, &["import", path.to_str().expect("utf-8")]);
    assert_one_sentence_error(&out, "item 2 (id a)");
    assert_one_sentence_error(&out, "1 more items are bad too");
    // An unknown tablet for the new sides: nothing either.
    let path = dir.path().join("fine.json");
    write_json(&path, &json!([ok_item("urn:ok:1")]));
    let out = db(
        &file,
        &[
            "import",
            path.to_str().expect("utf-8"),
            "--tablet",
            "VAT 0000",
        ],
    );
    assert_one_sentence_error(&out, "VAT 0000");
    assert_eq!(export(&file, &dir.path().join("after.json")), before);
}

fn unknown_selector_of(id: &str) -> Value {
    annotation(
        id,
        "img",
        json!({"type": "CssSelector", "value": "#x"}),
        "x",
        "commenting",
    )
}

/// The plugin's `import` itself is one transaction: an item it refuses
/// late in the batch leaves nothing of the earlier ones.
#[test]
fn the_store_imports_all_or_nothing_in_one_transaction() {
    let host = PluginHost::load(&[(
        binary().parent().expect("dir").to_path_buf(),
        Origin::BesideExecutable,
    )]);
    let store = host
        .find(Kind::AnnotationStore, "annotations")
        .expect("plugin");
    let dir = tempfile::tempdir().expect("tmp");
    let file = dir.path().join("t.sqlite");
    let db_s = file.to_str().expect("utf-8");
    let ask = |req: Value| {
        store
            .request(&req.to_string())
            .map(|a| serde_json::from_str::<Value>(&a).expect("json"))
    };
    let rec = |text: &str, region: Value| json!({"source": "img", "record": {"region": region, "body": {"kind": "comment", "text": text}}});
    let e = ask(json!({"version": 1, "db": db_s, "op": "import", "tablets": [{"museum_number": "BM 1"}],
        "annotations": [rec("one", json!({"box": [1, 2, 3, 4]})), rec("two", json!({"box": [1, 2, 3, 4]})), rec("three", json!({"box": [1]}))]}))
        .expect_err("the third is refused");
    assert!(e.message.contains("annotation 3"), "{}", e.message);
    let all = ask(json!({"version": 1, "db": db_s, "op": "dump"})).expect("dump");
    for table in ["tablets", "sides", "annotations"] {
        assert_eq!(
            all[table].as_array().map(Vec::len),
            Some(0),
            "{table}: nothing was written"
        );
    }
    let done = ask(json!({"version": 1, "db": db_s, "op": "import",
        "annotations": [rec("one", json!({"box": [1, 2, 3, 4]})), rec("two", json!({"polygon": [[0, 0], [1, 0], [0, 1]]}))]}))
        .expect("import");
    assert_eq!(done["counts"]["annotations"]["inserted"], 2);
    assert_eq!(
        done["counts"]["sides"]["inserted"], 1,
        "one side for one source"
    );
}

const WRITER_DB: &str = "WEDGELIGHT_TEST_WRITER_DB";
const WRITES: usize = 50;

/// Run only as a child of the concurrency test: one writer process.
#[test]
#[ignore = "a child process of concurrent_writers_in_separate_processes_lose_nothing"]
fn writer_process() {
    let Ok(db_s) = std::env::var(WRITER_DB) else {
        return;
    };
    let who = std::env::var("WEDGELIGHT_TEST_WRITER").expect("writer name");
    let host = PluginHost::load(&[(
        binary().parent().expect("dir").to_path_buf(),
        Origin::BesideExecutable,
    )]);
    let store = host
        .find(Kind::AnnotationStore, "annotations")
        .expect("plugin");
    let ask = |req: Value| -> Value {
        serde_json::from_str(
            &store
                .request(&req.to_string())
                .unwrap_or_else(|e| panic!("{who}: {}", e.message)),
        )
        .expect("json")
    };
    // The first write finds or makes the one side of this source.
    let first = ask(
        json!({"version": 1, "db": db_s, "op": "import", "author": who, "annotations": [
        {"source": "https://x/obverse.jpg", "record": {"region": {"box": [0, 0, 1, 1]}, "body": {"kind": "reading", "text": format!("{who}-0")}}}]}),
    );
    let id = first["annotation_ids"][0].as_i64().expect("id");
    let side =
        ask(json!({"version": 1, "db": db_s, "op": "get", "table": "annotations", "id": id}))
            ["record"]["side_id"]
            .clone();
    for i in 1..WRITES {
        ask(
            json!({"version": 1, "db": db_s, "op": "put_annotation", "author": who,
            "annotation": {"side_id": side, "region": {"box": [i, 0, 1, 1]}, "body": {"kind": "reading", "text": format!("{who}-{i}")}}}),
        );
        // Everyone also edits one shared annotation: every edit is in the history.
        if i % 10 == 0 {
            let shared =
                ask(json!({"version": 1, "db": db_s, "op": "list_annotations", "text": "shared"}));
            if let Some(rec) = shared["records"].get(0) {
                let mut rec = rec.clone();
                rec["body"]["text"] = Value::from(format!("shared by {who} at {i}"));
                ask(
                    json!({"version": 1, "db": db_s, "op": "put_annotation", "author": who, "annotation": rec}),
                );
            }
        }
    }
}

#[test]
fn concurrent_writers_in_separate_processes_lose_nothing() {
    let dir = tempfile::tempdir().expect("tmp");
    let file = dir.path().join("shared.sqlite");
    // The shared annotation, on its own side.
    let seed = dir.path().join("seed.json");
    write_json(
        &seed,
        &annotation(
            "urn:shared",
            "https://x/reverse.jpg",
            json!({"type": "FragmentSelector", "value": "xywh=1,1,9,9"}),
            "shared",
            "commenting",
        ),
    );
    ok(&db(&file, &["import", seed.to_str().expect("utf-8")]));
    // CLI imports running alongside: 3 processes x 20 annotations each.
    let cli_files: Vec<PathBuf> = (0..3)
        .map(|p| {
            let path = dir.path().join(format!("cli{p}.json"));
            let items: Vec<Value> = (0..20)
                .map(|i| {
                    annotation(
                        &format!("urn:cli:{p}:{i}"),
                        "https://x/obverse.jpg",
                        json!({"type": "FragmentSelector", "value": format!("xywh={i},{p},5,5")}),
                        &format!("cli {p} {i} ša₂"),
                        "transcribing",
                    )
                })
                .collect();
            write_json(&path, &Value::from(items));
            path
        })
        .collect();
    let started = std::time::Instant::now();
    let exe = std::env::current_exe().expect("test binary");
    // The test's name in this binary: the module's path without the crate.
    let writer_test = match module_path!().split_once("::") {
        Some((_, module)) => format!("{module}::writer_process"),
        None => "writer_process".to_owned(),
    };
    let writers: Vec<std::process::Child> = (0..4)
        .map(|w| {
            Command::new(&exe)
                .args([
                    writer_test.as_str(),
                    "--exact",
                    "--ignored",
                    "--test-threads=1",
                    "--nocapture",
                ])
                .env(WRITER_DB, &file)
                .env("WEDGELIGHT_TEST_WRITER", format!("writer{w}"))
                .stdout(std::process::Stdio::piped())
                .stderr(std::process::Stdio::piped())
                .spawn()
                .expect("start a writer")
        })
        .collect();
    let importers: Vec<std::process::Child> = cli_files
        .iter()
        .map(|f| {
            Command::new(binary())
                .args([
                    OsString::from("db"),
                    "--db".into(),
                    file.clone().into(),
                    "import".into(),
                    f.into(),
                ])
                .stdout(std::process::Stdio::null())
                .stderr(std::process::Stdio::piped())
                .spawn()
                .expect("start an import")
        })
        .collect();
    for child in writers.into_iter().chain(importers) {
        let out = child.wait_with_output().expect("wait");
        assert!(
            out.status.success(),
            "a writer failed: {} {}",
            String::from_utf8_lossy(&out.stdout),
            String::from_utf8_lossy(&out.stderr)
        );
    }
    let elapsed = started.elapsed();
    let all = annotations(&file);
    let texts: std::collections::HashSet<String> = all
        .iter()
        .filter_map(|a| a["body"]["text"].as_str().map(str::to_owned))
        .collect();
    for w in 0..4 {
        for i in 0..WRITES {
            assert!(
                texts.contains(&format!("writer{w}-{i}")),
                "writer{w}-{i} was lost"
            );
        }
    }
    for p in 0..3 {
        for i in 0..20 {
            assert!(
                texts.contains(&format!("cli {p} {i} ša₂")),
                "cli {p} {i} was lost"
            );
        }
    }
    assert_eq!(
        all.len(),
        1 + 4 * WRITES + 3 * 20,
        "every write is there, once"
    );
    // One side for the shared source, made by whichever writer came first.
    let sides: Vec<Value> =
        serde_json::from_str(&ok(&db(&file, &["list", "sides", "--json"]))).expect("json");
    assert_eq!(sides.len(), 2, "{sides:?}");
    // Every edit of the shared annotation is in its history.
    let shown: Value = serde_json::from_str(&ok(&db(
        &file,
        &["show", "annotation", "urn:shared", "--json"],
    )))
    .expect("json");
    assert_eq!(shown["history"].as_array().map(Vec::len), Some(1 + 4 * 4));
    eprintln!(
        "{} annotations from 7 concurrent processes in {:.2} s",
        all.len() - 1,
        elapsed.as_secs_f64()
    );
}

#[test]
fn writers_opening_a_new_database_at_once_make_it_once() {
    let dir = tempfile::tempdir().expect("tmp");
    let file = dir.path().join("new.sqlite");
    let children: Vec<std::process::Child> = (0..4)
        .map(|p| {
            let path = dir.path().join(format!("in{p}.json"));
            let items: Vec<Value> = (0..5)
                .map(|i| {
                    annotation(
                        &format!("urn:new:{p}:{i}"),
                        "https://x/obverse.jpg",
                        json!({"type": "FragmentSelector", "value": "xywh=0,0,5,5"}),
                        &format!("{p}/{i}"),
                        "commenting",
                    )
                })
                .collect();
            write_json(&path, &Value::from(items));
            Command::new(binary())
                .args([
                    OsString::from("db"),
                    "--db".into(),
                    file.clone().into(),
                    "import".into(),
                    path.into(),
                ])
                .stdout(std::process::Stdio::null())
                .stderr(std::process::Stdio::piped())
                .spawn()
                .expect("start an import")
        })
        .collect();
    for child in children {
        let out = child.wait_with_output().expect("wait");
        assert!(
            out.status.success(),
            "an import failed: {}",
            String::from_utf8_lossy(&out.stderr)
        );
    }
    assert_eq!(annotations(&file).len(), 20);
    let sides: Vec<Value> =
        serde_json::from_str(&ok(&db(&file, &["list", "sides", "--json"]))).expect("json");
    assert_eq!(sides.len(), 1, "one side for the one source");
}

#[test]
fn tablet_records_survive_a_csv_round_trip_and_a_partial_update() {
    let dir = tempfile::tempdir().expect("tmp");
    let (a, b) = (dir.path().join("a.sqlite"), dir.path().join("b.sqlite"));
    let csv = "museum_number,collection_number,p_number,publication,provenience,period,genre,medium,seal,height_mm,width_mm,thickness_mm,notes\r\n\
        BM 92668,\"1896,0612.1\",P123456,CT 2 19,Sippar (Abu Habbah),Old Babylonian,letter,clay,\"none, but a \"\"ghost\"\" impression\",52,38.5,21,\"two\nlines: ᵈUTU ša₂ ṭup-pí ḫa-ṣi-ir ₃\"\r\n\
        VAT 8873,,,,,Neo-Assyrian,,,,,,,\" 📜 שלום \"\r\n";
    let input = dir.path().join("in.csv");
    std::fs::write(&input, csv).expect("write");
    let said = ok(&db(
        &a,
        &["tablets", "import", input.to_str().expect("utf-8")],
    ));
    assert!(said.contains("2 new"), "{said}");
    let out_a = dir.path().join("a.csv");
    ok(&db(
        &a,
        &["tablets", "export", "--out", out_a.to_str().expect("utf-8")],
    ));
    assert_eq!(std::fs::read_to_string(&out_a).expect("a.csv"), csv);
    let shown: Value =
        serde_json::from_str(&ok(&db(&a, &["show", "tablet", "BM 92668", "--json"])))
            .expect("json");
    let t = &shown["tablet"];
    assert_eq!(t["seal"], "none, but a \"ghost\" impression");
    assert_eq!(t["dimensions_mm"], json!([52.0, 38.5, 21.0]));
    assert_eq!(t["notes"], "two\nlines: ᵈUTU ša₂ ṭup-pí ḫa-ṣi-ir ₃");
    // Into a fresh database and out: the same bytes.
    ok(&db(
        &b,
        &["tablets", "import", out_a.to_str().expect("utf-8")],
    ));
    let out_b = dir.path().join("b.csv");
    ok(&db(
        &b,
        &["tablets", "export", "--out", out_b.to_str().expect("utf-8")],
    ));
    assert_eq!(
        std::fs::read(&out_a).expect("a"),
        std::fs::read(&out_b).expect("b")
    );
    // Search by museum number and P-number.
    let by_p: Vec<Value> =
        serde_json::from_str(&ok(&db(&a, &["list", "--p-number", "P123456", "--json"])))
            .expect("json");
    assert_eq!(by_p.len(), 1);
    assert_eq!(by_p[0]["museum_number"], "BM 92668");
    let listed = ok(&db(&a, &["list", "--museum-number", "VAT 8873"]));
    assert!(
        listed.contains("Neo-Assyrian") && !listed.contains("BM 92668"),
        "{listed}"
    );

    // A file with fewer columns updates only those; the old record is kept in the history.
    let part = dir.path().join("part.csv");
    std::fs::write(&part, "museum_number,genre,notes\nBM 92668,school text,\n").expect("write");
    let said = ok(&db(
        &a,
        &[
            "tablets",
            "import",
            part.to_str().expect("utf-8"),
            "--author",
            "editor",
        ],
    ));
    assert!(said.contains("0 new, 1 updated"), "{said}");
    let t: Value = serde_json::from_str(&ok(&db(&a, &["show", "tablet", "BM 92668", "--json"])))
        .expect("json");
    assert_eq!(t["tablet"]["genre"], "school text");
    assert_eq!(t["tablet"]["period"], "Old Babylonian");
    assert!(
        t["tablet"].get("notes").is_none(),
        "an empty cell clears its field"
    );

    // Bad CSV: the line is named, nothing is imported.
    for (name, text, needle) in [
        (
            "quote.csv",
            "museum_number,notes\nBM 1,fine\nBM 2,\"never closed\n",
            "line 3",
        ),
        ("column.csv", "museum_number,colour\nBM 1,red\n", "colour"),
        (
            "number.csv",
            "museum_number,height_mm\nBM 1,12\nBM 2,tall\n",
            "line 3",
        ),
        (
            "missing.csv",
            "museum_number,genre\nBM 1,letter\n,letter\n",
            "no museum_number",
        ),
        (
            "fields.csv",
            "museum_number,genre\nBM 1,letter,extra\n",
            "3 fields",
        ),
        ("twice.csv", "museum_number\nBM 1\nBM 1\n", "line 2 already"),
    ] {
        let path = dir.path().join(name);
        std::fs::write(&path, text).expect("write");
        let out = db(&a, &["tablets", "import", path.to_str().expect("utf-8")]);
        assert_one_sentence_error(&out, name);
        assert_one_sentence_error(&out, needle);
        assert_one_sentence_error(&out, "nothing was imported");
        let listed: Vec<Value> =
            serde_json::from_str(&ok(&db(&a, &["list", "--json"]))).expect("json");
        assert_eq!(listed.len(), 2, "{name}: nothing was imported");
    }
}

#[test]
fn show_lists_a_tablet_with_its_sides_and_annotations() {
    let dir = tempfile::tempdir().expect("tmp");
    let file = dir.path().join("t.sqlite");
    let csv = dir.path().join("t.csv");
    std::fs::write(
        &csv,
        "museum_number,p_number,period\nBM 92668,P123456,Old Babylonian\n",
    )
    .expect("write");
    ok(&db(
        &file,
        &["tablets", "import", csv.to_str().expect("utf-8")],
    ));
    let input = dir.path().join("in.json");
    write_json(&input, &sample_page());
    let said = ok(&db(
        &file,
        &[
            "import",
            input.to_str().expect("utf-8"),
            "--tablet",
            "BM 92668",
        ],
    ));
    assert!(said.contains("2 new sides, 0 new tablets"), "{said}");
    let text = ok(&db(&file, &["show", "tablet", "BM 92668"]));
    assert!(text.contains("period: Old Babylonian"), "{text}");
    assert!(
        text.contains(AKKADIAN) && text.contains("transliteration"),
        "{text}"
    );
    assert_eq!(text.matches("Side ").count(), 2, "{text}");
    let by_museum: Vec<Value> = serde_json::from_str(&ok(&db(
        &file,
        &[
            "list",
            "annotations",
            "--museum-number",
            "BM 92668",
            "--json",
        ],
    )))
    .expect("json");
    assert_eq!(by_museum.len(), 3);
    let none = ok(&db(
        &file,
        &["list", "annotations", "--museum-number", "BM 1"],
    ));
    assert!(none.contains("(none)"), "{none}");
    let out = db(&file, &["show", "tablet", "VAT 1"]);
    assert_one_sentence_error(&out, "no tablet with museum number or id \"VAT 1\"");
}
