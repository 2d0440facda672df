//! `wedgelight relight` as a user runs it: the default formula, styles,
//! presets, the sidecar, linear output and bad input.

use std::ffi::OsStr;
use std::path::Path;

use wedgelight_tests::{assert_one_sentence_error, wedgelight};

fn run(args: &[&str]) -> std::process::Output {
    let os: Vec<&OsStr> = args.iter().map(OsStr::new).collect();
    wedgelight(&os)
}

fn s(p: &Path) -> &str {
    p.to_str().expect("utf-8")
}

/// A 3x1 result folder: flat, tilted right, undefined.
fn results(dir: &Path) {
    let normals = [[0.0, 0.0, 1.0], [0.6, 0.0, 0.8], [f32::NAN; 3]];
    let albedo = [[0.5, 0.25, 1.0], [0.8, 0.8, 0.8], [f32::NAN; 3]];
    std::fs::create_dir_all(dir).expect("dir");
    wedgelight_processing::maps::write_exr_rgb(&dir.join("normals.exr"), 3, 1, &normals)
        .expect("normals");
    wedgelight_processing::maps::write_exr_rgb(&dir.join("albedo.exr"), 3, 1, &albedo)
        .expect("albedo");
}

fn srgb(v: f32) -> u8 {
    let v = v.clamp(0.0, 1.0);
    let s = if v <= 0.003_130_8 {
        12.92 * v
    } else {
        1.055 * v.powf(1.0 / 2.4) - 0.055
    };
    (s * 255.0).round() as u8
}

#[test]
fn the_default_view_is_srgb_of_albedo_times_cosine_under_the_upper_left_light() {
    let dir = tempfile::tempdir().expect("tmp");
    let res = dir.path().join("res");
    results(&res);
    let out = dir.path().join("view.png");
    let r = run(&["relight", s(&res), "--out", s(&out)]);
    assert!(r.status.success(), "{}", String::from_utf8_lossy(&r.stderr));
    let img = image::open(&out).expect("png").to_rgb8();
    let l = [-0.5f32, 0.5, std::f32::consts::FRAC_1_SQRT_2];
    let cos0 = l[2];
    let cos1 = (0.6 * l[0] + 0.8 * l[2]).max(0.0);
    assert_eq!(
        img.get_pixel(0, 0).0,
        [srgb(0.5 * cos0), srgb(0.25 * cos0), srgb(cos0)]
    );
    assert_eq!(img.get_pixel(1, 0).0, [srgb(0.8 * cos1); 3]);
    assert_eq!(img.get_pixel(2, 0).0, [0; 3], "undefined pixels are black");
    let side: serde_json::Value = serde_json::from_str(
        &std::fs::read_to_string(dir.path().join("view.png.json")).expect("sidecar"),
    )
    .expect("json");
    assert_eq!(side["style"], "dry");
    assert_eq!(side["setup"]["lights"].as_array().expect("lights").len(), 1);
    assert!(
        side["filter_plugin"]
            .as_str()
            .is_some_and(|p| p.contains("wedgelight_plugin_npr")),
        "{side}"
    );
}

#[test]
fn lights_colours_styles_presets_and_linear_output() {
    let dir = tempfile::tempdir().expect("tmp");
    let res = dir.path().join("res");
    results(&res);
    // Two coloured lights: the sum of each.
    let out = dir.path().join("two.png");
    let r = run(&[
        "relight",
        s(&res),
        "--out",
        s(&out),
        "--light",
        "0,0,1:1,0.5,0.25:2",
        "--light",
        "1,0,0:0,0,1",
    ]);
    assert!(r.status.success(), "{}", String::from_utf8_lossy(&r.stderr));
    let img = image::open(&out).expect("png").to_rgb8();
    // Pixel 1: n.l1 = 0.8, n.l2 = 0.6.
    let want = [
        0.8 * (2.0 * 0.8),
        0.8 * (1.0 * 0.8),
        0.8 * (0.5 * 0.8 + 0.6),
    ];
    assert_eq!(img.get_pixel(1, 0).0, want.map(srgb));
    // 16-bit linear.
    let lin = dir.path().join("lin.png");
    let r = run(&[
        "relight",
        s(&res),
        "--out",
        s(&lin),
        "--light",
        "0,0,1",
        "--linear",
        "--style",
        "shaded",
    ]);
    assert!(r.status.success(), "{}", String::from_utf8_lossy(&r.stderr));
    let img = image::open(&lin).expect("png").to_rgb16();
    assert_eq!(
        img.get_pixel(0, 0).0,
        [(0.8f32 * 65535.0).round() as u16; 3],
        "shaded: uniform albedo 0.8"
    );
    // Presets: save one, use it, and the built-ins.
    let preset = dir.path().join("mine.json");
    let r = run(&[
        "relight",
        s(&res),
        "--out",
        s(&dir.path().join("a.tif")),
        "--light",
        "0.3,0.3,0.9:1,0.9,0.8:1.5",
        "--save-preset",
        s(&preset),
    ]);
    assert!(r.status.success(), "{}", String::from_utf8_lossy(&r.stderr));
    let r = run(&[
        "relight",
        s(&res),
        "--out",
        s(&dir.path().join("b.tif")),
        "--preset",
        s(&preset),
    ]);
    assert!(r.status.success(), "{}", String::from_utf8_lossy(&r.stderr));
    let a = image::open(dir.path().join("a.tif"))
        .expect("tif")
        .to_rgb8();
    let b = image::open(dir.path().join("b.tif"))
        .expect("tif")
        .to_rgb8();
    assert_eq!(a, b, "a saved preset reproduces the view");
    for preset in [
        "upper-left",
        "overhead",
        "raking-upper-left",
        "raking-upper-right",
        "raking-lower-left",
        "raking-lower-right",
    ] {
        for style in [
            "wet",
            "exaggerated:3",
            "curvature",
            "normals",
            "exaggerated:4+curvature",
            "specular-enhancement",
            "unsharp",
        ] {
            let r = run(&[
                "relight",
                s(&res),
                "--out",
                s(&dir.path().join("p.png")),
                "--preset",
                preset,
                "--style",
                style,
            ]);
            assert!(
                r.status.success(),
                "{preset} {style}: {}",
                String::from_utf8_lossy(&r.stderr)
            );
        }
    }
}

#[test]
fn bad_relight_input_is_one_sentence() {
    let dir = tempfile::tempdir().expect("tmp");
    let res = dir.path().join("res");
    results(&res);
    let o = dir.path().join("v.png");
    let out = s(&o);
    let nowhere = dir.path().join("nowhere");
    for (args, needle) in [
        (vec!["relight", s(&nowhere), "--out", out], "normals.exr"),
        (
            vec!["relight", s(&res), "--out", out, "--style", "glitter"],
            "glitter",
        ),
        (
            vec!["relight", s(&res), "--out", out, "--preset", "sunset"],
            "sunset",
        ),
        (
            vec!["relight", s(&res), "--out", out, "--light", "0,0,0"],
            "zero",
        ),
        (
            vec![
                "relight",
                s(&res),
                "--out",
                out,
                "--light",
                "0,0,1",
                "--light",
                "0,0,1",
                "--light",
                "0,0,1",
                "--light",
                "0,0,1",
                "--light",
                "0,0,1",
            ],
            "at most 4",
        ),
        (
            vec!["relight", s(&res), "--out", s(&dir.path().join("v.bmp"))],
            ".png",
        ),
        (
            vec![
                "relight",
                s(&res),
                "--out",
                s(&dir.path().join("v.jpg")),
                "--linear",
            ],
            "16 bits",
        ),
    ] {
        assert_one_sentence_error(&run(&args), needle);
    }
}

#[test]
fn relight_on_the_gpu_matches_the_cpu_where_an_adapter_exists() {
    if let Err(why) = wedgelight_gpu::GpuRelighter::new() {
        // CI sets the switch where Mesa's lavapipe is installed: there a
        // missing adapter is a failure, not a silent pass.
        assert!(
            std::env::var("WEDGELIGHT_REQUIRE_GPU").as_deref() != Ok("1"),
            "WEDGELIGHT_REQUIRE_GPU=1 but {why}"
        );
        eprintln!("SKIPPED: no GPU adapter here ({why})");
        return;
    }
    let dir = tempfile::tempdir().expect("tmp");
    let res = dir.path().join("res");
    results(&res);
    for style in ["dry", "wet", "exaggerated:3+curvature"] {
        let cpu = dir.path().join("cpu.png");
        let gpu = dir.path().join("gpu.png");
        let r = run(&["relight", s(&res), "--out", s(&cpu), "--style", style]);
        assert!(r.status.success(), "{}", String::from_utf8_lossy(&r.stderr));
        let r = run(&[
            "relight",
            s(&res),
            "--out",
            s(&gpu),
            "--style",
            style,
            "--gpu",
        ]);
        assert!(r.status.success(), "{}", String::from_utf8_lossy(&r.stderr));
        let (a, b) = (
            image::open(&cpu).expect("cpu").to_rgb8(),
            image::open(&gpu).expect("gpu").to_rgb8(),
        );
        for (p, q) in a.pixels().zip(b.pixels()) {
            for c in 0..3 {
                assert!(
                    (i16::from(p[c]) - i16::from(q[c])).abs() <= 1,
                    "{style}: {p:?} vs {q:?}"
                );
            }
        }
    }
}

#[test]
fn a_view_larger_than_one_band_equals_the_whole_view_rendered_at_once() {
    // 1100x1000 is more than one band (2^20 pixels): the seam must not show,
    // also for the styles that read neighbours or whole-image statistics.
    let dir = tempfile::tempdir().expect("tmp");
    let (w, h) = (1100usize, 1000usize);
    let normals: Vec<[f32; 3]> = (0..w * h)
        .map(|p| {
            let (x, y) = ((p % w) as f32, (p / w) as f32);
            let (nx, ny) = (0.3 * (x * 0.02).sin(), 0.3 * (y * 0.031).cos());
            let l = (nx * nx + ny * ny + 1.0).sqrt();
            [nx / l, ny / l, 1.0 / l]
        })
        .collect();
    let albedo = vec![[0.6f32, 0.5, 0.4]; w * h];
    let res = dir.path().join("res");
    std::fs::create_dir_all(&res).expect("dir");
    wedgelight_processing::maps::write_exr_rgb(&res.join("normals.exr"), w, h, &normals)
        .expect("n");
    wedgelight_processing::maps::write_exr_rgb(&res.join("albedo.exr"), w, h, &albedo).expect("a");
    for style in ["exaggerated:3+curvature", "unsharp"] {
        let out = dir
            .path()
            .join(format!("{}.png", style.replace([':', '+'], "_")));
        let r = run(&[
            "relight",
            s(&res),
            "--out",
            s(&out),
            "--style",
            style,
            "--light",
            "0.5,0.3,0.8",
        ]);
        assert!(r.status.success(), "{}", String::from_utf8_lossy(&r.stderr));
        let got = image::open(&out).expect("png").to_rgb8();
        let setup = wedgelight_processing::relight::LightSetup {
            lights: vec![wedgelight_processing::relight::Light {
                direction: [0.5, 0.3, 0.8],
                colour: [1.0; 3],
                intensity: 1.0,
            }],
            ambient: [0.0; 3],
        };
        let parsed = wedgelight_processing::relight::Style::parse(style).expect("style");
        let whole = wedgelight_processing::relight::render(
            wedgelight_processing::maps::MapsRef::new(&normals, &albedo, w, h),
            &setup,
            &parsed,
            &Default::default(),
        )
        .expect("render");
        let mut worst = 0i32;
        for (p, c) in got.pixels().zip(&whole) {
            for k in 0..3 {
                let want = i32::from(wedgelight_processing::maps::srgb8(c[k]));
                worst = worst.max((i32::from(p.0[k]) - want).abs());
            }
        }
        assert!(
            worst <= 1,
            "{style}: differs by {worst} levels from the whole view"
        );
    }
}
