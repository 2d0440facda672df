//! The plugin boundary: the workspace's plugins give the same answers as
//! direct calls, and broken plugins are refused or reported while the host
//! keeps working.

use std::ffi::OsStr;
use std::path::{Path, PathBuf};

use wedgelight_plugin_api::{FilterRequest, Kind, Origin, PluginHost};
use wedgelight_processing::ps::{self, PsInput, PsOptions, SolverId};
use wedgelight_processing::stack::{ImageStack, SampleDepth};
use wedgelight_processing::{Progress, Vec3};
use wedgelight_tests::{assert_one_sentence_error, binary, Fixture};

/// A library of this build, by its crate's lib name.
fn built(lib: &str) -> PathBuf {
    let dir = binary().parent().expect("target dir").to_path_buf();
    let p = dir.join(format!(
        "{}{lib}{}",
        std::env::consts::DLL_PREFIX,
        std::env::consts::DLL_SUFFIX
    ));
    assert!(
        p.is_file(),
        "{} is missing: run `cargo build --workspace` first",
        p.display()
    );
    p
}

/// Copies a built library into `dir` under a name the loader picks up.
fn install(lib: &str, dir: &Path, as_name: &str) -> PathBuf {
    let to = dir.join(format!(
        "{}wedgelight_plugin_{as_name}{}",
        std::env::consts::DLL_PREFIX,
        std::env::consts::DLL_SUFFIX
    ));
    std::fs::copy(built(lib), &to).expect("copy plugin");
    to
}

fn run(args: &[&OsStr]) -> std::process::Output {
    wedgelight_tests::wedgelight(args)
}

fn os(s: &str) -> &OsStr {
    OsStr::new(s)
}

/// A folder with one of each broken plugin, plus the misbehaving solvers.
fn broken_folder() -> tempfile::TempDir {
    let dir = tempfile::tempdir().expect("tmp");
    install("wedgelight_testplugin_bad_abi", dir.path(), "bad_abi");
    install("wedgelight_testplugin_no_entry", dir.path(), "no_entry");
    install("wedgelight_testplugin_init_fails", dir.path(), "init_fails");
    install(
        "wedgelight_testplugin_init_panics",
        dir.path(),
        "init_panics",
    );
    install(
        "wedgelight_testplugin_misbehaving",
        dir.path(),
        "misbehaving",
    );
    let fake = dir.path().join(format!(
        "{}wedgelight_plugin_fake{}",
        std::env::consts::DLL_PREFIX,
        std::env::consts::DLL_SUFFIX
    ));
    std::fs::write(&fake, b"this is a text file, not a library\n").expect("fake");
    dir
}

#[test]
fn broken_plugins_are_refused_with_their_reasons_and_the_rest_load() {
    let dir = broken_folder();
    let out = run(&[
        os("plugins"),
        os("--plugins"),
        dir.path().as_os_str(),
        os("--json"),
    ]);
    assert!(
        out.status.success(),
        "exit 0 even with refusals: {}",
        String::from_utf8_lossy(&out.stderr)
    );
    let doc: serde_json::Value = serde_json::from_slice(&out.stdout).expect("json");
    let refused = doc["refused"].as_array().expect("refused");
    let reason = |name: &str| -> String {
        refused
            .iter()
            .find(|r| r["path"].as_str().is_some_and(|p| p.contains(name)))
            .map(|r| r["reason"].as_str().unwrap_or("").to_owned())
            .unwrap_or_else(|| panic!("{name} not refused: {doc}"))
    };
    assert!(
        reason("bad_abi").contains("ABI version 999"),
        "{}",
        reason("bad_abi")
    );
    assert!(
        reason("no_entry").contains("wedgelight_plugin_entry"),
        "{}",
        reason("no_entry")
    );
    assert!(
        reason("init_fails").contains("the licence file is missing"),
        "{}",
        reason("init_fails")
    );
    assert!(
        reason("init_panics").contains("crashed (a Rust panic: deliberately, in init)"),
        "{}",
        reason("init_panics")
    );
    assert!(
        reason("fake").contains("not a loadable library"),
        "{}",
        reason("fake")
    );
    let ids: Vec<&str> = doc["plugins"]
        .as_array()
        .expect("plugins")
        .iter()
        .filter_map(|p| p["id"].as_str())
        .collect();
    for id in ["test-panics", "test-fails", "ps-robust", "ps-l2"] {
        assert!(ids.contains(&id), "{id} loads: {ids:?}");
    }
    // The human listing says the same, and nothing panics.
    let out = run(&[os("plugins"), os("--plugins"), dir.path().as_os_str()]);
    let text = String::from_utf8_lossy(&out.stdout);
    assert!(
        out.status.success() && text.contains("Refused:") && text.contains("ps-robust"),
        "{text}"
    );
    assert!(!String::from_utf8_lossy(&out.stderr).contains("panicked"));
}

#[test]
fn a_panicking_or_failing_solver_is_one_sentence_and_the_host_keeps_working() {
    let dir = broken_folder();
    let fx = Fixture::new(32, 24, 12, SampleDepth::U8);
    let res = fx.path("res");
    for (solver, needle) in [
        (
            "test-panics",
            "crashed (a Rust panic: deliberately, with 12 lights)",
        ),
        ("test-fails", "this solver always fails"),
    ] {
        let out = run(&[
            os("process"),
            fx.capture_lp.as_os_str(),
            os("--out"),
            res.as_os_str(),
            os("--plugins"),
            dir.path().as_os_str(),
            os("--solver"),
            os(solver),
            os("-q"),
        ]);
        assert_one_sentence_error(&out, needle);
        assert!(!res.join("report.json").exists(), "no partial output");
    }
    // In one process: the panic is contained, and the next call works.
    let host = PluginHost::load(&[
        (dir.path().to_path_buf(), Origin::Flag),
        (
            binary().parent().expect("dir").to_path_buf(),
            Origin::BesideExecutable,
        ),
    ]);
    let stack = ImageStack::load(
        &wedgelight_processing::lp::LightFile::read(&fx.capture_lp)
            .expect("lp")
            .images(),
        &Progress::none(),
    )
    .expect("stack");
    let lights = wedgelight_processing::lp::LightFile::read(&fx.capture_lp)
        .expect("lp")
        .directions();
    let panics = host.find(Kind::Solver, "test-panics").expect("loaded");
    let robust = host.find(Kind::Solver, "ps-robust").expect("loaded");
    for _ in 0..3 {
        let e = solve_with(panics, &stack, &lights).expect_err("panics");
        assert_eq!(e.status, wedgelight_plugin_api::Status::Panicked);
        solve_with(robust, &stack, &lights).expect("the host keeps working");
    }
}

fn solve_with(
    plugin: &wedgelight_plugin_api::LoadedPlugin,
    stack: &ImageStack,
    lights: &[Vec3],
) -> Result<Vec<[f32; 3]>, wedgelight_plugin_api::CallError> {
    let view = stack.view();
    let pixels = view.width() * view.height();
    let samples = match view.samples() {
        wedgelight_processing::stack::Samples::U8(v) => wedgelight_plugin_api::Samples::U8(v),
        wedgelight_processing::stack::Samples::U16(v) => wedgelight_plugin_api::Samples::U16(v),
        wedgelight_processing::stack::Samples::F32(v) => wedgelight_plugin_api::Samples::F32(v),
    };
    let dirs: Vec<f32> = lights.iter().flat_map(|d| d.to_array()).collect();
    let req = wedgelight_plugin_api::SolveRequest {
        stack: wedgelight_plugin_api::StackRef {
            width: view.width(),
            height: view.height(),
            channels: view.channels(),
            lights: view.len(),
            tile_pixels: wedgelight_processing::stack::TILE_PIXELS,
            samples,
            saturation_level: view.saturation_level(),
        },
        directions: &dirs,
        mask: None,
        calibration_json: None,
        options_json: "",
    };
    let mut normals = vec![[0f32; 3]; pixels];
    let mut albedo = vec![[0f32; 3]; pixels];
    let mut inliers = vec![0u16; pixels];
    let mut residual = vec![0f32; pixels];
    let mut out = wedgelight_plugin_api::SolveBuffers {
        normals: normals.as_flattened_mut(),
        albedo: albedo.as_flattened_mut(),
        inliers: &mut inliers,
        residual: &mut residual,
    };
    plugin.solve(&req, &mut out, None, None)?;
    Ok(normals)
}

fn same_bits(a: &[[f32; 3]], b: &[[f32; 3]]) -> bool {
    a.len() == b.len()
        && a.iter()
            .flatten()
            .zip(b.iter().flatten())
            .all(|(x, y)| x.to_bits() == y.to_bits())
}

#[test]
fn process_through_the_plugins_is_bit_identical_to_direct_calls() {
    let fx = Fixture::new(80, 60, 24, SampleDepth::U8);
    let lights = wedgelight_processing::lp::LightFile::read(&fx.capture_lp).expect("lp");
    let stack = ImageStack::load(&lights.images(), &Progress::none()).expect("stack");
    let dirs = lights.directions();
    for solver in ["ps-robust", "ps-l2"] {
        let res = fx.path(solver);
        let out = run(&[
            os("process"),
            fx.capture_lp.as_os_str(),
            os("--out"),
            res.as_os_str(),
            os("--solver"),
            os(solver),
            os("-q"),
        ]);
        assert!(
            out.status.success(),
            "{}",
            String::from_utf8_lossy(&out.stderr)
        );
        let report: serde_json::Value = serde_json::from_str(
            &std::fs::read_to_string(res.join("report.json")).expect("report"),
        )
        .expect("json");
        assert!(
            report["solver_plugin"]
                .as_str()
                .is_some_and(|p| p.contains("wedgelight_plugin_ps")),
            "solved through the plugin: {report}"
        );
        let direct = ps::solve(
            &PsInput {
                stack: stack.view(),
                directions: &dirs,
                calibration: None,
                mask: None,
                near: None,
                cfa: None,
            },
            &PsOptions {
                solver: SolverId::from_id(solver).expect("id"),
                ..PsOptions::default()
            },
            &Progress::none(),
        )
        .expect("direct");
        let (_, _, via_plugin) =
            wedgelight_processing::maps::read_exr_rgb(&res.join("normals.exr")).expect("exr");
        assert!(
            same_bits(&via_plugin, &direct.normals),
            "{solver}: normals differ"
        );
        let (_, _, albedo) =
            wedgelight_processing::maps::read_exr_rgb(&res.join("albedo.exr")).expect("exr");
        assert!(
            same_bits(&albedo, &direct.albedo),
            "{solver}: albedo differs"
        );
        assert_eq!(report["pixels"]["solved"], direct.stats.solved);
        assert_eq!(report["pixels"]["inliers_mean"], direct.stats.inliers_mean);
    }
}

#[test]
fn duplicate_ids_first_wins_and_the_other_is_reported() {
    let a = tempfile::tempdir().expect("tmp");
    let b = tempfile::tempdir().expect("tmp");
    install("wedgelight_plugin_ps", a.path(), "ps_copy_a");
    install("wedgelight_plugin_ps", b.path(), "ps_copy_b");
    let host = PluginHost::load(&[
        (a.path().to_path_buf(), Origin::Flag),
        (b.path().to_path_buf(), Origin::Flag),
    ]);
    let robust = host.find(Kind::Solver, "ps-robust").expect("loaded");
    assert!(robust.path.starts_with(a.path()), "the first wins");
    let dup: Vec<_> = host
        .refused
        .iter()
        .filter(|r| r.reason.contains("already taken"))
        .collect();
    assert_eq!(
        dup.len(),
        2,
        "both ids of the second copy: {:?}",
        host.refused
    );
}

#[test]
fn the_example_plugin_shades_as_documented() {
    let host = PluginHost::load(&[(
        binary().parent().expect("dir").to_path_buf(),
        Origin::BesideExecutable,
    )]);
    let shade = host
        .find(Kind::Filter, "example-shade")
        .expect("the example loads");
    let normals = [0.0, 0.0, 1.0, 0.6, 0.0, 0.8, f32::NAN, f32::NAN, f32::NAN];
    let albedo = [0.5, 0.25, 1.0, 1.0, 1.0, 1.0, 1.0, 1.0, 1.0];
    let mut rgb = [9.0f32; 9];
    let req = FilterRequest {
        width: 3,
        height: 1,
        normals: &normals,
        albedo: &albedo,
        params_json: r#"{"version":1,"light":[1,0,0]}"#,
    };
    shade.filter(&req, &mut rgb).expect("filter");
    assert_eq!(rgb, [0.0, 0.0, 0.0, 0.6, 0.6, 0.6, 0.0, 0.0, 0.0]);
    let mut rgb = [0.0f32; 6];
    let short = FilterRequest { width: 3, ..req };
    assert!(
        shade.filter(&short, &mut rgb).is_err(),
        "a wrong-size buffer is refused before the call"
    );
}

#[test]
fn plugins_lists_the_workspace_plugins_and_exits_0() {
    let out = run(&[os("plugins")]);
    let text = String::from_utf8_lossy(&out.stdout);
    assert!(out.status.success());
    for id in ["ps-robust", "ps-l2", "example-shade"] {
        assert!(text.contains(id), "{text}");
    }
    let missing = run(&[os("plugins"), os("--plugins"), os("/nonexistent/plugins")]);
    assert!(missing.status.success());
    assert!(String::from_utf8_lossy(&missing.stdout).contains("does not exist"));
}

#[test]
fn the_ptm_plugin_fits_exactly_what_processing_fits() {
    let fx = Fixture::new(40, 30, 16, SampleDepth::U8);
    let lights = wedgelight_processing::lp::LightFile::read(&fx.capture_lp).expect("lp");
    let stack = ImageStack::load(&lights.images(), &Progress::none()).expect("stack");
    let host = PluginHost::load(&[(
        binary().parent().expect("dir").to_path_buf(),
        Origin::BesideExecutable,
    )]);
    let plugin = host
        .find(Kind::PtmFitter, "ptm")
        .expect("the ptm plugin loads");
    for format in [
        wedgelight_processing::ptm::PtmFormat::Lrgb,
        wedgelight_processing::ptm::PtmFormat::Rgb,
    ] {
        let via = wedgelight_core::plugins::fit_ptm(
            plugin,
            stack.view(),
            &lights.directions(),
            format,
            &Progress::none(),
        )
        .expect("plugin fit");
        let direct = wedgelight_processing::ptm::fit(
            stack.view(),
            &lights.directions(),
            format,
            &Progress::none(),
        )
        .expect("direct fit");
        assert_eq!(via, direct, "{format:?}");
    }
}

#[test]
fn the_npr_plugin_renders_what_processing_renders() {
    use wedgelight_processing::relight::{self, LightSetup, Style, StyleOptions};
    let host = PluginHost::load(&[(
        binary().parent().expect("dir").to_path_buf(),
        Origin::BesideExecutable,
    )]);
    let (w, h) = (9usize, 7usize);
    let normals: Vec<[f32; 3]> = (0..w * h)
        .map(|p| {
            let (x, y) = ((p % w) as f32 - 4.0, (p / w) as f32 - 3.0);
            let n = [0.1 * x, -0.1 * y, 1.0];
            let l = (n[0] * n[0] + n[1] * n[1] + 1.0f32).sqrt();
            [n[0] / l, n[1] / l, n[2] / l]
        })
        .collect();
    let albedo: Vec<[f32; 3]> = (0..w * h)
        .map(|p| [0.3 + 0.01 * p as f32, 0.5, 0.2])
        .collect();
    for (id, style, params) in [
        ("npr-relight", "wet", r#"{"version":1,"style":"wet"}"#),
        ("npr-shaded", "shaded", ""),
        (
            "npr-exaggerated",
            "exaggerated:3",
            r#"{"version":1,"exaggeration":3}"#,
        ),
        ("npr-curvature", "curvature", ""),
        ("npr-normals", "normals", ""),
        (
            "npr-relight",
            "exaggerated:4+curvature",
            r#"{"version":1,"style":"exaggerated:4+curvature"}"#,
        ),
    ] {
        let plugin = host
            .find(Kind::Filter, id)
            .unwrap_or_else(|| panic!("{id} loads"));
        let via = wedgelight_core::plugins::filter(plugin, &normals, &albedo, w, h, params)
            .expect("filter");
        let direct = relight::render(
            wedgelight_processing::maps::MapsRef::new(&normals, &albedo, w, h),
            &LightSetup::default(),
            &Style::parse(style).expect("style"),
            &StyleOptions::default(),
        )
        .expect("render");
        assert!(same_bits(&via, &direct), "{id} {style}");
    }
    let plugin = host.find(Kind::Filter, "npr-relight").expect("loads");
    let e = wedgelight_core::plugins::filter(
        plugin,
        &normals,
        &albedo,
        w,
        h,
        r#"{"version":1,"style":"glitter"}"#,
    )
    .expect_err("bad style");
    assert!(e.to_string().contains("glitter"), "{e}");
}

#[test]
fn the_annotation_store_keeps_records_history_and_unicode() {
    let host = PluginHost::load(&[(
        binary().parent().expect("dir").to_path_buf(),
        Origin::BesideExecutable,
    )]);
    let store = host
        .find(Kind::AnnotationStore, "annotations")
        .expect("the annotations plugin loads");
    let dir = tempfile::tempdir().expect("tmp");
    let db = dir.path().join("tablets.sqlite");
    let db_s = db.to_str().expect("utf-8").to_owned();
    let ask = |req: serde_json::Value| -> Result<serde_json::Value, String> {
        store
            .request(&req.to_string())
            .map(|a| serde_json::from_str(&a).expect("json answer"))
            .map_err(|e| e.message)
    };
    let opened = ask(serde_json::json!({"version": 1, "db": db_s, "op": "open"})).expect("open");
    assert_eq!(opened["schema_version"], 2);
    let tablet = ask(serde_json::json!({"version": 1, "db": db_s, "op": "put_tablet", "author": "kiosk",
        "tablet": {"museum_number": "BM 92668", "p_number": "P123456", "period": "Old Babylonian", "genre": "letter", "dimensions_mm": [52.0, 38.5, 21.0]}}))
        .expect("tablet")["id"]
        .as_i64()
        .expect("id");
    let side = ask(serde_json::json!({"version": 1, "db": db_s, "op": "put_side", "side": {"tablet_id": tablet, "side": "obverse", "capture_folder": "cap"}}))
        .expect("side")["id"]
        .as_i64()
        .expect("id");
    let text = "a-na ᵈUTU-ši-ḫa-ṣi-ir qí-bí-ma ša₂ ṭup-pí ₃";
    let ann = ask(serde_json::json!({"version": 1, "db": db_s, "op": "put_annotation", "author": "M. Šulgi",
        "annotation": {"side_id": side, "region": {"polygon": [[10, 10], [40, 12], [30, 44]]}, "body": {"kind": "transliteration", "text": text, "language": "akk-Latn"}}}))
        .expect("annotation")["id"]
        .as_i64()
        .expect("id");
    let found = ask(
        serde_json::json!({"version": 1, "db": db_s, "op": "list_annotations", "text": "ṭup-pí"}),
    )
    .expect("search");
    assert_eq!(
        found["records"][0]["body"]["text"], text,
        "Unicode survives unchanged"
    );
    let by_p = ask(
        serde_json::json!({"version": 1, "db": db_s, "op": "find_tablets", "p_number": "P123456"}),
    )
    .expect("find");
    assert_eq!(by_p["records"][0]["museum_number"], "BM 92668");
    // An edit keeps the old text in the history.
    ask(serde_json::json!({"version": 1, "db": db_s, "op": "put_annotation", "author": "editor",
        "annotation": {"id": ann, "side_id": side, "region": {"box": [1, 2, 3, 4]}, "body": {"kind": "comment", "text": "erased"}}}))
        .expect("update");
    let hist = ask(serde_json::json!({"version": 1, "db": db_s, "op": "history", "table": "annotations", "id": ann})).expect("history");
    let entries = hist["entries"].as_array().expect("entries");
    assert_eq!(entries.len(), 2);
    assert_eq!(entries[1]["old"]["body"]["text"], text);
    assert_eq!(entries[1]["author"], "editor");
    // Bad requests are one sentence, not a crash.
    for (req, needle) in [
        (
            serde_json::json!({"version": 1, "db": db_s, "op": "put_annotation", "annotation": {"side_id": side, "region": {"box": [1, 2]}, "body": {"kind": "comment", "text": "x"}}}),
            "region",
        ),
        (
            serde_json::json!({"version": 1, "db": db_s, "op": "put_side", "side": {"tablet_id": 999, "side": "reverse"}}),
            "tablet_id",
        ),
        (
            serde_json::json!({"version": 1, "db": db_s, "op": "frobnicate"}),
            "frobnicate",
        ),
        (
            serde_json::json!({"version": 7, "db": db_s, "op": "open"}),
            "version",
        ),
    ] {
        let e = ask(req).expect_err(needle);
        assert!(e.contains(needle), "{needle}: {e}");
    }
    // Concurrent writers lose nothing.
    std::thread::scope(|s| {
        for t in 0..4 {
            let ask = &ask;
            let db_s = db_s.clone();
            s.spawn(move || {
                for i in 0..25 {
                    ask(serde_json::json!({"version": 1, "db": db_s, "op": "put_annotation",
                        "annotation": {"side_id": side, "region": {"box": [i, t, 5, 5]}, "body": {"kind": "reading", "text": format!("w{t}-{i}")}}}))
                        .expect("concurrent put");
                }
            });
        }
    });
    let all = ask(
        serde_json::json!({"version": 1, "db": db_s, "op": "list_annotations", "side_id": side}),
    )
    .expect("list");
    assert_eq!(all["records"].as_array().expect("records").len(), 101);
    let not_db = dir.path().join("not.sqlite");
    std::fs::write(&not_db, b"plain text, not a database").expect("write");
    let e =
        ask(serde_json::json!({"version": 1, "db": not_db.to_str().expect("utf-8"), "op": "open"}))
            .expect_err("not a db");
    assert!(e.contains("not.sqlite"), "{e}");
}

/// A shared library of the system that is no plugin, if this machine has one.
fn system_library() -> Option<PathBuf> {
    [
        "/usr/lib/x86_64-linux-gnu/libz.so.1",
        "/lib/x86_64-linux-gnu/libz.so.1",
        "/usr/lib/aarch64-linux-gnu/libz.so.1",
        "/usr/lib64/libz.so.1",
        "/usr/lib/libz.dylib",
    ]
    .into_iter()
    .map(PathBuf::from)
    .find(|p| p.is_file())
}

#[test]
fn a_plugins_folder_tries_every_library_whatever_its_name_and_reports_each_refusal() {
    let dir = tempfile::tempdir().expect("tmp");
    let library = |stem: &str| {
        dir.path().join(format!(
            "{}{stem}{}",
            std::env::consts::DLL_PREFIX,
            std::env::consts::DLL_SUFFIX
        ))
    };
    // A working plugin under a name without `wedgelight_plugin`.
    let shading = library("shading");
    std::fs::copy(built("wedgelight_plugin_example"), &shading).expect("copy plugin");
    // Libraries that are no plugin: one of ours without the entry, and the system's zlib.
    let no_entry = library("helpers");
    std::fs::copy(built("wedgelight_testplugin_no_entry"), &no_entry).expect("copy");
    let zlib = library("z");
    let system = system_library();
    if let Some(z) = &system {
        std::fs::copy(z, &zlib).expect("copy zlib");
    }
    std::fs::write(dir.path().join("README.txt"), b"not a library\n").expect("write");

    let out = run(&[
        os("plugins"),
        os("--plugins"),
        dir.path().as_os_str(),
        os("--json"),
    ]);
    assert!(out.status.success());
    let doc: serde_json::Value = serde_json::from_slice(&out.stdout).expect("json");
    let shade = doc["plugins"]
        .as_array()
        .expect("plugins")
        .iter()
        .find(|p| p["id"] == "example-shade")
        .unwrap_or_else(|| panic!("example-shade loads: {doc}"));
    assert_eq!(shade["path"], shading.display().to_string(), "{doc}");
    assert_eq!(shade["origin"], "--plugins");
    let reason = |p: &Path| -> String {
        doc["refused"]
            .as_array()
            .expect("refused")
            .iter()
            .find(|r| r["path"] == p.display().to_string())
            .and_then(|r| r["reason"].as_str())
            .unwrap_or_else(|| panic!("{} not refused: {doc}", p.display()))
            .to_owned()
    };
    let mut foreign = vec![no_entry.clone()];
    foreign.extend(system.as_ref().map(|_| zlib.clone()));
    for f in &foreign {
        let r = reason(f);
        assert!(
            r.contains("wedgelight_plugin_entry") && r.contains("not a Wedgelight plugin"),
            "{}: {r}",
            f.display()
        );
    }
    assert!(
        !doc.to_string().contains("README.txt"),
        "only shared libraries are tried: {doc}"
    );

    // The listing a user reads names each refused library and its reason.
    let out = run(&[os("plugins"), os("--plugins"), dir.path().as_os_str()]);
    let text = String::from_utf8_lossy(&out.stdout);
    assert!(out.status.success() && text.contains("Refused:"), "{text}");
    for f in &foreign {
        let line = format!(
            "  {}: it has no `wedgelight_plugin_entry` entry symbol",
            f.display()
        );
        assert!(text.contains(&line), "{line:?} in {text}");
    }

    // The same folder on the default search path keeps the name filter:
    // nothing in it is tried.
    let out = std::process::Command::new(binary())
        .args(["plugins", "--json"])
        .env("WEDGELIGHT_PLUGINS", dir.path())
        .output()
        .expect("run wedgelight");
    assert!(out.status.success());
    let doc: serde_json::Value = serde_json::from_slice(&out.stdout).expect("json");
    let listed = doc["plugins"].to_string() + &doc["refused"].to_string();
    let folder = dir.path().display().to_string();
    assert!(!listed.contains(&folder), "{doc}");
}

/// The variable the count-init test plugin's `init` appends its pid to.
const INIT_LOG: &str = "WEDGELIGHT_TEST_INIT_LOG";

/// The pids the count-init plugin's `init` logged, one a line.
fn init_lines(log: &Path) -> Vec<u32> {
    std::fs::read_to_string(log)
        .unwrap_or_default()
        .lines()
        .map(|l| l.trim().parse().expect("a pid per line"))
        .collect()
}

/// Runs `wedgelight ARGS` with `env`; returns its output and its pid.
fn run_with_env(args: &[&OsStr], env: &[(&str, &OsStr)]) -> (std::process::Output, u32) {
    let child = std::process::Command::new(binary())
        .args(args)
        .envs(env.iter().copied())
        .stdout(std::process::Stdio::piped())
        .stderr(std::process::Stdio::piped())
        .spawn()
        .expect("run wedgelight");
    let pid = child.id();
    let out = child.wait_with_output().expect("wait for wedgelight");
    assert!(
        out.status.success(),
        "{args:?}: {}",
        String::from_utf8_lossy(&out.stderr)
    );
    (out, pid)
}

#[test]
fn each_process_loads_a_plugin_library_and_runs_its_init_once() {
    let dir = tempfile::tempdir().expect("tmp");
    install("wedgelight_testplugin_count_init", dir.path(), "count_init");
    let log = dir.path().join("init.log");
    let env = [(INIT_LOG, log.as_os_str())];
    let fx = Fixture::new(32, 24, 12, SampleDepth::U8);
    let res = fx.path("res");
    let mut pids = Vec::new();

    // It loads and is offered.
    let (out, pid) = run_with_env(
        &[
            os("plugins"),
            os("--plugins"),
            dir.path().as_os_str(),
            os("--json"),
        ],
        &env,
    );
    pids.push(pid);
    assert!(
        String::from_utf8_lossy(&out.stdout).contains("\"test-count-init\""),
        "{}",
        String::from_utf8_lossy(&out.stdout)
    );
    // `process`, through the solver and the PTM fitter plugins.
    let (_, pid) = run_with_env(
        &[
            os("process"),
            fx.capture_lp.as_os_str(),
            os("--out"),
            res.as_os_str(),
            os("--plugins"),
            dir.path().as_os_str(),
            os("--ptm"),
            os("--rti"),
            os("-q"),
        ],
        &env,
    );
    pids.push(pid);
    // `relight` of that result, through the npr filter plugin.
    let view = fx.path("view.png");
    let (_, pid) = run_with_env(
        &[
            os("relight"),
            res.as_os_str(),
            os("--out"),
            view.as_os_str(),
            os("--plugins"),
            dir.path().as_os_str(),
        ],
        &env,
    );
    pids.push(pid);
    assert!(view.is_file());
    // `demo` processes twice in one process (ps-robust, then ps-l2); its
    // plugins come from $WEDGELIGHT_PLUGINS.
    let demo = fx.path("demo");
    let (_, pid) = run_with_env(
        &[
            os("demo"),
            os("--out"),
            demo.as_os_str(),
            os("--size"),
            os("96x72"),
            os("--lights"),
            os("48"),
        ],
        &[
            (INIT_LOG, log.as_os_str()),
            ("WEDGELIGHT_PLUGINS", dir.path().as_os_str()),
        ],
    );
    pids.push(pid);
    assert!(demo.join("results-ps-l2/report.json").is_file());

    assert_eq!(
        init_lines(&log),
        pids,
        "one init per process, in the order the processes ran"
    );
}
