//! PTM files, depth and meshes as a user makes them with `process`, read
//! back by our reader and by an independent one written from the spec.

use std::ffi::OsStr;
use std::path::Path;

use wedgelight_processing::ptm::{self, PtmFormat};
use wedgelight_processing::stack::{ImageStack, SampleDepth};
use wedgelight_processing::Progress;
use wedgelight_tests::{assert_one_sentence_error, wedgelight, Fixture};

fn run(args: &[&OsStr]) -> std::process::Output {
    wedgelight(args)
}

fn os(s: &str) -> &OsStr {
    OsStr::new(s)
}

/// Renders 8-bit RGB at (x, y) under light (u, v).
type PixelFn = Box<dyn Fn(usize, usize, f32, f32) -> [f32; 3]>;

/// A PTM reader written from DESIGN.md section 5 alone (not from the
/// writer's code): header lines, then coefficients, rows bottom-up.
/// Returns (width, height, format name, a function giving 8-bit RGB at (x, y, u, v)).
fn independent_read(path: &Path) -> (usize, usize, String, PixelFn) {
    let data = std::fs::read(path).expect("read");
    let mut lines = Vec::new();
    let mut pos = 0;
    // PTM_1.2, format, width, height, scales, biases: six lines.
    while lines.len() < 6 {
        let end = pos
            + data[pos..]
                .iter()
                .position(|&b| b == b'\n')
                .expect("newline");
        lines.push(String::from_utf8(data[pos..end].to_vec()).expect("ascii"));
        pos = end + 1;
    }
    assert_eq!(lines[0], "PTM_1.2");
    let format = lines[1].clone();
    let w: usize = lines[2].trim().parse().expect("w");
    let h: usize = lines[3].trim().parse().expect("h");
    let scales: Vec<f32> = lines[4]
        .split_whitespace()
        .map(|t| t.parse().expect("scale"))
        .collect();
    let biases: Vec<f32> = lines[5]
        .split_whitespace()
        .map(|t| t.parse::<i32>().expect("bias") as f32)
        .collect();
    let body = data[pos..].to_vec();
    let eval = move |a: [f32; 6], u: f32, v: f32| {
        a[0] * u * u + a[1] * v * v + a[2] * u * v + a[3] * u + a[4] * v + a[5]
    };
    let coeff = move |bytes: &[u8], k: usize| (f32::from(bytes[k]) - biases[k]) * scales[k];
    let f: PixelFn = match format.as_str() {
        "PTM_FORMAT_LRGB" => Box::new(move |x, y, u, v| {
            let i = (h - 1 - y) * w + x; // bottom-up
            let a: [f32; 6] = std::array::from_fn(|k| coeff(&body[i * 6..i * 6 + 6], k).trunc()); // RTIViewer truncates
            let l = eval(a, u, v);
            let rgb = &body[w * h * 6 + i * 3..w * h * 6 + i * 3 + 3];
            std::array::from_fn(|c| f32::from(rgb[c]) * l / 255.0)
        }),
        "PTM_FORMAT_RGB" => Box::new(move |x, y, u, v| {
            let i = (h - 1 - y) * w + x;
            std::array::from_fn(|c| {
                let block = &body[c * w * h * 6 + i * 6..c * w * h * 6 + i * 6 + 6];
                eval(std::array::from_fn(|k| coeff(block, k).trunc()), u, v)
            })
        }),
        other => panic!("the independent reader knows LRGB and RGB, not {other}"),
    };
    (w, h, format, f)
}

#[test]
fn ptm_round_trip_matches_an_exact_float_fit_up_to_quantisation() {
    let fx = Fixture::new(64, 48, 40, SampleDepth::U8);
    let lights = wedgelight_processing::lp::LightFile::read(&fx.capture_lp).expect("lp");
    let stack = ImageStack::load(&lights.images(), &Progress::none()).expect("stack");
    let dirs = lights.directions();
    for (format, flag) in [(PtmFormat::Lrgb, "lrgb"), (PtmFormat::Rgb, "rgb")] {
        let out = fx.path(&format!("res-{flag}"));
        let r = run(&[
            os("process"),
            fx.capture_lp.as_os_str(),
            os("--out"),
            out.as_os_str(),
            os("--ptm"),
            os("--ptm-format"),
            os(flag),
            os("-q"),
        ]);
        assert!(r.status.success(), "{}", String::from_utf8_lossy(&r.stderr));
        let file = out.join("tablet.ptm");
        let (_, from_file) = wedgelight_formats::ptm_file::read(&file).expect("our reader");
        let exact = ptm::fit(stack.view(), &dirs, format, &Progress::none()).expect("float fit");
        let (iw, ih, name, independent) = independent_read(&file);
        assert_eq!((iw, ih), (64, 48));
        let (mut se_file, mut se_float, mut se_indep, mut n) = (0.0f64, 0.0f64, 0.0f64, 0usize);
        for (j, d) in dirs.iter().enumerate() {
            for p in 0..64 * 48 {
                let (x, y) = (p % 64, p / 64);
                let a = from_file.render_pixel(p, d.x, d.y);
                let b = exact.render_pixel(p, d.x, d.y);
                let c = independent(x, y, d.x, d.y);
                for ch in 0..3 {
                    let truth = f64::from(stack.sample(p, j, ch));
                    se_file += (f64::from(a[ch].round().clamp(0.0, 255.0)) - truth).powi(2);
                    se_float += (f64::from(b[ch].clamp(0.0, 255.0)) - truth).powi(2);
                    se_indep += (f64::from(c[ch].round().clamp(0.0, 255.0)) - truth).powi(2);
                    n += 1;
                }
            }
        }
        let rmse = |se: f64| (se / n as f64).sqrt();
        let (file_rmse, float_rmse, indep_rmse) = (rmse(se_file), rmse(se_float), rmse(se_indep));
        println!("{name}: RMSE at the capture's lights, 8-bit levels: float fit {float_rmse:.3}, file {file_rmse:.3}, independent reader {indep_rmse:.3}");
        assert!(
            file_rmse <= float_rmse + 1.0,
            "{name}: file {file_rmse} vs float {float_rmse}"
        );
        assert!(
            (indep_rmse - file_rmse).abs() < 0.05,
            "{name}: independent {indep_rmse} vs ours {file_rmse}"
        );
    }
}

#[test]
fn ptm_render_and_info_as_a_user_runs_them() {
    let fx = Fixture::new(48, 32, 24, SampleDepth::U8);
    let out = fx.path("res");
    let r = run(&[
        os("process"),
        fx.capture_lp.as_os_str(),
        os("--out"),
        out.as_os_str(),
        os("--ptm"),
        os("--ptm-jpeg"),
        os("95"),
        os("-q"),
    ]);
    assert!(r.status.success(), "{}", String::from_utf8_lossy(&r.stderr));
    let report: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(out.join("report.json")).expect("report"))
            .expect("json");
    assert_eq!(report["ptm"]["format"], "PTM_FORMAT_JPEG_LRGB");
    let mean = report["ptm"]["normals_vs_ps_mean_deg"]
        .as_f64()
        .expect("comparison");
    assert!(mean.is_finite() && mean < 20.0, "{mean}");
    let file = out.join("tablet.ptm");
    let info = run(&[os("ptm"), os("info"), file.as_os_str()]);
    let text = String::from_utf8_lossy(&info.stdout);
    assert!(
        info.status.success() && text.contains("PTM_FORMAT_JPEG_LRGB") && text.contains("48 x 32"),
        "{text}"
    );
    let png = fx.path("view.png");
    let r = run(&[
        os("ptm"),
        os("render"),
        file.as_os_str(),
        os("--light"),
        os("-0.5,0.5"),
        os("--out"),
        png.as_os_str(),
    ]);
    assert!(r.status.success(), "{}", String::from_utf8_lossy(&r.stderr));
    let img = image::open(&png).expect("png").to_rgb8();
    assert_eq!(img.dimensions(), (48, 32));
    // Bad input: one sentence each.
    let bad = fx.path("bad.ptm");
    let bytes = std::fs::read(&file).expect("ptm");
    std::fs::write(&bad, &bytes[..bytes.len() / 2]).expect("truncate");
    assert_one_sentence_error(&run(&[os("ptm"), os("info"), bad.as_os_str()]), "bad.ptm");
    std::fs::write(&bad, b"PTM_1.2\nPTM_FORMAT_SPARKLE\n4\n4\n").expect("write");
    assert_one_sentence_error(
        &run(&[
            os("ptm"),
            os("render"),
            bad.as_os_str(),
            os("--light"),
            os("0,0"),
            os("--out"),
            png.as_os_str(),
        ]),
        "PTM_FORMAT_SPARKLE",
    );
    assert_one_sentence_error(
        &run(&[
            os("ptm"),
            os("render"),
            file.as_os_str(),
            os("--light"),
            os("2,2"),
            os("--out"),
            png.as_os_str(),
        ]),
        "unit disc",
    );
    let odd = Fixture::new(30, 20, 12, SampleDepth::U8);
    let r = run(&[
        os("process"),
        odd.capture_lp.as_os_str(),
        os("--out"),
        odd.path("r").as_os_str(),
        os("--ptm"),
        os("--ptm-jpeg"),
        os("90"),
        os("-q"),
    ]);
    assert_one_sentence_error(&r, "multiple of 8");
}

#[test]
fn depth_and_mesh_from_process() {
    let fx = Fixture::new(64, 48, 24, SampleDepth::U8);
    let out = fx.path("res");
    let mask = fx.path("mask.png");
    wedgelight_processing::maps::save_image(
        &mask,
        &wedgelight_processing::maps::mask_png(64, 48, &fx.tablet.tablet_mask),
    )
    .expect("mask");
    let r = run(&[
        os("process"),
        fx.capture_lp.as_os_str(),
        os("--out"),
        out.as_os_str(),
        os("--mask"),
        mask.as_os_str(),
        os("--depth"),
        os("--mesh"),
        os("--obj"),
        os("--mm-per-pixel"),
        os("0.5"),
        os("-q"),
    ]);
    assert!(r.status.success(), "{}", String::from_utf8_lossy(&r.stderr));
    let report: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(out.join("report.json")).expect("report"))
            .expect("json");
    assert_eq!(report["depth"]["solver"], "masked");
    assert_eq!(report["depth"]["unit"], "mm");
    let (dw, dh, depth) =
        wedgelight_processing::maps::read_exr_grey(&out.join("depth.exr")).expect("depth.exr");
    assert_eq!((dw, dh), (64, 48));
    let outside_nan = depth
        .iter()
        .zip(&fx.tablet.tablet_mask)
        .filter(|(_, &m)| !m)
        .all(|(d, _)| d.is_nan());
    assert!(depth
        .iter()
        .zip(&fx.tablet.tablet_mask)
        .filter(|(_, &m)| m)
        .all(|(d, _)| d.is_finite()));
    assert!(outside_nan, "NaN outside the mask");
    let ply = std::fs::read(out.join("mesh.ply")).expect("ply");
    let header_end = ply
        .windows(11)
        .position(|w| w == b"end_header\n")
        .expect("header");
    let header = String::from_utf8_lossy(&ply[..header_end]);
    assert!(
        header.starts_with("ply\nformat binary_little_endian 1.0"),
        "{header}"
    );
    let vertices = report["depth"]["mesh_vertices"].as_u64().expect("count");
    assert!(header.contains(&format!("element vertex {vertices}")));
    assert_eq!(
        vertices as usize,
        fx.tablet.tablet_mask.iter().filter(|&&m| m).count()
    );
    assert!(out.join("mesh.obj").is_file());
}

/// HSH weights as published (Gautron et al.; RTIViewer), written out again here.
fn hsh_weights(l: [f32; 3]) -> [f64; 9] {
    use std::f64::consts::PI;
    let theta = f64::from(l[2]).acos().min(PI / 2.0 - 1e-3);
    let mut phi = f64::from(l[1]).atan2(f64::from(l[0]));
    if phi < 0.0 {
        phi += 2.0 * PI;
    }
    let (ct, cp, sp) = (theta.cos(), phi.cos(), phi.sin());
    let ct2 = ct * ct;
    let r = (ct - ct2).sqrt();
    [
        1.0 / (2.0 * PI).sqrt(),
        (6.0 / PI).sqrt() * cp * r,
        (3.0 / (2.0 * PI)).sqrt() * (-1.0 + 2.0 * ct),
        (6.0 / PI).sqrt() * r * sp,
        (30.0 / PI).sqrt() * (2.0 * phi).cos() * (-ct + ct2),
        (30.0 / PI).sqrt() * cp * (-1.0 + 2.0 * ct) * r,
        (5.0 / (2.0 * PI)).sqrt() * (1.0 - 6.0 * ct + 6.0 * ct2),
        (30.0 / PI).sqrt() * (-1.0 + 2.0 * ct) * r * sp,
        (30.0 / PI).sqrt() * (-ct + ct2) * (2.0 * phi).sin(),
    ]
}

#[test]
fn hsh_rti_written_by_process_reads_back_independently() {
    let fx = Fixture::new(40, 30, 30, SampleDepth::U8);
    let out = fx.path("res");
    let r = run(&[
        os("process"),
        fx.capture_lp.as_os_str(),
        os("--out"),
        out.as_os_str(),
        os("--rti"),
        os("-q"),
    ]);
    assert!(r.status.success(), "{}", String::from_utf8_lossy(&r.stderr));
    let data = std::fs::read(out.join("tablet.rti")).expect("rti");
    // Independent reader: three non-comment header lines, floats, bytes, rows top-down.
    let mut pos = 0;
    let mut lines = Vec::new();
    while lines.len() < 3 {
        let end = pos + data[pos..].iter().position(|&b| b == b'\n').expect("line");
        let l = String::from_utf8(data[pos..end].to_vec()).expect("ascii");
        if !l.starts_with('#') {
            lines.push(l);
        }
        pos = end + 1;
    }
    assert_eq!(lines, ["3", "40 30 3", "9 2 1"]);
    let f = |i: usize| {
        f32::from_le_bytes(
            data[pos + 4 * i..pos + 4 * i + 4]
                .try_into()
                .expect("4 bytes"),
        )
    };
    let (scale, bias): (Vec<f32>, Vec<f32>) = ((0..9).map(f).collect(), (9..18).map(f).collect());
    let body = &data[pos + 72..];
    assert_eq!(body.len(), 40 * 30 * 3 * 9);
    let lights = wedgelight_processing::lp::LightFile::read(&fx.capture_lp).expect("lp");
    let stack = ImageStack::load(&lights.images(), &Progress::none()).expect("stack");
    let exact = wedgelight_processing::hsh::fit(stack.view(), &lights.directions()).expect("fit");
    let (mut se_file, mut se_float, mut n) = (0.0f64, 0.0f64, 0usize);
    for (j, d) in lights.directions().iter().enumerate() {
        let w = hsh_weights(d.to_array());
        for p in 0..40 * 30 {
            let float = exact.render_pixel(p, d.to_array());
            for c in 0..3 {
                let v: f64 = (0..9)
                    .map(|k| {
                        (f64::from(body[(p * 3 + c) * 9 + k]) / 255.0 * f64::from(scale[k])
                            + f64::from(bias[k]))
                            * w[k]
                    })
                    .sum();
                let truth = f64::from(stack.sample(p, j, c)) / 255.0;
                se_file += (v.clamp(0.0, 1.0) - truth).powi(2);
                se_float += (f64::from(float[c]).clamp(0.0, 1.0) - truth).powi(2);
                n += 1;
            }
        }
    }
    let (file, float) = (
        (se_file / n as f64).sqrt() * 255.0,
        (se_float / n as f64).sqrt() * 255.0,
    );
    println!("HSH RTI: RMSE at the capture's lights, 8-bit levels: float fit {float:.3}, file read independently {file:.3}");
    assert!(file <= float + 1.5, "{file} vs {float}");
}
