//! `bench --preview --json`: the kiosk's times after the last frame, as one
//! JSON object on stdout (the human text goes to stderr).

use wedgelight_tests::{ok, run_str, s};

#[test]
fn bench_preview_json_prints_one_object_with_the_times_and_the_capture_folder() {
    let dir = tempfile::tempdir().expect("tmp");
    let out = run_str(&[
        "bench",
        "--preview",
        "--json",
        "--dir",
        s(dir.path()),
        "--images",
        "12",
        "--size",
        "120x90",
    ]);
    let stdout = ok(&out);
    // Exactly one JSON value, nothing else.
    let mut values = serde_json::Deserializer::from_str(&stdout).into_iter::<serde_json::Value>();
    let v = values.next().expect("a JSON object").expect("valid JSON");
    assert!(
        values.next().is_none(),
        "more than one value on stdout: {stdout}"
    );
    assert!(v.is_object(), "{v}");
    for key in [
        "quick_preview_s",
        "full_resolution_first_s",
        "full_resolution_final_s",
        "process_s",
    ] {
        let t = v[key]
            .as_f64()
            .unwrap_or_else(|| panic!("{key} is not a number: {v}"));
        assert!(t >= 0.0 && t.is_finite(), "{key} = {t}");
    }
    let capture = std::path::PathBuf::from(v["capture_dir"].as_str().expect("capture_dir"));
    assert!(
        capture.join("manifest.json").is_file(),
        "{}",
        capture.display()
    );
    assert!(capture.starts_with(dir.path()));
    // The final maps skip `process`'s reduced near-light passes (the
    // simulated dome records where its LEDs are): the heights come from the
    // first maps, and leave the normals within a few hundredths of a degree
    // of `process`'s own.
    let results = capture.with_file_name("results-preview-capture");
    let report: serde_json::Value = serde_json::from_str(
        &std::fs::read_to_string(results.join("report.json")).expect("the final maps' report"),
    )
    .expect("report.json is JSON");
    let model = &report["lights_model"];
    assert_eq!(model["model"], "near", "{model}");
    assert_eq!(model["reduced_passes"], 0, "{model}");
    assert!(model["heights_from"].is_string(), "{model}");
    assert_eq!(report["memory"]["frames_preloaded"], true, "{report}");
    let off = v["final_vs_process_deg"]
        .as_f64()
        .expect("final_vs_process_deg");
    assert!(
        (0.0..0.05).contains(&off),
        "final maps {off} degrees from process's"
    );
    // The human summary went to stderr.
    let stderr = String::from_utf8_lossy(&out.stderr);
    assert!(stderr.contains("first full-resolution maps"), "{stderr}");
}
