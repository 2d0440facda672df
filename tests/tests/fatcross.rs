//! `wedgelight fatcross` as a user runs it: six sides processed from
//! simulated captures, each found in the picture exactly as `wedgelight
//! relight` renders it, placed and turned by the documented convention;
//! scales that differ, scales that are unknown, and bad input.

use std::path::{Path, PathBuf};

use image::RgbImage;
use wedgelight::commands::demo::FrameFormat;
use wedgelight_processing::sim::{CaptureOptions, TabletSpec, VirtualTablet};
use wedgelight_processing::stack::SampleDepth;
use wedgelight_tests::{assert_one_sentence_error, ok, run_str, s, Fixture};

/// The lights and style every view below is rendered with.
const VIEW: [&str; 6] = [
    "--light",
    "-0.5,0.6,0.62",
    "--light",
    "0.7,0.2,0.68:1,0.8,0.6:0.5",
    "--style",
    "wet",
];

/// A side of a simulated tablet, `width` x `height`, through the real
/// pipeline (`process` with its white sheet); the fixture holds the folder.
fn processed_side(width: usize, height: usize, seed: u64, mm: &str) -> (Fixture, PathBuf) {
    let tablet = VirtualTablet::generate(&TabletSpec {
        width,
        height,
        seed,
        lines: 2,
    });
    let mut options = CaptureOptions::realistic(SampleDepth::U16);
    options.near_lights = None;
    let fixture = Fixture::of_tablet(tablet, 16, &options, FrameFormat::Png { fast: true });
    let out = fixture.process_white_ok("results", &["--mm-per-pixel", mm]);
    (fixture, out)
}

/// A result folder written directly (maps of a simulated tablet and the
/// report fields `fatcross` reads), for the tests about scales and input.
fn quick_side(dir: &Path, width: usize, height: usize, mm: Option<f64>) -> PathBuf {
    let t = VirtualTablet::generate(&TabletSpec {
        width,
        height,
        seed: width as u64,
        lines: 1,
    });
    let normals: Vec<[f32; 3]> = t.normals.iter().map(|n| [n.x, n.y, n.z]).collect();
    std::fs::create_dir_all(dir).expect("dir");
    wedgelight_processing::maps::write_exr_rgb(&dir.join("normals.exr"), width, height, &normals)
        .expect("normals");
    wedgelight_processing::maps::write_exr_rgb(&dir.join("albedo.exr"), width, height, &t.albedo)
        .expect("albedo");
    let report = serde_json::json!({ "width": width, "height": height, "mm_per_pixel": mm });
    std::fs::write(dir.join("report.json"), report.to_string()).expect("report");
    dir.to_path_buf()
}

/// The relit view of `side` as the fatcross lights it: the left and right
/// edges, turned on the page, get the lights turned into their own frame
/// (left: (x, y) -> (y, -x); right: (x, y) -> (-y, x)), so that the page is
/// lit from one direction.
fn relit_turned(results: &Path, out: &Path, side: &str) -> RgbImage {
    let mut args: Vec<String> = vec![
        "relight".into(),
        s(results).into(),
        "--out".into(),
        s(out).into(),
    ];
    let mut it = VIEW.iter();
    while let Some(flag) = it.next() {
        let value = it.next().expect("flag value");
        args.push((*flag).into());
        if *flag != "--light" {
            args.push((*value).into());
            continue;
        }
        let (dir, rest) = value
            .split_once(':')
            .map_or((*value, None), |(d, r)| (d, Some(r)));
        let v: Vec<f32> = dir.split(',').map(|c| c.parse().expect("number")).collect();
        let turned = match side {
            "left" => [v[1], -v[0], v[2]],
            "right" => [-v[1], v[0], v[2]],
            _ => [v[0], v[1], v[2]],
        };
        let mut light = format!("{},{},{}", turned[0], turned[1], turned[2]);
        if let Some(r) = rest {
            light = format!("{light}:{r}");
        }
        args.push(light);
    }
    let refs: Vec<&str> = args.iter().map(String::as_str).collect();
    ok(&run_str(&refs));
    image::open(out).expect("relit view").to_rgb8()
}

/// Where `part` appears whole in `picture` (every sample within 1 level).
fn find(picture: &RgbImage, part: &RgbImage) -> Option<(u32, u32)> {
    let (pw, ph) = picture.dimensions();
    let (w, h) = part.dimensions();
    if w > pw || h > ph {
        return None;
    }
    let close = |a: &image::Rgb<u8>, b: &image::Rgb<u8>| {
        a.0.iter().zip(b.0).all(|(x, y)| x.abs_diff(y) <= 1)
    };
    for y0 in 0..=ph - h {
        'at: for x0 in 0..=pw - w {
            for y in 0..h {
                for x in 0..w {
                    if !close(picture.get_pixel(x0 + x, y0 + y), part.get_pixel(x, y)) {
                        continue 'at;
                    }
                }
            }
            return Some((x0, y0));
        }
    }
    None
}

/// A placed side: left, top, right, bottom (exclusive) in the picture.
#[derive(Debug, Clone, Copy)]
struct Found {
    x0: i64,
    y0: i64,
    x1: i64,
    y1: i64,
}

impl Found {
    fn centre2(self) -> (i64, i64) {
        (self.x0 + self.x1, self.y0 + self.y1)
    }
}

#[test]
fn six_sides_are_placed_and_turned_as_documented_exactly_as_relight_renders_them() {
    let dir = tempfile::tempdir().expect("tmp");
    // Sizes that all differ, so that a side in another's place cannot match.
    let specs = [
        ("obverse", 120, 90, 1),
        ("reverse", 110, 84, 2),
        ("top", 116, 24, 3),
        ("bottom", 106, 22, 4),
        ("left", 86, 20, 5),
        ("right", 80, 18, 6),
    ];
    let sides: Vec<(&str, Fixture, PathBuf)> = specs
        .iter()
        .map(|&(name, w, h, seed)| {
            let (f, out) = processed_side(w, h, seed, "0.1");
            (name, f, out)
        })
        .collect();
    // `process` records the scale at the top of the report for `fatcross`.
    let report: serde_json::Value = serde_json::from_str(
        &std::fs::read_to_string(sides[0].2.join("report.json")).expect("report"),
    )
    .expect("json");
    assert_eq!(report["mm_per_pixel"], 0.1, "{report}");

    let out = dir.path().join("fatcross.png");
    let mut args = vec!["fatcross", "--out", s(&out)];
    for (name, _, results) in &sides {
        args.push(match *name {
            "obverse" => "--obverse",
            "reverse" => "--reverse",
            "top" => "--top",
            "bottom" => "--bottom",
            "left" => "--left",
            _ => "--right",
        });
        args.push(s(results));
    }
    args.extend(["--museum-number", "BM 92670 ᵈUTU"]);
    args.extend(VIEW);
    let run = run_str(&args);
    let stdout = ok(&run);
    assert!(stdout.contains("6 sides"), "{stdout}");
    assert!(
        !String::from_utf8_lossy(&run.stderr).contains("warning"),
        "{}",
        String::from_utf8_lossy(&run.stderr)
    );
    let picture = image::open(&out).expect("fatcross").to_rgb8();

    let mut found = std::collections::HashMap::new();
    for (name, _, results) in &sides {
        let view = relit_turned(results, &dir.path().join(format!("{name}.png")), name);
        // The documented turns: left 90° counter-clockwise, right 90° clockwise.
        let turned = match *name {
            "left" => image::imageops::rotate270(&view),
            "right" => image::imageops::rotate90(&view),
            _ => view,
        };
        let (x, y) = find(&picture, &turned)
            .unwrap_or_else(|| panic!("the {name} is not in the picture as documented"));
        let (w, h) = turned.dimensions();
        found.insert(
            *name,
            Found {
                x0: i64::from(x),
                y0: i64::from(y),
                x1: i64::from(x + w),
                y1: i64::from(y + h),
            },
        );
    }
    let f = |n: &str| found[n];
    let (o, t, b, r, l, ri) = (
        f("obverse"),
        f("top"),
        f("bottom"),
        f("reverse"),
        f("left"),
        f("right"),
    );
    let gap = o.y0 - t.y1;
    assert!(
        gap > 0,
        "the top edge is not above the obverse: {t:?} {o:?}"
    );
    // Top above, bottom below, reverse below the bottom, equal gaps.
    assert_eq!(b.y0 - o.y1, gap);
    assert_eq!(r.y0 - b.y1, gap);
    // Edges beside the obverse, facing it.
    assert_eq!(o.x0 - l.x1, gap);
    assert_eq!(ri.x0 - o.x1, gap);
    // Centred on the obverse's axes (within the half pixel of odd sizes).
    for side in [t, b, r] {
        assert!(
            (side.centre2().0 - o.centre2().0).abs() <= 1,
            "{side:?} {o:?}"
        );
    }
    for side in [l, ri] {
        assert!(
            (side.centre2().1 - o.centre2().1).abs() <= 1,
            "{side:?} {o:?}"
        );
    }
    // The gaps are black.
    let black = |x: i64, y: i64| picture.get_pixel(x as u32, y as u32).0 == [0; 3];
    assert!(black(o.centre2().0 / 2, o.y0 - 1));
    assert!(black(o.x0 - 1, o.centre2().1 / 2));
    // Below everything: the museum number (left) and the scale bar (right).
    let footer_top = r.y1 as u32;
    let lit = |x0: u32, x1: u32| {
        (footer_top..picture.height())
            .flat_map(|y| (x0..x1).map(move |x| (x, y)))
            .filter(|&(x, y)| picture.get_pixel(x, y).0[0] > 128)
            .count()
    };
    let half = picture.width() / 2;
    assert!(lit(0, half) > 20, "no museum number under the sides");
    assert!(
        lit(half, picture.width()) > 20,
        "no scale bar under the sides"
    );
    // The sidecar says how it was made.
    let sidecar: serde_json::Value = serde_json::from_str(
        &std::fs::read_to_string(dir.path().join("fatcross.png.json")).expect("sidecar"),
    )
    .expect("json");
    assert_eq!(sidecar["museum_number"], "BM 92670 ᵈUTU");
    assert_eq!(sidecar["layout"]["mm_per_pixel"], 0.1);
    assert_eq!(sidecar["style"], "wet");
}

#[test]
fn differing_scales_are_enlarged_to_the_finest() {
    let dir = tempfile::tempdir().expect("tmp");
    let obverse = quick_side(&dir.path().join("obv"), 100, 80, Some(0.05));
    let reverse = quick_side(&dir.path().join("rev"), 100, 80, Some(0.05));
    // The top edge taken at half the resolution: 60x12 pixels of 0.1 mm.
    let top = quick_side(&dir.path().join("top"), 60, 12, Some(0.1));
    let out = dir.path().join("fc.tif");
    ok(&run_str(&[
        "fatcross",
        "--obverse",
        s(&obverse),
        "--reverse",
        s(&reverse),
        "--top",
        s(&top),
        "--out",
        s(&out),
    ]));
    let picture = image::open(&out).expect("tiff").to_rgb8();
    let sidecar: serde_json::Value = serde_json::from_str(
        &std::fs::read_to_string(dir.path().join("fc.tif.json")).expect("sidecar"),
    )
    .expect("json");
    assert_eq!(sidecar["layout"]["mm_per_pixel"], 0.05);
    let placements = sidecar["layout"]["placements"]
        .as_array()
        .expect("placements");
    let obv = placements
        .iter()
        .find(|p| p["side"] == "obverse")
        .expect("obverse");
    assert_eq!(
        (obv["width"].as_u64(), obv["height"].as_u64()),
        (Some(100), Some(80))
    );
    // In the picture: what is lit above the obverse is the top edge, 120x24.
    let oy = obv["y"].as_u64().expect("y") as u32;
    let mut bbox = (u32::MAX, u32::MAX, 0, 0);
    for y in 0..oy {
        for x in 0..picture.width() {
            if picture.get_pixel(x, y).0 != [0; 3] {
                bbox = (
                    bbox.0.min(x),
                    bbox.1.min(y),
                    bbox.2.max(x + 1),
                    bbox.3.max(y + 1),
                );
            }
        }
    }
    assert_eq!((bbox.2 - bbox.0, bbox.3 - bbox.1), (120, 24), "{bbox:?}");
}

#[test]
fn an_unknown_scale_is_named_and_every_side_keeps_its_pixels() {
    let dir = tempfile::tempdir().expect("tmp");
    let obverse = quick_side(&dir.path().join("obv"), 100, 80, Some(0.05));
    let reverse = quick_side(&dir.path().join("rev"), 90, 70, Some(0.05));
    let left = quick_side(&dir.path().join("left"), 60, 12, None);
    let out = dir.path().join("fc.png");
    let run = run_str(&[
        "fatcross",
        "--obverse",
        s(&obverse),
        "--reverse",
        s(&reverse),
        "--left",
        s(&left),
        "--out",
        s(&out),
    ]);
    ok(&run);
    let stderr = String::from_utf8_lossy(&run.stderr);
    assert!(
        stderr.contains("warning") && stderr.contains("of the left is not known"),
        "{stderr}"
    );
    let sidecar: serde_json::Value = serde_json::from_str(
        &std::fs::read_to_string(dir.path().join("fc.png.json")).expect("sidecar"),
    )
    .expect("json");
    assert!(sidecar["layout"]["mm_per_pixel"].is_null());
    let size = |side: &str| {
        let p = sidecar["layout"]["placements"]
            .as_array()
            .and_then(|a| a.iter().find(|p| p["side"] == side))
            .expect("placed")
            .clone();
        (p["width"].as_u64(), p["height"].as_u64())
    };
    assert_eq!(size("obverse"), (Some(100), Some(80)));
    assert_eq!(size("reverse"), (Some(90), Some(70)));
    assert_eq!(size("left"), (Some(12), Some(60)), "turned, native");
    // Stated for all: the warning goes and the scale is that.
    let run = run_str(&[
        "fatcross",
        "--obverse",
        s(&obverse),
        "--reverse",
        s(&reverse),
        "--left",
        s(&left),
        "--mm-per-pixel",
        "0.2",
        "--out",
        s(&out),
    ]);
    ok(&run);
    assert!(!String::from_utf8_lossy(&run.stderr).contains("warning"));
}

#[test]
fn bad_input_is_one_sentence_naming_it() {
    let dir = tempfile::tempdir().expect("tmp");
    let obverse = quick_side(&dir.path().join("obv"), 40, 30, Some(0.05));
    let reverse = quick_side(&dir.path().join("rev"), 40, 30, Some(0.05));
    let base = ["--obverse", s(&obverse), "--reverse", s(&reverse)];
    let with = |extra: &[&str]| {
        let mut args = vec!["fatcross"];
        args.extend(base);
        args.extend(extra);
        run_str(&args)
    };
    let jpg = dir.path().join("fc.jpg");
    assert_one_sentence_error(
        &with(&["--out", s(&jpg)]),
        "must end in .png, .tif or .tiff",
    );
    assert!(!jpg.exists());
    let missing = dir.path().join("no-such-results");
    let png = dir.path().join("fc.png");
    let run = with(&["--left", s(&missing), "--out", s(&png)]);
    assert_one_sentence_error(&run, &format!("the left folder {}", missing.display()));
    assert!(!png.exists());
    // A folder that is not a finished result: no report.json.
    let unfinished = dir.path().join("unfinished");
    std::fs::create_dir_all(&unfinished).expect("dir");
    let run = with(&["--top", s(&unfinished), "--out", s(&png)]);
    assert_one_sentence_error(&run, "the top folder");
    assert!(!png.exists());
    // The reverse is required.
    let run = run_str(&["fatcross", "--obverse", s(&obverse), "--out", s(&png)]);
    assert_one_sentence_error(&run, "--reverse");
}

/// Regenerates the picture in docs/fatcross.md, `docs/fatcross.png`, from six sides of
/// simulated tablets processed by the real pipeline:
/// `cargo test -p wedgelight-tests --test end_to_end fatcross:: -- --ignored`.
#[test]
#[ignore = "writes docs/fatcross.png"]
fn readme_picture() {
    let sides = [
        ("--obverse", 320, 240, 11),
        ("--reverse", 320, 236, 12),
        ("--top", 312, 64, 13),
        ("--bottom", 316, 60, 14),
        ("--left", 236, 60, 15),
        ("--right", 232, 62, 16),
    ];
    let made: Vec<(&str, Fixture, PathBuf)> = sides
        .iter()
        .map(|&(flag, w, h, seed)| {
            let (f, out) = processed_side(w, h, seed, "0.3");
            (flag, f, out)
        })
        .collect();
    let out = Path::new(env!("CARGO_MANIFEST_DIR")).join("../docs/fatcross.png");
    let mut args = vec![
        "fatcross",
        "--out",
        s(&out),
        "--museum-number",
        "SIM 1 (simulated tablet)",
    ];
    for (flag, _, results) in &made {
        args.extend([*flag, s(results)]);
    }
    args.extend(["--preset", "raking-upper-left"]);
    ok(&run_str(&args));
    let _ = std::fs::remove_file(out.with_extension("png.json"));
}
