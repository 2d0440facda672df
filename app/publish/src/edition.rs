//! The whole request of a web edition, as `publish` and `batch` make it:
//! the result folders named as sides, the tablet's annotations taken from
//! the annotation database and aimed at the side they belong to, then the
//! site built ([`crate::publish`]).

use std::path::{Path, PathBuf};

use serde_json::Value;
use wedgelight_core::plugins::PluginDirs;
use wedgelight_core::Error;

use crate::{PublishOptions, Published, SideInput};

/// A web edition to build.
#[derive(Debug, Clone, Default, PartialEq, Eq)]
pub struct EditionRequest {
    /// Result folders of `process`, one per side: `NAME=FOLDER`, or a
    /// folder named by its capture's side, else by its own name.
    pub results: Vec<String>,
    /// The site's folder.
    pub out: PathBuf,
    /// The annotation database and the tablet in it (museum number or id)
    /// whose annotations are published.
    pub annotations_of: Option<(PathBuf, String)>,
    /// The page's title (default: the museum number).
    pub title: Option<String>,
    /// Replace what is in `out` (the new site is built beside it first).
    pub force: bool,
    /// Relight's web format of the PTM and HSH fits, for OpenLIME.
    pub relight_web: bool,
    /// Where the annotation store plugin is looked for.
    pub plugins: PluginDirs,
}

/// Builds the edition; `say` gets each step and warning as a line.
pub fn build(req: &EditionRequest, say: &mut dyn FnMut(String)) -> Result<Published, Error> {
    let sides: Vec<SideInput> = req.results.iter().map(|a| side_input(a)).collect();
    let (items, museum_number) = annotations(req, &sides, say)?;
    let opts = PublishOptions {
        sides,
        out: req.out.clone(),
        title: req.title.clone(),
        museum_number,
        annotations: items,
        force: req.force,
        relight_web: req.relight_web,
    };
    crate::publish(&opts, &mut |what| say(what.to_string()))
}

/// `NAME=FOLDER` or `FOLDER` (named by its capture's side, else its own name).
pub fn side_input(arg: &str) -> SideInput {
    if let Some((name, dir)) = arg.split_once('=') {
        if !name.is_empty() && !name.contains(['/', '\\']) && !dir.is_empty() {
            return SideInput {
                name: name.to_owned(),
                results: PathBuf::from(dir),
            };
        }
    }
    let results = PathBuf::from(arg);
    let from_capture = std::fs::read_to_string(results.join("report.json"))
        .ok()
        .and_then(|t| serde_json::from_str::<Value>(&t).ok())
        .and_then(|r| {
            crate::capture_metadata(&r)
                .get("side")
                .and_then(Value::as_str)
                .filter(|s| !s.trim().is_empty())
                .map(str::to_owned)
        });
    let name = from_capture.unwrap_or_else(|| {
        std::fs::canonicalize(&results)
            .unwrap_or_else(|_| results.clone())
            .file_name()
            .map_or_else(|| "side".into(), |n| n.to_string_lossy().into_owned())
    });
    SideInput { name, results }
}

fn same_folder(a: &Path, b: &Path) -> bool {
    match (std::fs::canonicalize(a), std::fs::canonicalize(b)) {
        (Ok(a), Ok(b)) => a == b,
        _ => false,
    }
}

/// The tablet's annotations as W3C items, each aimed at its published side:
/// matched by result folder, else by the folder of the image they target,
/// else by side name.
fn annotations(
    req: &EditionRequest,
    sides: &[SideInput],
    warn: &mut dyn FnMut(String),
) -> Result<(Vec<Value>, Option<String>), Error> {
    let Some((db, tablet)) = &req.annotations_of else {
        return Ok((Vec::new(), None));
    };
    let host = req.plugins.host();
    let (t, db_sides) = wedgelight_core::store::tablet_sides(&host, db, tablet)?;
    let mut items = Vec::new();
    let mut unplaced = 0usize;
    for (side, records) in &db_sides {
        let by_folder = side
            .get("results")
            .and_then(Value::as_str)
            .and_then(|r| sides.iter().find(|s| same_folder(&s.results, Path::new(r))));
        let by_name = || {
            side.get("side").and_then(Value::as_str).and_then(|n| {
                sides
                    .iter()
                    .find(|s| crate::slug(&s.name) == crate::slug(n))
            })
        };
        let by_source = || {
            side.get("source").and_then(Value::as_str).and_then(|src| {
                let p = Path::new(src.strip_prefix("file://").unwrap_or(src));
                let dir = if p.is_file() { p.parent()? } else { p };
                sides.iter().find(|s| same_folder(&s.results, dir))
            })
        };
        match by_folder.or_else(by_source).or_else(by_name) {
            Some(s) => {
                let source = format!("{}/albedo.dzi", crate::slug(&s.name));
                // The region as the database holds it, beside the selector as
                // imported: the viewer draws that, whatever the SVG's spelling.
                items.extend(records.iter().map(|a| {
                    let mut item = wedgelight_core::w3c::to_w3c(a, &source);
                    if let (Some(region), Some(obj)) = (a.get("region"), item.as_object_mut()) {
                        let ours = obj
                            .entry("wedgelight")
                            .or_insert_with(|| Value::Object(serde_json::Map::new()));
                        if let Some(ours) = ours.as_object_mut() {
                            ours.insert("region".into(), region.clone());
                        }
                    }
                    item
                }));
            }
            None => unplaced += records.len(),
        }
    }
    if unplaced > 0 {
        warn(format!(
            "warning: {unplaced} annotations of tablet {tablet} are on sides not published here; they were left out"
        ));
    }
    let museum = t
        .get("museum_number")
        .and_then(Value::as_str)
        .map(str::to_owned);
    Ok((items, museum))
}
