//! The web edition of a tablet: a static site that any web server, or a USB
//! stick, can carry.
//!
//! ```text
//! SITE/index.html, viewer.js, viewer.css   the viewer (ours: WebGL2, no build step)
//! SITE/tablet.json                          sides, sizes, scales, default lights
//! SITE/annotations.json                     W3C AnnotationPage of the tablet
//! SITE/SIDE/albedo.dzi, albedo_files/       Deep Zoom pyramid of albedo.png (PNG tiles)
//! SITE/SIDE/normals.dzi, normals_files/     Deep Zoom pyramid of the normals (packed PNG tiles)
//! SITE/SIDE/relight-ptm/, relight-hsh/      Relight's web format (info.json + planes) for OpenLIME
//! ```
//!
//! The site is built in a folder beside SITE and moved into place whole, so
//! a failed publish leaves an earlier site as it was.
//!
//! Besides the site: relit views of a result ([`view`], for `relight`, the
//! site's default views and the kiosk's export) and the CDLI fatcross
//! ([`fatcross`]). [`edition`] is the whole request that `publish` and
//! `batch` make: the sides named, the annotations taken from the database.

pub mod edition;
pub mod fatcross;
pub mod tiles;
pub mod view;

use std::path::{Path, PathBuf};

use serde::Serialize;
use serde_json::Value;
use wedgelight_processing::relight::{LightSetup, StyleOptions};

use wedgelight_core::{Error, Setting};

/// The viewer's files, compiled in so that the binary alone can publish.
const INDEX_HTML: &str = include_str!("web/index.html");
const VIEWER_JS: &str = include_str!("web/viewer.js");
const VIEWER_CSS: &str = include_str!("web/viewer.css");

/// One side to publish: its name on the site and its result folder.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct SideInput {
    pub name: String,
    pub results: PathBuf,
}

/// What `publish` is asked to do.
#[derive(Debug, Clone)]
pub struct PublishOptions {
    pub sides: Vec<SideInput>,
    pub out: PathBuf,
    pub title: Option<String>,
    pub museum_number: Option<String>,
    /// W3C annotations (one per item, already mapped to the sides' sources).
    pub annotations: Vec<Value>,
    pub force: bool,
    /// Also write Relight's web format of the PTM and HSH fits, where the
    /// result has them.
    pub relight_web: bool,
}

/// A side as `tablet.json` describes it to the viewer.
#[derive(Debug, Clone, Serialize)]
pub struct SiteSide {
    pub name: String,
    /// The folder under SITE.
    pub path: String,
    /// What its annotations' `target.source` is.
    pub source: String,
    pub width: usize,
    pub height: usize,
    pub tile_size: usize,
    pub overlap: usize,
    pub levels: usize,
    pub albedo: String,
    pub normals: String,
    /// `albedo.png` holds sRGB(albedo * this); the viewer divides it out.
    pub albedo_scale: f32,
    /// |mean curvature| (1/pixel) at the ends of the curvature colour map.
    pub curvature_scale: f32,
    pub mm_per_pixel: Option<f64>,
    /// Relight web format folders (info.json inside), by type.
    pub relight: serde_json::Map<String, Value>,
}

#[derive(Debug, Serialize)]
struct SiteManifest<'a> {
    format: &'static str,
    version: u32,
    title: &'a str,
    museum_number: Option<&'a str>,
    generator: String,
    created: String,
    sides: &'a [SiteSide],
    annotations: &'static str,
    setup: LightSetup,
    options: StyleOptions,
}

/// What was published, for the summary line.
#[derive(Debug, Clone)]
pub struct Published {
    pub out: PathBuf,
    pub sides: Vec<SiteSide>,
    pub tiles: usize,
    pub bytes: u64,
    pub annotations: usize,
}

/// A folder-safe, URL-safe name: lower-case letters, digits, `-` and `_`.
#[must_use]
pub fn slug(name: &str) -> String {
    let s: String = name
        .trim()
        .chars()
        .map(|c| {
            if c.is_ascii_alphanumeric() || c == '-' || c == '_' {
                c.to_ascii_lowercase()
            } else {
                '-'
            }
        })
        .collect();
    let s = s.trim_matches('-').to_owned();
    if s.is_empty() {
        "side".into()
    } else {
        s
    }
}

fn read_report(results: &Path) -> Result<Value, Error> {
    let path = results.join("report.json");
    let text = std::fs::read_to_string(&path).map_err(|e| {
        Error::new(format!(
            "{} cannot be read ({e}): {} is not a finished `wedgelight process` result folder",
            path.display(),
            results.display()
        ))
    })?;
    serde_json::from_str(&text)
        .map_err(|e| Error::new(format!("{} is not valid JSON: {e}", path.display())))
}

/// The scale between `albedo.png` and the albedo: recorded in the report,
/// else worked out again from `albedo.exr` (results made before it was).
fn albedo_scale(results: &Path, report: &Value) -> Result<f32, Error> {
    if let Some(s) = report.get("albedo_png_scale").and_then(Value::as_f64) {
        if s > 0.0 && s.is_finite() {
            return Ok(s as f32);
        }
    }
    let (_, _, albedo) = wedgelight_processing::maps::read_exr_rgb(&results.join("albedo.exr"))
        .map_err(|e| Error::new(e.to_string()))?;
    Ok(wedgelight_processing::maps::albedo_display_scale(&albedo))
}

/// mm per pixel of a result, where it is known.
#[must_use]
pub fn mm_per_pixel(report: &Value) -> Option<f64> {
    [
        report.get("mm_per_pixel"),
        report.get("depth").and_then(|d| d.get("mm_per_pixel")),
    ]
    .into_iter()
    .flatten()
    .find_map(Value::as_f64)
    .filter(|v| *v > 0.0 && v.is_finite())
}

/// The capture's metadata (museum number, side), through the report's
/// `input`: the manifest itself, a `.lp` in a capture folder, or the folder.
#[must_use]
pub fn capture_metadata(report: &Value) -> serde_json::Map<String, Value> {
    const MANIFEST: &str = wedgelight_processing::capture::MANIFEST_NAME;
    report
        .get("input")
        .and_then(Value::as_str)
        .map(Path::new)
        .map(|input| {
            if input.file_name().is_some_and(|n| n == MANIFEST) {
                input.to_path_buf()
            } else if input
                .extension()
                .is_some_and(|e| e.eq_ignore_ascii_case("lp"))
            {
                input.with_file_name(MANIFEST)
            } else {
                input.join(MANIFEST)
            }
        })
        .and_then(|p| std::fs::read_to_string(p).ok())
        .and_then(|t| serde_json::from_str::<Value>(&t).ok())
        .and_then(|m| m.get("metadata").and_then(Value::as_object).cloned())
        .unwrap_or_default()
}

/// Checks every input before anything is written: the maps are there.
fn check_side(side: &SideInput) -> Result<(), Error> {
    if !side.results.is_dir() {
        return Err(Error::new(format!(
            "result folder {} does not exist",
            side.results.display()
        )));
    }
    for name in ["normals.png", "albedo.png"] {
        if !side.results.join(name).is_file() {
            return Err(Error::new(format!(
                "{} has no {name}: publish needs a `wedgelight process` result folder with normals.png and albedo.png",
                side.results.display()
            )));
        }
    }
    Ok(())
}

/// `path` made absolute, with `.` and `..` worked out (through the real
/// folders where they exist), so that `--out .` has a parent and a name.
fn absolute(path: &Path) -> Result<PathBuf, Error> {
    if let Ok(p) = std::fs::canonicalize(path) {
        return Ok(p);
    }
    let abs = std::path::absolute(path)
        .map_err(|e| Error::new(format!("{} cannot be resolved: {e}", path.display())))?;
    // A path that does not exist yet: resolve its deepest existing folder.
    let mut existing = abs.as_path();
    let mut rest = Vec::new();
    while !existing.exists() {
        match (existing.parent(), existing.file_name()) {
            (Some(p), Some(n)) => {
                rest.push(n.to_owned());
                existing = p;
            }
            _ => break,
        }
    }
    let mut out = std::fs::canonicalize(existing).unwrap_or_else(|_| existing.to_path_buf());
    for n in rest.iter().rev() {
        out.push(n);
    }
    Ok(out)
}

/// Whether `dir` holds a site that `publish` wrote (its `tablet.json`).
fn is_site(dir: &Path) -> bool {
    std::fs::read_to_string(dir.join("tablet.json"))
        .ok()
        .and_then(|t| serde_json::from_str::<Value>(&t).ok())
        .is_some_and(|v| v.get("format").and_then(Value::as_str) == Some("wedgelight-site"))
}

/// A site folder may be written: it is missing or empty, or it holds an
/// earlier site and `force` is given. It never holds an input.
fn check_out(out: &Path, sides: &[SideInput], force: bool) -> Result<(), Error> {
    if out.exists() && !out.is_dir() {
        return Err(Error::options(wedgelight_core::sentence!(
            Setting::Out,
            format!(" {} is a file, not a folder", out.display()),
        )));
    }
    for side in sides {
        let results = absolute(&side.results)?;
        if results.starts_with(out) || out.starts_with(&results) {
            return Err(Error::options(wedgelight_core::sentence!(
                Setting::Out,
                format!(
                    " {} and the result folder {} hold one another; publish into a folder of its own",
                    out.display(),
                    side.results.display()
                ),
            )));
        }
    }
    let non_empty = std::fs::read_dir(out).is_ok_and(|mut d| d.next().is_some());
    if non_empty && !force {
        return Err(Error::options(wedgelight_core::sentence!(
            Setting::Out,
            format!(" {} is not empty; give ", out.display()),
            Setting::Force,
            " to replace the site there, or choose an empty folder",
        )));
    }
    if non_empty && !is_site(out) {
        return Err(Error::options(wedgelight_core::sentence!(
            Setting::Out,
            format!(
                " {} is not empty and holds no site that publish wrote (no tablet.json); only a site is replaced (",
                out.display()
            ),
            Setting::Force,
            "), so choose an empty folder",
        )));
    }
    // Replacing the site replaces all of it: never a file put in it since.
    if let Some(foreign) = wedgelight_core::outputs::foreign_in_tree(out).filter(|f| !f.is_empty())
    {
        return Err(Error::options(wedgelight_core::sentence!(
            Setting::Out,
            format!(
                " {} holds {}, which publish did not write (or which changed since); move them out of the site, or choose another folder",
                out.display(),
                foreign.join(", ")
            ),
        )));
    }
    Ok(())
}

/// Builds the site in `SITE.partial-PID` beside SITE, then swaps it in.
pub fn publish(opts: &PublishOptions, progress: &mut dyn FnMut(&str)) -> Result<Published, Error> {
    if opts.sides.is_empty() {
        return Err(Error::options("publish needs at least one result folder"));
    }
    let mut slugs = std::collections::HashSet::new();
    for side in &opts.sides {
        check_side(side)?;
        if !slugs.insert(slug(&side.name)) {
            return Err(Error::options(format!(
                "two sides are named {:?}; name them as NAME=FOLDER (obverse=..., reverse=...)",
                side.name
            )));
        }
    }
    let out = absolute(&opts.out)?;
    check_out(&out, &opts.sides, opts.force)?;
    let (Some(parent), Some(leaf)) = (out.parent(), out.file_name()) else {
        return Err(Error::options(wedgelight_core::sentence!(
            Setting::Out,
            format!(
                " {} is the root of the file system; choose a folder",
                opts.out.display()
            ),
        )));
    };
    std::fs::create_dir_all(parent)
        .map_err(|e| Error::new(format!("{} cannot be made: {e}", parent.display())))?;
    // A name of this run's own, made anew: a folder already there (the
    // user's, whatever its name) is never built into nor removed.
    let staging = parent.join(format!(
        ".{}.partial-{}",
        leaf.to_string_lossy(),
        run_stamp()
    ));
    std::fs::create_dir(&staging)
        .map_err(|e| Error::new(format!("{} cannot be made: {e}", staging.display())))?;
    let result = build(opts, &staging, progress).and_then(|p| {
        wedgelight_core::outputs::record_tree(&staging)?;
        Ok(p)
    });
    match result {
        Ok(mut published) => {
            if let Err(e) = swap_in(&staging, &out) {
                let _ = std::fs::remove_dir_all(&staging);
                return Err(e);
            }
            published.out.clone_from(&opts.out);
            Ok(published)
        }
        Err(e) => {
            let _ = std::fs::remove_dir_all(&staging);
            Err(e)
        }
    }
}

/// The process id and the time in ns: names no other run's folder.
fn run_stamp() -> String {
    let ns = std::time::SystemTime::now()
        .duration_since(std::time::UNIX_EPOCH)
        .map_or(0, |d| d.as_nanos());
    format!("{}-{ns}", std::process::id())
}

/// Moves the finished site into place; an old one goes only after.
fn swap_in(staging: &Path, out: &Path) -> Result<(), Error> {
    let moved = |e: std::io::Error| {
        Error::new(format!(
            "the new site could not be moved into {} ({e}); what was there is unchanged",
            out.display()
        ))
    };
    if out.exists() {
        // Unique, so never a folder of the user's beside the site.
        let mut old = staging.as_os_str().to_owned();
        old.push(".old");
        let old = PathBuf::from(old);
        std::fs::rename(out, &old).map_err(moved)?;
        if let Err(e) = std::fs::rename(staging, out) {
            let _ = std::fs::rename(&old, out);
            return Err(moved(e));
        }
        let _ = std::fs::remove_dir_all(&old);
    } else {
        std::fs::rename(staging, out).map_err(moved)?;
    }
    Ok(())
}

/// Relight's web format (`info.json` + planes, what OpenLIME reads) of the
/// result's `tablet.ptm` and `tablet.rti`, in `relight-ptm/` and
/// `relight-hsh/`, with the capture's lights and colour profile from its
/// report.
fn relight_web(
    results: &Path,
    side_dir: &Path,
    report: &Value,
    progress: &mut dyn FnMut(&str),
    name: &str,
) -> Result<serde_json::Map<String, Value>, Error> {
    use wedgelight_formats::relight_web::{self as web, RelightWeb, DEFAULT_JPEG_QUALITY};
    let mut out = serde_json::Map::new();
    let (mm, profile) = (mm_per_pixel(report), fit_color_profile(report));
    let lights = report_light_directions(report);
    fn described<'f>(
        mut w: RelightWeb<'f>,
        mm: Option<f64>,
        profile: Option<&str>,
    ) -> RelightWeb<'f> {
        if let Some(mm) = mm {
            w = w.with_pixel_size_mm(mm);
        }
        if let Some(profile) = profile {
            w = w.with_color_profile(profile);
        }
        w
    }
    let ptm = results.join("tablet.ptm");
    if ptm.is_file() {
        progress(&format!("{name}: the PTM in Relight's web format"));
        let (_, fit) =
            wedgelight_formats::ptm_file::read(&ptm).map_err(|e| Error::new(e.to_string()))?;
        let w = RelightWeb::from_ptm(&fit, &lights, DEFAULT_JPEG_QUALITY)
            .map_err(|e| Error::new(format!("{}: {e}", ptm.display())))?;
        web::write(&side_dir.join("relight-ptm"), &described(w, mm, profile))
            .map_err(|e| Error::new(e.to_string()))?;
        out.insert("ptm".into(), Value::from("relight-ptm/info.json"));
    }
    let rti = results.join("tablet.rti");
    if rti.is_file() {
        progress(&format!("{name}: the HSH fit in Relight's web format"));
        let bytes = std::fs::read(&rti)
            .map_err(|e| Error::new(format!("{} cannot be read: {e}", rti.display())))?;
        let fit = wedgelight_processing::hsh::decode(&bytes)
            .map_err(|e| Error::new(format!("{}: {e}", rti.display())))?;
        let w = RelightWeb::from_hsh(&fit, &lights, DEFAULT_JPEG_QUALITY)
            .map_err(|e| Error::new(format!("{}: {e}", rti.display())))?;
        web::write(&side_dir.join("relight-hsh"), &described(w, mm, profile))
            .map_err(|e| Error::new(e.to_string()))?;
        out.insert("hsh".into(), Value::from("relight-hsh/info.json"));
    }
    Ok(out)
}

/// The report's `light_directions`, when there is one finite direction
/// per light; otherwise none (results made before reports held them).
fn report_light_directions(report: &Value) -> Vec<[f32; 3]> {
    let Some(list) = report.get("light_directions").and_then(Value::as_array) else {
        return Vec::new();
    };
    let lights: Option<Vec<[f32; 3]>> = list
        .iter()
        .map(|d| {
            let xyz = d.as_array().filter(|a| a.len() == 3)?;
            let v: Vec<f32> = xyz
                .iter()
                .filter_map(Value::as_f64)
                .map(|v| v as f32)
                .collect();
            (v.len() == 3 && v.iter().all(|c| c.is_finite())).then(|| [v[0], v[1], v[2]])
        })
        .collect();
    let count = report.get("lights").and_then(Value::as_u64);
    match lights {
        Some(l) if count.is_none_or(|n| n == l.len() as u64) => l,
        _ => Vec::new(),
    }
}

/// `colorprofile` for the fits: the PTM and HSH are fitted on the frames'
/// own codes, so they are sRGB when every frame was sRGB-encoded (an sRGB
/// JPEG, PNG or ICC profile), and nothing is claimed otherwise.
fn fit_color_profile(report: &Value) -> Option<&'static str> {
    let used = report
        .get("input_transfer")?
        .get("frames")?
        .get("used")?
        .as_object()?;
    let srgb = |id: &str| {
        id == "srgb" || (id.starts_with("icc:") && id.to_ascii_lowercase().contains("srgb"))
    };
    (!used.is_empty() && used.keys().all(|id| srgb(id))).then_some("sRGB")
}

fn write_text(path: &Path, text: &str) -> Result<(), Error> {
    std::fs::write(path, text)
        .map_err(|e| Error::new(format!("{} cannot be written: {e}", path.display())))
}

fn build(
    opts: &PublishOptions,
    dir: &Path,
    progress: &mut dyn FnMut(&str),
) -> Result<Published, Error> {
    std::fs::create_dir_all(dir)
        .map_err(|e| Error::new(format!("{} cannot be made: {e}", dir.display())))?;
    let mut sides = Vec::new();
    let (mut tiles, mut bytes) = (0usize, 0u64);
    let mut museum_number = opts.museum_number.clone();
    for side in &opts.sides {
        let report = read_report(&side.results)?;
        let meta = capture_metadata(&report);
        if museum_number.is_none() {
            museum_number = meta
                .get("museum-number")
                .and_then(Value::as_str)
                .filter(|s| !s.trim().is_empty())
                .map(str::to_owned);
        }
        let path = slug(&side.name);
        let side_dir = dir.join(&path);
        std::fs::create_dir_all(&side_dir)
            .map_err(|e| Error::new(format!("{} cannot be made: {e}", side_dir.display())))?;
        progress(&format!("{}: tiling the albedo", side.name));
        let a = tiles::tile_albedo(&side.results.join("albedo.png"), &side_dir, "albedo")?;
        progress(&format!("{}: tiling the normals", side.name));
        let n = tiles::tile_normals(&side.results.join("normals.png"), &side_dir, "normals")?;
        if (a.width, a.height) != (n.width, n.height) {
            return Err(Error::new(format!(
                "{} is {}x{} but its normals.png is {}x{}; they come from different runs",
                side.results.join("albedo.png").display(),
                a.width,
                a.height,
                n.width,
                n.height
            )));
        }
        tiles += a.tiles + n.tiles;
        bytes += a.bytes + n.bytes;
        let relight = if opts.relight_web {
            relight_web(&side.results, &side_dir, &report, progress, &side.name)?
        } else {
            serde_json::Map::new()
        };
        sides.push(SiteSide {
            name: side.name.clone(),
            source: format!("{path}/albedo.dzi"),
            path,
            width: a.width,
            height: a.height,
            tile_size: tiles::TILE_SIZE,
            overlap: tiles::OVERLAP,
            levels: a.levels,
            albedo: "albedo.dzi".into(),
            normals: "normals.dzi".into(),
            albedo_scale: albedo_scale(&side.results, &report)?,
            curvature_scale: n.curvature_scale,
            mm_per_pixel: mm_per_pixel(&report),
            relight,
        });
    }
    let title = opts
        .title
        .clone()
        .or_else(|| museum_number.clone())
        .unwrap_or_else(|| "Virtual tablet".into());
    let manifest = SiteManifest {
        format: "wedgelight-site",
        version: 1,
        title: &title,
        museum_number: museum_number.as_deref(),
        generator: format!("wedgelight {}", env!("CARGO_PKG_VERSION")),
        created: wedgelight_processing::time::now_rfc3339(),
        sides: &sides,
        annotations: "annotations.json",
        setup: LightSetup::default(),
        options: StyleOptions::default(),
    };
    let json = serde_json::to_string_pretty(&manifest)
        .map_err(|e| Error::new(format!("tablet.json cannot be made: {e}")))?;
    write_text(&dir.join("tablet.json"), &(json + "\n"))?;
    let page = wedgelight_core::w3c::page(opts.annotations.clone());
    let text = serde_json::to_string_pretty(&page)
        .map_err(|e| Error::new(format!("annotations.json cannot be made: {e}")))?;
    write_text(&dir.join("annotations.json"), &(text + "\n"))?;
    let html = INDEX_HTML.replace("{{TITLE}}", &html_escape(&title));
    write_text(&dir.join("index.html"), &html)?;
    write_text(&dir.join("viewer.js"), VIEWER_JS)?;
    write_text(&dir.join("viewer.css"), VIEWER_CSS)?;
    Ok(Published {
        out: dir.to_path_buf(),
        sides,
        tiles,
        bytes,
        annotations: opts.annotations.len(),
    })
}

#[must_use]
pub fn html_escape(s: &str) -> String {
    s.replace('&', "&amp;")
        .replace('<', "&lt;")
        .replace('>', "&gt;")
        .replace('"', "&quot;")
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn slugs_are_safe_in_paths_and_urls() {
        assert_eq!(slug("Obverse"), "obverse");
        assert_eq!(slug("left edge"), "left-edge");
        assert_eq!(slug("../x"), "x");
        assert_eq!(slug("   "), "side");
        assert_eq!(html_escape("<a&\"b\">"), "&lt;a&amp;&quot;b&quot;&gt;");
    }

    #[test]
    fn relights_lights_and_profile_come_from_the_report() {
        let report = |used: Value, dirs: Value| {
            serde_json::json!({
                "lights": 2,
                "light_directions": dirs,
                "input_transfer": { "frames": { "used": used } },
            })
        };
        let two = serde_json::json!([[0.0, 0.0, 1.0], [0.6, 0.0, 0.8]]);
        let r = report(serde_json::json!({"srgb": 2}), two.clone());
        assert_eq!(
            report_light_directions(&r),
            vec![[0.0, 0.0, 1.0], [0.6, 0.0, 0.8]]
        );
        assert_eq!(fit_color_profile(&r), Some("sRGB"));
        let icc = report(serde_json::json!({"icc:sRGB IEC61966-2.1": 2}), two.clone());
        assert_eq!(fit_color_profile(&icc), Some("sRGB"));
        // Linear frames, or a mix, claim no profile.
        for used in [
            serde_json::json!({"linear": 2}),
            serde_json::json!({"srgb": 1, "gamma:2.2": 1}),
            serde_json::json!({"icc:Adobe RGB (1998)": 2}),
            serde_json::json!({}),
        ] {
            assert_eq!(fit_color_profile(&report(used, two.clone())), None);
        }
        // A list that does not pair with the lights, or holds a bad
        // direction, is not used; nor is an old report without one.
        for dirs in [
            serde_json::json!([[0.0, 0.0, 1.0]]),
            serde_json::json!([[0.0, 0.0, 1.0], [0.6, "x", 0.8]]),
            serde_json::json!([[0.0, 0.0, 1.0], [0.6, 0.8]]),
            Value::Null,
        ] {
            let r = report(serde_json::json!({"srgb": 2}), dirs);
            assert!(report_light_directions(&r).is_empty());
        }
        assert!(report_light_directions(&serde_json::json!({})).is_empty());
        assert_eq!(fit_color_profile(&serde_json::json!({})), None);
    }
}
