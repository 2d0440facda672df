//! `wedgelight db --db FILE ...`: the annotation database through its
//! plugin (`annotations`): W3C Web Annotation import and export, tablet
//! records as CSV, listing and showing records.
//!
//! Imports are all or nothing: every item is checked first, then all are
//! written in one transaction; one bad item and nothing is written.

use std::collections::{HashMap, HashSet};
use std::path::{Path, PathBuf};

use clap::{Subcommand, ValueEnum};
use serde_json::{json, Map, Value};
use wedgelight_plugin_api::store::{
    AnnotationQuery, HistoryEntry, Import, ImportAnnotation, Table, TabletQuery,
};

use crate::cli::PluginArgs;
use wedgelight_core::store::{
    self as store_client, id_of, open_store, record_id, Store, StoreError,
};
use wedgelight_core::{csv, w3c};

use crate::CliError;

#[derive(Debug, Clone, clap::Args)]
pub struct DbArgs {
    /// The annotation database (SQLite): made if missing, upgraded if older.
    #[arg(long, value_name = "FILE")]
    pub db: PathBuf,
    #[command(flatten)]
    pub plugins: PluginArgs,
    #[command(subcommand)]
    pub command: DbCommand,
}

#[derive(Debug, Clone, Subcommand)]
pub enum DbCommand {
    /// Reads W3C Web Annotation JSON (an annotation, an array, an
    /// AnnotationPage or an AnnotationCollection); all items or none.
    Import {
        file: PathBuf,
        /// Museum number of the tablet that gets the sides made for new
        /// target sources (otherwise each new source gets a new tablet).
        #[arg(long, value_name = "MUSEUM_NUMBER")]
        tablet: Option<String>,
        /// Who imports, for the edit history.
        #[arg(long)]
        author: Option<String>,
    },
    /// Writes every annotation as W3C Web Annotation JSON (an AnnotationPage).
    Export {
        #[arg(long, value_name = "FILE")]
        out: PathBuf,
    },
    /// Tablet records as CSV: `tablets import FILE`, `tablets export --out FILE`.
    #[command(subcommand)]
    Tablets(TabletsCommand),
    /// Lists tablets, sides or annotations, optionally filtered.
    List {
        #[arg(value_enum, default_value_t = ListWhat::Tablets)]
        what: ListWhat,
        /// Annotations of this side (its id).
        #[arg(long, value_name = "ID")]
        side: Option<i64>,
        /// Annotations (or tablets) whose text holds this.
        #[arg(long)]
        text: Option<String>,
        #[arg(long = "museum-number")]
        museum_number: Option<String>,
        #[arg(long = "p-number")]
        p_number: Option<String>,
        /// As JSON.
        #[arg(long)]
        json: bool,
    },
    /// A tablet (museum number or id) with its sides and annotations, or an
    /// annotation (id or W3C id) with its history.
    Show {
        #[arg(value_enum)]
        what: ShowWhat,
        key: String,
        /// As JSON.
        #[arg(long)]
        json: bool,
    },
}

#[derive(Debug, Clone, Subcommand)]
pub enum TabletsCommand {
    /// Reads tablet records from CSV with a header row; matched by museum number; all rows or none.
    Import {
        file: PathBuf,
        #[arg(long)]
        author: Option<String>,
    },
    /// Writes every tablet record as CSV.
    Export {
        #[arg(long, value_name = "FILE")]
        out: PathBuf,
    },
}

#[derive(Debug, Clone, Copy, PartialEq, Eq, ValueEnum)]
pub enum ListWhat {
    Tablets,
    Sides,
    Annotations,
}

#[derive(Debug, Clone, Copy, PartialEq, Eq, ValueEnum)]
pub enum ShowWhat {
    Tablet,
    Annotation,
}

/// The CSV columns of a tablet record, in the order written.
pub const TABLET_COLUMNS: [&str; 13] = [
    "museum_number",
    "collection_number",
    "p_number",
    "publication",
    "provenience",
    "period",
    "genre",
    "medium",
    "seal",
    "height_mm",
    "width_mm",
    "thickness_mm",
    "notes",
];

/// Columns 9..12: `dimensions_mm` `[height, width, thickness]`.
const DIMENSION_COLUMNS: std::ops::Range<usize> = 9..12;

impl From<StoreError> for CliError {
    fn from(e: StoreError) -> Self {
        Self::new(e.to_string())
    }
}

/// The database `db`, opened (made or upgraded) through the annotation store plugin.
/// Runs one `db` command.
pub fn run(args: &DbArgs) -> Result<(), CliError> {
    let host = args.plugins.host();
    let store = open_store(&host, &args.db)?;
    match &args.command {
        DbCommand::Import {
            file,
            tablet,
            author,
        } => import(&store, file, tablet.as_deref(), author.as_deref()),
        DbCommand::Export { out } => export(&store, out),
        DbCommand::Tablets(TabletsCommand::Import { file, author }) => {
            import_tablets(&store, file, author.as_deref())
        }
        DbCommand::Tablets(TabletsCommand::Export { out }) => export_tablets(&store, out),
        DbCommand::List {
            what,
            side,
            text,
            museum_number,
            p_number,
            json,
        } => {
            let filters = AnnotationQuery {
                side_id: *side,
                text: text.clone(),
                museum_number: museum_number.clone(),
                p_number: p_number.clone(),
                w3c_id: None,
            };
            list(&store, *what, filters, *json)
        }
        DbCommand::Show { what, key, json } => match what {
            ShowWhat::Tablet => show_tablet(&store, key, *json),
            ShowWhat::Annotation => show_annotation(&store, key, *json),
        },
    }
}

/// The largest import read whole: some 10^5 annotations with their text.
const MAX_IMPORT_BYTES: u64 = 512 << 20;

fn read_text(file: &Path) -> Result<String, CliError> {
    // Size-capped, and a device or FIFO refused: `/dev/zero` would be read
    // until memory runs out.
    let bytes = wedgelight_processing::small_file::read(file, MAX_IMPORT_BYTES)
        .map_err(|e| CliError::new(format!("{} {e}.", file.display())))?;
    String::from_utf8(bytes).map_err(|_| {
        CliError::new(format!(
            "{} cannot be read: it is not UTF-8 text.",
            file.display()
        ))
    })
}

/// Replaces `path` whole through the shared atomic writer: a reader never
/// sees half a file, and a power cut leaves the old one or the new one.
/// Writes an export the user named; never over the database it is read
/// from (nor its journal files).
fn write_atomic(store: &Store<'_>, path: &Path, text: &str) -> Result<(), CliError> {
    let db = store.db();
    let inputs: Vec<_> = ["", "-wal", "-shm", "-journal"]
        .iter()
        .map(|end| wedgelight_core::outputs::InputFile {
            path: PathBuf::from(format!("{db}{end}")),
            what: "the annotation database".into(),
        })
        .collect();
    Ok(wedgelight_core::outputs::write_named(path, &inputs, |t| {
        std::fs::write(t, text)
    })?)
}

fn import(
    store: &Store<'_>,
    file: &Path,
    tablet: Option<&str>,
    author: Option<&str>,
) -> Result<(), CliError> {
    let name = file.display();
    let none = "nothing was imported (an import is all or nothing)";
    let text = read_text(file)?;
    let doc: Value = serde_json::from_str(&text)
        .map_err(|e| CliError::new(format!("{name} is not valid JSON ({e}); {none}")))?;
    let items = w3c::items(&doc).map_err(|e| CliError::new(format!("{name}: {e}; {none}")))?;
    let mut bad = Vec::new();
    let mut good = Vec::with_capacity(items.len());
    let mut ids: HashMap<&str, usize> = HashMap::new();
    for (i, item) in items.iter().enumerate() {
        let id = w3c::item_id(item);
        let label = match id {
            Some(id) => format!("item {} (id {id})", i + 1),
            None => format!("item {}", i + 1),
        };
        if let Some(first) = id.and_then(|id| ids.insert(id, i + 1)) {
            bad.push(format!("{label} has the same id as item {first}"));
            continue;
        }
        match w3c::from_w3c(item) {
            Ok(a) => good.push(ImportAnnotation::new(a.source, a.record)),
            Err(e) => bad.push(format!("{label}: {e}")),
        }
    }
    if let Some(first) = bad.first() {
        let more = match bad.len() {
            1 => String::new(),
            n => format!(" ({} more items are bad too)", n - 1),
        };
        return Err(CliError::new(format!("{name}: {first}{more}; {none}")));
    }
    let tablet_id = match tablet {
        Some(key) => record_id(&store_client::tablet(store, key)?),
        None => None,
    };
    let req = Import {
        annotations: good,
        tablet_id,
        author: author.map(str::to_owned),
        ..Import::default()
    };
    let answer = store
        .import(req)
        .map_err(|e| CliError::new(format!("{name}: {e}; {none}")))?;
    let annotations = answer.counts(Table::Annotations);
    println!(
        "Imported {} annotations from {name} into {}: {} new, {} updated, {} unchanged; {} new sides, {} new tablets.",
        items.len(),
        store.db(),
        annotations.inserted,
        annotations.updated,
        annotations.unchanged,
        answer.counts(Table::Sides).inserted,
        answer.counts(Table::Tablets).inserted,
    );
    Ok(())
}

/// The IRI a side's annotations target.
fn side_source(side: &Value) -> String {
    side.get("source").and_then(Value::as_str).map_or_else(
        || format!("urn:wedgelight:side:{}", side["id"]),
        str::to_owned,
    )
}

fn export(store: &Store<'_>, out: &Path) -> Result<(), CliError> {
    let dump = store.dump()?;
    let sources: HashMap<i64, String> = dump
        .sides
        .iter()
        .filter_map(|s| Some((s["id"].as_i64()?, side_source(s))))
        .collect();
    let items: Vec<Value> = dump
        .annotations
        .iter()
        .map(|a| {
            let source = a["side_id"]
                .as_i64()
                .and_then(|s| sources.get(&s).cloned())
                .unwrap_or_else(|| format!("urn:wedgelight:side:{}", a["side_id"]));
            w3c::to_w3c(a, &source)
        })
        .collect();
    let n = items.len();
    let text = serde_json::to_string_pretty(&w3c::page(items))
        .map_err(|e| CliError::new(format!("{} cannot be written: {e}", out.display())))?;
    write_atomic(store, out, &(text + "\n"))?;
    println!("Wrote {n} annotations to {}.", out.display());
    Ok(())
}

fn cell(v: Option<&Value>) -> String {
    match v {
        None | Some(Value::Null) => String::new(),
        Some(Value::String(s)) => s.clone(),
        // `52`, not `52.0`: lengths read back as they were written.
        Some(Value::Number(n)) => n.as_f64().map_or_else(|| n.to_string(), |x| format!("{x}")),
        Some(other) => other.to_string(),
    }
}

/// A tablet record as CSV fields, in [`TABLET_COLUMNS`] order.
#[must_use]
pub fn tablet_row(t: &Value) -> Vec<String> {
    TABLET_COLUMNS
        .iter()
        .enumerate()
        .map(|(i, col)| {
            if DIMENSION_COLUMNS.contains(&i) {
                cell(t.pointer(&format!("/dimensions_mm/{}", i - DIMENSION_COLUMNS.start)))
            } else {
                cell(t.get(*col))
            }
        })
        .collect()
}

/// One CSV row (under `header`) to a tablet record; an empty cell clears
/// its field.
fn row_tablet(header: &[usize], fields: &[String]) -> Result<Value, String> {
    let mut t = Map::new();
    let mut dims: [Option<Value>; 3] = [None, None, None];
    for (&col, f) in header.iter().zip(fields) {
        let name = TABLET_COLUMNS[col];
        if DIMENSION_COLUMNS.contains(&col) {
            let v = if f.trim().is_empty() {
                Value::Null
            } else {
                let x = f
                    .trim()
                    .parse::<f64>()
                    .ok()
                    .filter(|x| x.is_finite() && *x >= 0.0)
                    .ok_or_else(|| {
                        format!("column {name} holds {f:?}, not a length in millimetres")
                    })?;
                Value::from(x)
            };
            dims[col - DIMENSION_COLUMNS.start] = Some(v);
        } else {
            let v = if f.is_empty() {
                Value::Null
            } else {
                Value::from(f.as_str())
            };
            t.insert(name.into(), v);
        }
    }
    if dims.iter().any(Option::is_some) {
        let v: Vec<Value> = dims.into_iter().map(Option::unwrap_or_default).collect();
        let all_empty = v.iter().all(Value::is_null);
        t.insert(
            "dimensions_mm".into(),
            if all_empty {
                Value::Null
            } else {
                Value::from(v)
            },
        );
    }
    if t.get("museum_number").and_then(Value::as_str).is_none() {
        return Err("it has no museum_number".into());
    }
    Ok(Value::Object(t))
}

fn import_tablets(store: &Store<'_>, file: &Path, author: Option<&str>) -> Result<(), CliError> {
    let name = file.display();
    let none = "nothing was imported (an import is all or nothing)";
    let text = read_text(file)?;
    let rows = csv::parse(&text)
        .map_err(|e| CliError::new(format!("{name} is not valid CSV ({e}); {none}")))?;
    let Some(((_, head), body)) = rows.split_first() else {
        return Err(CliError::new(format!(
            "{name} is empty; a header row ({}) is needed",
            TABLET_COLUMNS.join(",")
        )));
    };
    let mut header = Vec::with_capacity(head.len());
    for h in head {
        let col = TABLET_COLUMNS
            .iter()
            .position(|c| *c == h.trim())
            .ok_or_else(|| {
                CliError::new(format!(
                    "{name}: header column {h:?} is not known (known: {}); {none}",
                    TABLET_COLUMNS.join(", ")
                ))
            })?;
        if header.contains(&col) {
            return Err(CliError::new(format!(
                "{name}: header column {h:?} appears twice; {none}"
            )));
        }
        header.push(col);
    }
    if !header.contains(&0) {
        return Err(CliError::new(format!(
            "{name}: the header has no museum_number column; {none}"
        )));
    }
    let mut tablets = Vec::with_capacity(body.len());
    let mut seen: HashMap<String, usize> = HashMap::new();
    for (line, fields) in body {
        let at = |e: String| CliError::new(format!("{name}: the row on line {line}: {e}; {none}"));
        if fields.len() != header.len() {
            return Err(at(format!(
                "it has {} fields, the header {}",
                fields.len(),
                header.len()
            )));
        }
        let t = row_tablet(&header, fields).map_err(at)?;
        let m = cell(t.get("museum_number"));
        if let Some(first) = seen.insert(m.clone(), *line) {
            return Err(at(format!(
                "museum number {m:?} is on line {first} already"
            )));
        }
        tablets.push(t);
    }
    let count = tablets.len();
    let req = Import {
        tablets,
        author: author.map(str::to_owned),
        merge: true,
        ..Import::default()
    };
    let answer = store
        .import(req)
        .map_err(|e| CliError::new(format!("{name}: {e}; {none}")))?;
    let c = answer.counts(Table::Tablets);
    println!(
        "Imported {count} tablets from {name} into {}: {} new, {} updated, {} unchanged.",
        store.db(),
        c.inserted,
        c.updated,
        c.unchanged
    );
    Ok(())
}

fn export_tablets(store: &Store<'_>, out: &Path) -> Result<(), CliError> {
    let tablets = store.find_tablets(TabletQuery::default())?;
    let mut text = String::new();
    csv::write_row(&mut text, &TABLET_COLUMNS);
    for t in &tablets {
        let row = tablet_row(t);
        let refs: Vec<&str> = row.iter().map(String::as_str).collect();
        csv::write_row(&mut text, &refs);
    }
    write_atomic(store, out, &text)?;
    println!("Wrote {} tablets to {}.", tablets.len(), out.display());
    Ok(())
}

fn one_line(s: &str) -> String {
    s.replace(['\n', '\r'], " ")
}

fn field(v: &Value, key: &str) -> String {
    match cell(v.get(key)) {
        s if s.is_empty() => "-".into(),
        s => one_line(&s),
    }
}

fn region_text(a: &Value) -> String {
    let nums = |v: &Value| -> String {
        v.as_array()
            .map(|xs| {
                xs.iter()
                    .map(Value::to_string)
                    .collect::<Vec<_>>()
                    .join(",")
            })
            .unwrap_or_default()
    };
    if let Some(b) = a.pointer("/region/box") {
        format!("box {}", nums(b))
    } else if let Some(p) = a.pointer("/region/polygon").and_then(Value::as_array) {
        format!("polygon of {} points", p.len())
    } else {
        "no region".into()
    }
}

fn annotation_line(a: &Value) -> String {
    let lang = a
        .pointer("/body/language")
        .and_then(Value::as_str)
        .map(|l| format!(" [{l}]"))
        .unwrap_or_default();
    format!(
        "{:>5}  side {:<4} {:<15} {:<24} {}{lang}",
        field(a, "id"),
        field(a, "side_id"),
        a.pointer("/body/kind")
            .and_then(Value::as_str)
            .unwrap_or("-"),
        region_text(a),
        one_line(
            a.pointer("/body/text")
                .and_then(Value::as_str)
                .unwrap_or("")
        ),
    )
}

fn print_json(v: &Value) -> Result<(), CliError> {
    let text = serde_json::to_string_pretty(v)
        .map_err(|e| CliError::new(format!("the answer cannot be written as JSON: {e}")))?;
    println!("{text}");
    Ok(())
}

fn list(
    store: &Store<'_>,
    what: ListWhat,
    filters: AnnotationQuery,
    json: bool,
) -> Result<(), CliError> {
    let records = match what {
        ListWhat::Annotations => store.list_annotations(filters)?,
        ListWhat::Tablets | ListWhat::Sides => {
            if filters.side_id.is_some() {
                return Err(CliError::usage(
                    "--side filters annotations; use `list annotations --side ID`",
                ));
            }
            let tablets = store.find_tablets(TabletQuery {
                museum_number: filters.museum_number,
                p_number: filters.p_number,
                text: filters.text,
                collection_number: None,
            })?;
            if what == ListWhat::Tablets {
                tablets
            } else {
                let mut sides = Vec::new();
                for t in &tablets {
                    sides.extend(store.list_sides(record_id(t))?);
                }
                sides
            }
        }
    };
    if json {
        return print_json(&Value::from(records));
    }
    for r in &records {
        match what {
            ListWhat::Tablets => println!(
                "{:>5}  {:<16} {:<9} {:<20} {:<16} {}",
                field(r, "id"),
                field(r, "museum_number"),
                field(r, "p_number"),
                field(r, "period"),
                field(r, "genre"),
                field(r, "provenience"),
            ),
            ListWhat::Sides => println!(
                "{:>5}  tablet {:<4} {:<8} {}",
                field(r, "id"),
                field(r, "tablet_id"),
                field(r, "side"),
                field(r, "source"),
            ),
            ListWhat::Annotations => println!("{}", annotation_line(r)),
        }
    }
    if records.is_empty() {
        println!("(none)");
    }
    Ok(())
}

fn show_tablet(store: &Store<'_>, key: &str, json: bool) -> Result<(), CliError> {
    let tablet = store_client::tablet(store, key)?;
    let mut sides = Vec::new();
    for side in store.list_sides(record_id(&tablet))? {
        let side_id = id_of(store, &side, "side")?;
        let captures = store.list_captures(side_id)?;
        let annotations = store.side_annotations(side_id)?;
        sides.push(json!({ "side": side, "captures": captures, "annotations": annotations }));
    }
    if json {
        return print_json(&json!({ "tablet": tablet, "sides": sides }));
    }
    println!("Tablet {}", field(&tablet, "id"));
    let mut shown: HashSet<&str> = HashSet::from(["id"]);
    for col in TABLET_COLUMNS
        .iter()
        .filter(|c| !c.ends_with("_mm"))
        .chain(&["dimensions_mm", "updated"])
    {
        shown.insert(col);
        if tablet.get(*col).is_some_and(|v| !v.is_null()) {
            println!("  {col}: {}", field(&tablet, col));
        }
    }
    if let Some(obj) = tablet.as_object() {
        for (k, _) in obj.iter().filter(|(k, _)| !shown.contains(k.as_str())) {
            println!("  {k}: {}", field(&tablet, k));
        }
    }
    for s in &sides {
        let side = &s["side"];
        println!(
            "Side {} ({}): source {}, capture folder {}",
            field(side, "id"),
            field(side, "side"),
            field(side, "source"),
            field(side, "capture_folder")
        );
        for c in s["captures"].as_array().into_iter().flatten() {
            println!(
                "  capture {}: dome {}, calibration {}, date {}, operator {}",
                field(c, "id"),
                field(c, "dome"),
                field(c, "calibration"),
                field(c, "date"),
                field(c, "operator")
            );
        }
        for a in s["annotations"].as_array().into_iter().flatten() {
            println!("  {}", annotation_line(a));
        }
    }
    Ok(())
}

fn show_annotation(store: &Store<'_>, key: &str, json: bool) -> Result<(), CliError> {
    let by_w3c = store.list_annotations(AnnotationQuery {
        w3c_id: Some(key.to_owned()),
        ..AnnotationQuery::default()
    })?;
    let found = match by_w3c.into_iter().next() {
        Some(a) => Some(a),
        None => match key.parse::<i64>() {
            Ok(id) => store.get(Table::Annotations, id)?,
            Err(_) => None,
        },
    };
    let a = found.ok_or_else(|| {
        CliError::new(format!(
            "{} has no annotation with id or W3C id {key:?}",
            store.db()
        ))
    })?;
    let entries = store.history(Table::Annotations, id_of(store, &a, "annotation")?)?;
    if json {
        return print_json(&json!({ "annotation": a, "history": entries }));
    }
    println!("Annotation {} ({})", field(&a, "id"), field(&a, "w3c_id"));
    println!("  side: {}", field(&a, "side_id"));
    println!(
        "  {}: {}",
        a.pointer("/body/kind")
            .and_then(Value::as_str)
            .unwrap_or("text"),
        one_line(
            a.pointer("/body/text")
                .and_then(Value::as_str)
                .unwrap_or("")
        )
    );
    if let Some(l) = a.pointer("/body/language").and_then(Value::as_str) {
        println!("  language: {l}");
    }
    println!("  region: {}", region_text(&a));
    for key in ["author", "created", "updated", "light"] {
        if a.get(key).is_some() {
            println!("  {key}: {}", field(&a, key));
        }
    }
    println!("History:");
    for e in &entries {
        println!("  {}", history_line(e));
    }
    Ok(())
}

/// One edit: when, what, by whom, and the text before and after.
fn history_line(e: &HistoryEntry) -> String {
    let text = |v: Option<&Value>| {
        v.and_then(|v| v.pointer("/body/text"))
            .and_then(Value::as_str)
            .map(one_line)
            .unwrap_or_default()
    };
    let change = match (e.old.as_ref(), e.new.as_ref()) {
        (None, new) => format!("{:?}", text(new)),
        (old, None) => format!("{:?} deleted", text(old)),
        (old, new) => format!("{:?} -> {:?}", text(old), text(new)),
    };
    let dash = |s: &str| match s {
        "" => "-".to_owned(),
        s => one_line(s),
    };
    format!(
        "{} {} by {}: {change}",
        dash(&e.at),
        dash(&e.action),
        dash(e.author.as_deref().unwrap_or(""))
    )
}
