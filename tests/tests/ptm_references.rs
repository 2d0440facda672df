//! JPEG_LRGB PTMs in HP PTMfitter's full form (reference planes, planes
//! decoded out of index order), as a user writes them with
//! `process --ptm --ptm-jpeg Q --ptm-references`, read back by `ptm info`
//! and `ptm render`.

use std::ffi::OsStr;
use std::path::{Path, PathBuf};

use wedgelight_processing::stack::SampleDepth;
use wedgelight_tests::{assert_one_sentence_error, ok, wedgelight, Fixture};

fn os(s: &str) -> &OsStr {
    OsStr::new(s)
}

/// `process --ptm` with `extra` flags into `out`; returns tablet.ptm.
fn ptm(fx: &Fixture, out: &str, extra: &[&str]) -> PathBuf {
    let out = fx.path(out);
    let mut args = vec![
        os("process"),
        fx.capture_lp.as_os_str(),
        os("--out"),
        out.as_os_str(),
        os("--ptm"),
        os("-q"),
    ];
    args.extend(extra.iter().map(|s| os(s)));
    ok(&wedgelight(&args));
    out.join("tablet.ptm")
}

/// The header's lines: PTM_1.2, format, width, height, scales, biases, then
/// (JPEG forms) quality, transforms, motion x, motion y, decode order,
/// references, stream sizes, side-info sizes.
fn header_lines(file: &Path) -> Vec<String> {
    let data = std::fs::read(file).expect("ptm");
    let mut lines = Vec::new();
    let mut pos = 0;
    while lines.len() < 14 {
        let end = pos
            + data[pos..]
                .iter()
                .position(|&b| b == b'\n')
                .expect("newline");
        lines.push(String::from_utf8_lossy(&data[pos..end]).into_owned());
        pos = end + 1;
    }
    lines
}

fn render(file: &Path, light: &str, png: &Path) -> image::RgbImage {
    ok(&wedgelight(&[
        os("ptm"),
        os("render"),
        file.as_os_str(),
        os("--light"),
        os(light),
        os("--out"),
        png.as_os_str(),
    ]));
    image::open(png).expect("png").to_rgb8()
}

/// Mean and largest difference in 8-bit levels.
fn difference(a: &image::RgbImage, b: &image::RgbImage) -> (f64, u8) {
    assert_eq!(a.dimensions(), b.dimensions());
    let (mut sum, mut worst) = (0u64, 0u8);
    for (x, y) in a.as_raw().iter().zip(b.as_raw()) {
        let d = x.abs_diff(*y);
        sum += u64::from(d);
        worst = worst.max(d);
    }
    (sum as f64 / a.as_raw().len() as f64, worst)
}

#[test]
fn a_ptm_with_reference_planes_reads_and_renders_like_the_lrgb_original() {
    let fx = Fixture::new(64, 48, 24, SampleDepth::U8);
    let lrgb = ptm(&fx, "lrgb", &[]);
    let simple = ptm(&fx, "simple", &["--ptm-jpeg", "90"]);
    let full = ptm(&fx, "full", &["--ptm-jpeg", "90", "--ptm-references"]);

    // HP's layout: the order line gives each plane's position, so plane 8
    // (blue) is decoded after plane 7 (green) although 8 comes first in
    // the line; read as the sequence itself, the file would be refused.
    let lines = header_lines(&full);
    assert_eq!(lines[1], "PTM_FORMAT_JPEG_LRGB");
    assert_eq!(lines[10], "4 8 3 0 1 7 5 2 6", "{lines:?}");
    assert_eq!(lines[11], "-1 5 -1 -1 -1 0 7 -1 7", "{lines:?}");
    let simple_lines = header_lines(&simple);
    assert_eq!(simple_lines[10], "0 1 2 3 4 5 6 7 8");
    assert_eq!(simple_lines[11], "-1 -1 -1 -1 -1 -1 -1 -1 -1");

    let info = ok(&wedgelight(&[os("ptm"), os("info"), full.as_os_str()]));
    assert!(
        info.contains("PTM_FORMAT_JPEG_LRGB")
            && info.contains("64 x 48")
            && info.contains("JPEG quality: 90")
            && info.contains("payload decodes: yes"),
        "{info}"
    );

    let sizes = |f: &Path| std::fs::metadata(f).expect("size").len();
    println!(
        "tablet.ptm 64x48: LRGB {} bytes, JPEG q90 simple form {} bytes, full form {} bytes",
        sizes(&lrgb),
        sizes(&simple),
        sizes(&full)
    );
    for light in ["0,0", "-0.5,0.5", "0.7,-0.3"] {
        let truth = render(&lrgb, light, &fx.path("lrgb.png"));
        let (simple_mean, simple_max) =
            difference(&render(&simple, light, &fx.path("simple.png")), &truth);
        let (full_mean, full_max) = difference(&render(&full, light, &fx.path("full.png")), &truth);
        println!(
            "light {light}: render vs LRGB, 8-bit levels: simple form mean {simple_mean:.3} max {simple_max}, full form mean {full_mean:.3} max {full_max}"
        );
        // Within JPEG error: no worse than the planes standing alone, give
        // or take, since residuals are taken against the decoded reference.
        assert!(
            full_mean < 3.0 && full_mean <= simple_mean * 1.5 + 0.25,
            "light {light}: mean {full_mean} (simple form {simple_mean})"
        );
        assert!(
            full_max <= simple_max.saturating_mul(2).max(12),
            "light {light}: max {full_max} (simple form {simple_max})"
        );
    }
}

#[test]
fn ptm_references_needs_a_jpeg_ptm() {
    let fx = Fixture::new(16, 8, 12, SampleDepth::U8);
    let out = fx.path("r");
    let run = wedgelight(&[
        os("process"),
        fx.capture_lp.as_os_str(),
        os("--out"),
        out.as_os_str(),
        os("--ptm"),
        os("--ptm-references"),
        os("-q"),
    ]);
    assert_one_sentence_error(&run, "--ptm-jpeg");
    assert!(!out.join("report.json").exists());
}
