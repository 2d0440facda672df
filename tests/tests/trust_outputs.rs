//! Nothing the user owns is lost: `process` and `batch` replace or remove
//! only files Wedgelight wrote itself. Foreign and hand-made reports,
//! inputs inside `--out`, the user's files named like outputs, links, a
//! kill part-way, tampered batch plans and capture manifests.

#![allow(clippy::unwrap_used)] // test helpers: failing loudly is the point

use std::ffi::OsStr;
use std::path::{Path, PathBuf};
use std::process::Output;

use wedgelight_processing::stack::SampleDepth;
use wedgelight_tests::{assert_one_sentence_error, ok, run_str, s, wedgelight, Fixture};

fn fixture() -> Fixture {
    Fixture::new(48, 36, 12, SampleDepth::U8)
}

/// `process INPUT --out OUT extra...`.
fn process(input: &Path, out: &Path, extra: &[&str]) -> Output {
    let mut args: Vec<&OsStr> = vec![
        OsStr::new("process"),
        input.as_os_str(),
        OsStr::new("--out"),
        out.as_os_str(),
        OsStr::new("--quiet"),
    ];
    args.extend(extra.iter().map(OsStr::new));
    wedgelight(&args)
}

fn read(p: &Path) -> Vec<u8> {
    std::fs::read(p).unwrap_or_else(|e| panic!("{}: {e}", p.display()))
}

fn json(p: &Path) -> serde_json::Value {
    serde_json::from_slice(&read(p)).unwrap()
}

/// A file of the user's, and a check that it is still all there.
struct Precious(PathBuf, Vec<u8>);

impl Precious {
    fn new(path: PathBuf, text: &str) -> Self {
        std::fs::write(&path, text).unwrap();
        Self(path, text.as_bytes().to_vec())
    }

    fn intact(&self) {
        assert_eq!(
            std::fs::read(&self.0).ok().as_deref(),
            Some(self.1.as_slice()),
            "{} was lost or changed",
            self.0.display()
        );
    }
}

#[test]
fn a_foreign_report_deletes_nothing() {
    let fx = fixture();
    let out = fx.path("out");
    std::fs::create_dir(&out).unwrap();
    let thesis = Precious::new(out.join("thesis.docx"), "four years of work");
    let ptm = Precious::new(out.join("tablet.ptm"), "the user's own PTM");
    // A report Wedgelight never wrote, listing the user's files; one
    // with a made-up provenance; and one of an earlier version.
    let reports = [
        serde_json::json!({ "outputs": ["thesis.docx", "tablet.ptm", "report.json"] }),
        serde_json::json!({
            "wedgelight_version": "0.1.0",
            "outputs": ["thesis.docx", "tablet.ptm"],
            "provenance": { "writer": "wedgelight", "run_id": "1", "files": [
                { "name": "thesis.docx", "bytes": 18, "modified_unix_ns": 0, "sha256": "0".repeat(64) },
                { "name": "tablet.ptm", "bytes": 18, "modified_unix_ns": 0, "sha256": "0".repeat(64) }
            ]}
        }),
    ];
    for report in &reports {
        std::fs::write(out.join("report.json"), report.to_string()).unwrap();
        let first = process(&fx.capture_lp, &out, &[]);
        if report.get("provenance").is_none() {
            // Not ours: the report itself is the user's.
            assert_one_sentence_error(&first, "report.json");
            assert!(String::from_utf8_lossy(&first.stderr).contains("--force"));
            ok(&process(&fx.capture_lp, &out, &["--force"]));
        } else {
            ok(&first);
        }
        thesis.intact();
        ptm.intact();
        // Now ours: a rerun with fewer outputs still leaves them.
        ok(&process(&fx.capture_lp, &out, &[]));
        thesis.intact();
        ptm.intact();
        for f in [
            "albedo.png",
            "albedo.exr",
            "normals.png",
            "normals.exr",
            "mask.png",
        ] {
            std::fs::remove_file(out.join(f)).unwrap();
        }
    }
}

#[test]
fn an_input_inside_out_is_never_overwritten_even_with_force() {
    let fx = fixture();
    let dir = fx.path("capture");
    // process D --out D --mask D/mask.png
    image::GrayImage::from_pixel(48, 36, image::Luma([255]))
        .save(dir.join("mask.png"))
        .unwrap();
    let mask = Precious(dir.join("mask.png"), read(&dir.join("mask.png")));
    for extra in [&[][..], &["--force"][..]] {
        let mut args = vec!["--mask", s(&mask.0)];
        args.extend_from_slice(extra);
        let r = process(&fx.capture_lp, &dir, &args);
        assert_one_sentence_error(&r, "mask.png is read by this run (--mask)");
        mask.intact();
        assert!(!dir.join("normals.exr").exists());
    }
    // A frame named albedo.png, the .lp naming it.
    let lp = std::fs::read_to_string(&fx.capture_lp).unwrap();
    let first = lp
        .lines()
        .nth(1)
        .and_then(|l| l.split_whitespace().next())
        .unwrap()
        .to_owned();
    std::fs::rename(dir.join(&first), dir.join("albedo.png")).unwrap();
    std::fs::write(&fx.capture_lp, lp.replacen(&first, "albedo.png", 1)).unwrap();
    let frame = Precious(dir.join("albedo.png"), read(&dir.join("albedo.png")));
    let r = process(&fx.capture_lp, &dir, &["--force"]);
    assert_one_sentence_error(&r, "albedo.png is read by this run (a frame");
    frame.intact();
    // The same folder spelt another way, and a hard link to an input.
    let other = dir.join("..").join("capture").join(".");
    let r = process(&fx.capture_lp, &other, &["--force"]);
    assert_one_sentence_error(&r, "albedo.png is read by this run");
    frame.intact();
    let out = fx.path("out");
    std::fs::create_dir(&out).unwrap();
    std::fs::hard_link(&mask.0, out.join("mask.png")).unwrap();
    let r = process(&fx.capture_lp, &out, &["--force", "--mask", s(&mask.0)]);
    assert_one_sentence_error(&r, "is read by this run (--mask)");
    mask.intact();
}

#[test]
fn an_earlier_output_used_as_an_input_is_kept() {
    let fx = fixture();
    let out = fx.path("out");
    let white = fx.white_lp.parent().unwrap();
    ok(&process(&fx.capture_lp, &out, &["--white", s(white)]));
    let cal = Precious(
        out.join("calibration.json"),
        read(&out.join("calibration.json")),
    );
    // The calibration this run reads is stale to it (no --white): kept.
    ok(&process(
        &fx.capture_lp,
        &out,
        &["--calibration", s(&cal.0)],
    ));
    cal.intact();
    // The earlier mask.png as this run's --mask: the output mask.png would replace it.
    let r = process(
        &fx.capture_lp,
        &out,
        &["--white", s(white), "--mask", s(&out.join("mask.png"))],
    );
    assert_one_sentence_error(&r, "is read by this run (--mask)");
}

#[test]
fn the_users_files_named_like_outputs_need_force() {
    let fx = fixture();
    let out = fx.path("out");
    std::fs::create_dir(&out).unwrap();
    let albedo = Precious::new(out.join("albedo.png"), "my retouched albedo");
    let notes = Precious::new(out.join("notes.txt"), "notes");
    let r = process(&fx.capture_lp, &out, &[]);
    assert_one_sentence_error(
        &r,
        "already holds albedo.png, which Wedgelight did not write",
    );
    albedo.intact();
    assert!(!out.join("normals.exr").exists(), "written before refusing");
    ok(&process(&fx.capture_lp, &out, &["--force"]));
    assert_ne!(read(&albedo.0), albedo.1, "--force replaces it");
    notes.intact();
    // Our own result, then edited by the user: the user's again.
    let edited = Precious::new(out.join("normals.png"), "edited in an image editor");
    let r = process(&fx.capture_lp, &out, &[]);
    assert_one_sentence_error(&r, "normals.png");
    edited.intact();
    // And a result of ours needs no --force.
    ok(&process(&fx.capture_lp, &out, &["--force"]));
    ok(&process(&fx.capture_lp, &out, &[]));
    let report = json(&out.join("report.json"));
    assert_eq!(report["provenance"]["writer"], "wedgelight");
    let files = report["provenance"]["files"].as_array().unwrap();
    assert_eq!(files.len(), 5, "{report}");
    for f in files {
        let name = f["name"].as_str().unwrap();
        assert_eq!(
            f["bytes"].as_u64(),
            Some(read(&out.join(name)).len() as u64),
            "{name}"
        );
        assert_eq!(
            f["sha256"].as_str().unwrap(),
            wedgelight_processing::capture::sha256_hex(&read(&out.join(name)))
        );
    }
}

#[test]
fn links_in_out_are_replaced_never_written_through() {
    let fx = fixture();
    let out = fx.path("out");
    std::fs::create_dir(&out).unwrap();
    let precious = Precious::new(fx.path("precious.txt"), "the only copy");
    let link = |name: &str| std::os::unix::fs::symlink(&precious.0, out.join(name)).unwrap();
    link("albedo.png");
    // Where earlier builds put their temporaries and write probe.
    link("normals.exr.tmp");
    link(".wedgelight-write-test.tmp");
    let r = process(&fx.capture_lp, &out, &[]);
    assert_one_sentence_error(&r, "albedo.png (a link)");
    precious.intact();
    ok(&process(&fx.capture_lp, &out, &["--force"]));
    precious.intact();
    assert!(!out.join("albedo.png").is_symlink());
    // One of our outputs turned into a link to the user's file: a rerun
    // without it (no --ptm now) neither follows it nor removes it.
    ok(&process(&fx.capture_lp, &out, &["--ptm"]));
    std::fs::remove_file(out.join("tablet.ptm")).unwrap();
    link("tablet.ptm");
    ok(&process(&fx.capture_lp, &out, &[]));
    assert!(out.join("tablet.ptm").is_symlink());
    precious.intact();
}

/// Whether `out` looks complete: a report.json whose every output is
/// there as recorded. A folder without one does not look complete.
fn complete_or_no_report(out: &Path) -> bool {
    let Ok(bytes) = std::fs::read(out.join("report.json")) else {
        return false;
    };
    let report: serde_json::Value = serde_json::from_slice(&bytes).expect("a whole report");
    for f in report["provenance"]["files"]
        .as_array()
        .expect("provenance")
    {
        let data = read(&out.join(f["name"].as_str().unwrap()));
        assert_eq!(
            f["sha256"].as_str().unwrap(),
            wedgelight_processing::capture::sha256_hex(&data),
            "a report.json that looks complete with a file not as it records"
        );
    }
    true
}

#[test]
fn a_kill_part_way_loses_nothing_and_leaves_no_report_that_looks_complete() {
    let fx = Fixture::new(400, 300, 16, SampleDepth::U16);
    let out = fx.path("out");
    let flags = ["--ptm", "--rti", "--depth", "--mesh", "--obj"];
    // The shorter of two runs (the first also fills the caches).
    let mut whole = (0..2)
        .map(|_| {
            let started = std::time::Instant::now();
            ok(&process(&fx.capture_lp, &out, &flags));
            started.elapsed()
        })
        .min()
        .unwrap();
    let notes = Precious::new(out.join("notes.txt"), "notes");
    let thesis = Precious::new(out.join("thesis.docx"), "thesis");
    let (mut killed, mut cut_in_commit) = (0, 0);
    for k in 1..=16u32 {
        let mut child = std::process::Command::new(wedgelight_tests::binary())
            .args(["process", s(&fx.capture_lp), "--out", s(&out), "--quiet"])
            .args(flags)
            .stderr(std::process::Stdio::null())
            .spawn()
            .unwrap();
        // Spread over the run, most of them late (the write and commit).
        std::thread::sleep(whole.mul_f64(0.15 + 0.05 * f64::from(k)));
        if child.try_wait().unwrap().is_none() {
            killed += 1;
        } else {
            // It ran faster than when it was timed (the machine's load
            // changes): aim the later kills earlier.
            whole = whole.mul_f64(0.8);
        }
        let _ = child.kill(); // SIGKILL
        let _ = child.wait();
        notes.intact();
        thesis.intact();
        if !complete_or_no_report(&out) {
            cut_in_commit += 1;
        }
        let listed: Vec<String> = std::fs::read_dir(&out)
            .unwrap()
            .map(|e| e.unwrap().file_name().to_string_lossy().into_owned())
            .collect();
        assert!(!listed.iter().any(|n| n == "report.json.tmp"), "{listed:?}");
    }
    assert!(
        killed >= 6,
        "only {killed} runs were still going when killed"
    );
    eprintln!("{killed} runs killed, {cut_in_commit} of them while renaming (no report.json left)");
    // What the killed runs left is known as ours: no --force needed, and
    // nothing of theirs is left behind.
    ok(&process(&fx.capture_lp, &out, &flags));
    assert!(complete_or_no_report(&out));
    notes.intact();
    thesis.intact();
    let left: Vec<String> = std::fs::read_dir(&out)
        .unwrap()
        .map(|e| e.unwrap().file_name().to_string_lossy().into_owned())
        .filter(|n| n.starts_with('.'))
        .collect();
    assert!(left.is_empty(), "left behind: {left:?}");
}

/// A results folder of one batch unit (`t1`, an `.lp` folder).
fn batch_archive(fx: &Fixture) -> (PathBuf, PathBuf) {
    let root = fx.path("archive");
    std::fs::create_dir_all(&root).unwrap();
    let unit = root.join("t1");
    std::fs::create_dir(&unit).unwrap();
    for e in std::fs::read_dir(fx.capture_lp.parent().unwrap()).unwrap() {
        let e = e.unwrap();
        std::fs::copy(e.path(), unit.join(e.file_name())).unwrap();
    }
    (root, fx.path("results"))
}

#[test]
fn batch_never_deletes_a_users_file_in_results() {
    let fx = fixture();
    let (root, results) = batch_archive(&fx);
    let unit_out = results.join("t1");
    std::fs::create_dir_all(&unit_out).unwrap();
    let thesis = Precious::new(unit_out.join("thesis.docx"), "four years of work");
    let report = Precious::new(
        unit_out.join("report.json"),
        &serde_json::json!({ "outputs": ["thesis.docx"] }).to_string(),
    );
    let r = run_str(&["batch", s(&root), "--out", s(&results)]);
    assert!(!r.status.success());
    let said =
        String::from_utf8_lossy(&r.stdout).into_owned() + &String::from_utf8_lossy(&r.stderr);
    assert!(
        said.contains("report.json, which Wedgelight did not write"),
        "{said}"
    );
    thesis.intact();
    report.intact();
    ok(&run_str(&[
        "batch",
        s(&root),
        "--out",
        s(&results),
        "--force",
    ]));
    thesis.intact();
    assert_eq!(
        json(&unit_out.join("report.json"))["provenance"]["writer"],
        "wedgelight"
    );
    // Redone: ours, so no --force needed, and the user's file stays.
    ok(&run_str(&[
        "batch",
        s(&root),
        "--out",
        s(&results),
        "--redo",
    ]));
    thesis.intact();
}

#[test]
fn a_tampered_plan_cannot_write_outside_results() {
    let fx = fixture();
    let (root, results) = batch_archive(&fx);
    ok(&run_str(&["batch", s(&root), "--out", s(&results)]));
    let plan_path = results.join("batch.json");
    let plan = json(&plan_path);
    let outside = fx.path("outside");
    for (result, results_field) in [
        (s(&outside).to_owned(), s(&results).to_owned()),
        ("../outside".to_owned(), s(&results).to_owned()),
        ("outside".to_owned(), s(&fx.path("")).to_owned()),
    ] {
        let mut tampered = plan.clone();
        tampered["units"][0]["result"] = result.clone().into();
        tampered["units"][0]["todo"] = true.into();
        tampered["results"] = results_field.into();
        std::fs::write(&plan_path, tampered.to_string()).unwrap();
        let r = run_str(&["batch", "--plan", s(&plan_path), "--task", "0"]);
        assert_one_sentence_error(&r, "batch.json");
        assert!(
            !outside.exists(),
            "{result}: written outside the results folder"
        );
    }
    // A link inside RESULTS leading out is not followed.
    let mut tampered = plan.clone();
    tampered["units"][0]["result"] = "via/outside".into();
    tampered["units"][0]["todo"] = true.into();
    std::fs::write(&plan_path, tampered.to_string()).unwrap();
    std::os::unix::fs::symlink(fx.path(""), results.join("via")).unwrap();
    let r = run_str(&["batch", "--plan", s(&plan_path), "--task", "0"]);
    assert!(!r.status.success());
    assert!(String::from_utf8_lossy(&r.stdout).contains("is a link"));
    assert!(!outside.exists(), "written through a link");
}

/// A capture folder of the simulated bench.
fn capture_folder(dir: &Path) -> PathBuf {
    let out = dir.join("capture");
    ok(&run_str(&[
        "capture",
        "--dome",
        "mock,leds=16",
        "--camera",
        "mock:48x36",
        "--exposure-ms",
        "0",
        "--out",
        s(&out),
        "-q",
    ]));
    out
}

/// The frame's PNG with one pixel changed, padded to its old length (a
/// tEXt chunk) so that only its checksum tells.
fn same_size_other_png(path: &Path) {
    use image::ImageEncoder as _;
    let old = read(path);
    let img = image::open(path).unwrap();
    let mut samples = img.as_bytes().to_vec();
    samples[100] ^= 0x40;
    let mut new = Vec::new();
    image::codecs::png::PngEncoder::new_with_quality(
        &mut new,
        image::codecs::png::CompressionType::Best,
        image::codecs::png::FilterType::Adaptive,
    )
    .write_image(&samples, img.width(), img.height(), img.color().into())
    .unwrap();
    let room = old.len() - new.len() - 12;
    assert!(room > 2, "re-encoded larger than the original");
    let mut chunk = b"tEXtc\0".to_vec();
    chunk.resize(4 + room, b'x');
    let iend = new.len() - 12;
    let mut padded = new[..iend].to_vec();
    padded.extend_from_slice(&(room as u32).to_be_bytes());
    padded.extend_from_slice(&chunk);
    padded.extend_from_slice(&crc32(&chunk).to_be_bytes());
    padded.extend_from_slice(&new[iend..]);
    assert_eq!(padded.len(), old.len());
    std::fs::write(path, padded).unwrap();
    image::open(path).expect("still a good PNG");
}

fn crc32(bytes: &[u8]) -> u32 {
    let mut crc = 0xffff_ffffu32;
    for &b in bytes {
        crc ^= u32::from(b);
        for _ in 0..8 {
            crc = if crc & 1 == 1 {
                (crc >> 1) ^ 0xedb8_8320
            } else {
                crc >> 1
            };
        }
    }
    !crc
}

#[test]
fn a_frame_changed_since_the_capture_is_named() {
    let dir = tempfile::tempdir().unwrap();
    let capture = capture_folder(dir.path());
    ok(&process(&capture, &dir.path().join("before"), &[]));
    same_size_other_png(&capture.join("led_007.png"));
    let r = process(&capture, &dir.path().join("out"), &[]);
    assert_one_sentence_error(&r, "led_007.png does not match the SHA-256");
    assert!(!dir.path().join("out").exists());
}

#[test]
fn a_manifest_calibration_outside_the_folder_is_refused() {
    let dir = tempfile::tempdir().unwrap();
    let capture = capture_folder(dir.path());
    let manifest_path = capture.join("manifest.json");
    let manifest = json(&manifest_path);
    // A calibration of the user's elsewhere, named by a path and by a link.
    let elsewhere = dir.path().join("elsewhere.json");
    std::fs::write(&elsewhere, "{}").unwrap();
    std::os::unix::fs::symlink(&elsewhere, capture.join("cal.json")).unwrap();
    for (file, needle) in [
        ("../elsewhere.json", "not a plain file name"),
        ("/etc/hostname", "not a plain file name"),
        ("cal.json", "leads outside the folder"),
    ] {
        let mut m = manifest.clone();
        m["calibration"] =
            serde_json::json!({ "source": "x", "file": file, "sha256": "0".repeat(64) });
        std::fs::write(&manifest_path, m.to_string()).unwrap();
        let r = process(&capture, &dir.path().join("out"), &[]);
        assert_one_sentence_error(&r, needle);
    }
}

/// A link at `at` to the user's file `target`.
fn link(target: &Path, at: &Path) {
    std::os::unix::fs::symlink(target, at).unwrap();
}

#[test]
fn single_file_outputs_never_replace_an_input_nor_write_through_a_link() {
    let fx = fixture();
    let res = fx.path("res");
    ok(&process(&fx.capture_lp, &res, &["--ptm"]));
    let albedo = Precious(res.join("albedo.png"), read(&res.join("albedo.png")));
    let ptm = Precious(res.join("tablet.ptm"), read(&res.join("tablet.ptm")));
    let precious = Precious::new(fx.path("precious.png"), "the user's own picture");
    let relight = |out: &Path| run_str(&["relight", s(&res), "--out", s(out)]);
    // A result of the folder read: refused, even spelt in another case
    // where the disk folds it (here it is another file, so written).
    assert_one_sentence_error(&relight(&res.join("albedo.png")), "albedo.png");
    albedo.intact();
    // A link to the user's file: the link is replaced, its target kept.
    let at = fx.path("view.png");
    link(&precious.0, &at);
    ok(&relight(&at));
    precious.intact();
    assert!(!at.is_symlink());
    // A file of the user's where the sidecar goes: refused before writing.
    let mine = Precious::new(fx.path("mine.png.json"), "{\"my\": \"notes\"}");
    let r = relight(&fx.path("mine.png"));
    assert_one_sentence_error(&r, "mine.png.json");
    mine.intact();
    assert!(!fx.path("mine.png").exists());
    // `--save-preset` over the `--preset` file read.
    let preset = fx.path("mine.json");
    let save = |extra: &[&str]| {
        let mut args = vec!["relight", s(&res), "--out", s(&at)];
        args.extend(extra);
        run_str(&args)
    };
    ok(&save(&["--save-preset", s(&preset)]));
    let kept = Precious(preset.clone(), read(&preset));
    let r = save(&[
        "--preset",
        s(&preset),
        "--save-preset",
        s(&preset),
        "--light",
        "0,0,1",
    ]);
    assert_one_sentence_error(&r, "--preset");
    kept.intact();
    // `ptm render` into a hard link of the PTM it reads, and into a result.
    let hard = fx.path("hard.png");
    std::fs::hard_link(&ptm.0, &hard).unwrap();
    let render = |out: &Path| {
        run_str(&[
            "ptm",
            "render",
            s(&ptm.0),
            "--light",
            "0,0",
            "--out",
            s(out),
        ])
    };
    assert_one_sentence_error(&render(&hard), "read by this run");
    ptm.intact();
    assert_one_sentence_error(&render(&res.join("albedo.png")), "albedo.png");
    albedo.intact();
    let at = fx.path("render.png");
    link(&precious.0, &at);
    ok(&render(&at));
    precious.intact();
    // `fatcross`: a link at the picture, and one where its temporary went.
    let fat = fx.path("fat.png");
    link(&precious.0, &fat);
    let tmp = fx.path("fat.png.tmp");
    let other = Precious::new(fx.path("other.png"), "another of the user's");
    link(&other.0, &tmp);
    let sides = ["--obverse", s(&res), "--reverse", s(&res)];
    let fatcross = |out: &Path| {
        let mut args = vec!["fatcross", "--out", s(out)];
        args.extend(sides);
        run_str(&args)
    };
    ok(&fatcross(&fat));
    precious.intact();
    other.intact();
    assert!(image::open(&fat).is_ok());
    assert_one_sentence_error(&fatcross(&res.join("albedo.png")), "albedo.png");
    albedo.intact();
}

#[test]
fn db_export_never_replaces_the_database_it_reads() {
    let dir = tempfile::tempdir().unwrap();
    let db = dir.path().join("notes.db");
    ok(&run_str(&["db", "--db", s(&db), "list"]));
    let before = read(&db);
    for cmd in [&["export"][..], &["tablets", "export"][..]] {
        let mut args = vec!["db", "--db", s(&db)];
        args.extend(cmd);
        args.extend(["--out", s(&db)]);
        assert_one_sentence_error(&run_str(&args), "annotation database");
        assert_eq!(read(&db), before, "{cmd:?} replaced the database");
    }
    ok(&run_str(&["db", "--db", s(&db), "list"]));
}

#[test]
fn calibrate_never_writes_over_its_own_white_sheet_frames() {
    let dir = tempfile::tempdir().unwrap();
    let white = dir.path().join("white");
    let devices = [
        "--dome",
        "mock,leds=16",
        "--camera",
        "mock:48x36",
        "--exposure-ms",
        "0",
        "-q",
    ];
    let mut first = vec!["calibrate", "--frames", s(&white)];
    let cal = dir.path().join("cal.json");
    first.extend(["--out", s(&cal)]);
    first.extend(devices);
    ok(&run_str(&first));
    let manifest = white.join("manifest.json");
    let kept = Precious(manifest.clone(), read(&manifest));
    let r = run_str(&[
        "calibrate",
        "--resume",
        "--frames",
        s(&white),
        "--out",
        s(&manifest),
        "-q",
    ]);
    assert_one_sentence_error(&r, "white-sheet capture");
    kept.intact();
}

#[test]
fn publish_never_deletes_what_it_did_not_write_in_or_beside_a_site() {
    let fx = fixture();
    let res = fx.path("res");
    ok(&process(&fx.capture_lp, &res, &[]));
    let site = fx.path("site");
    let side = format!("obverse={}", s(&res));
    let publish = || {
        run_str(&[
            "publish",
            &side,
            "--out",
            s(&site),
            "--force",
            "--no-relight-web",
        ])
    };
    ok(&publish());
    // A note put in the site since: replacing the site would take it.
    let note = Precious::new(site.join("notes.txt"), "what I saw on the reverse");
    assert_one_sentence_error(&publish(), "notes.txt");
    note.intact();
    // A tile changed by hand is no longer ours either.
    std::fs::remove_file(&note.0).unwrap();
    let dzi = site.join("obverse/albedo.dzi");
    std::fs::write(&dzi, "my own").unwrap();
    assert_one_sentence_error(&publish(), "albedo.dzi");
    assert_eq!(read(&dzi), b"my own");
    std::fs::remove_file(&dzi).unwrap();
    // Beside the site, folders whose names the swap once used.
    let beside = fx.path(".site.old");
    std::fs::create_dir(&beside).unwrap();
    let kept = Precious::new(beside.join("keep.txt"), "not the site's");
    // Removed a file of the site: still ours as far as it goes.
    ok(&publish());
    kept.intact();
    assert!(site.join("obverse/albedo.dzi").is_file());
    ok(&publish());
    kept.intact();
}

#[test]
fn a_resumed_capture_removes_only_its_own_temporaries() {
    let dir = tempfile::tempdir().unwrap();
    let capture = capture_folder(dir.path());
    let theirs = Precious::new(capture.join(".draft.tmp"), "the user's");
    let process_tmp = Precious::new(capture.join(".wedgelight-1.albedo.png.tmp"), "a run's");
    std::fs::write(capture.join(".manifest.json.tmp"), "torn").unwrap();
    ok(&run_str(&[
        "capture",
        "--resume",
        "--out",
        s(&capture),
        "-q",
    ]));
    theirs.intact();
    process_tmp.intact();
    assert!(!capture.join(".manifest.json.tmp").exists());
}

#[test]
fn demo_never_replaces_a_users_file_in_its_folder() {
    let dir = tempfile::tempdir().unwrap();
    let out = dir.path().join("docs");
    std::fs::create_dir_all(out.join("relit")).unwrap();
    let demo = || {
        run_str(&[
            "demo",
            "--out",
            s(&out),
            "--size",
            "32x24",
            "--lights",
            "12",
        ])
    };
    let cal = Precious::new(out.join("calibration.json"), "{\"mine\": 1}");
    let view = Precious::new(out.join("relit/upper-left-dry.png"), "my picture");
    let r = demo();
    assert_one_sentence_error(&r, "calibration.json");
    cal.intact();
    view.intact();
    std::fs::remove_file(&cal.0).unwrap();
    std::fs::remove_file(&view.0).unwrap();
    // Its own files, from a run before, it replaces.
    let notes = Precious::new(out.join("notes.txt"), "kept");
    ok(&demo());
    ok(&demo());
    notes.intact();
}

#[test]
fn batch_keeps_the_users_files_beside_its_own_in_results() {
    let fx = fixture();
    let (root, results) = batch_archive(&fx);
    std::fs::create_dir_all(results.join("batch-state/drafts")).unwrap();
    let plan = Precious::new(results.join("batch.json"), "{\"my\": \"plan\"}");
    let draft = Precious::new(results.join("batch-state/drafts/a.txt"), "mine");
    let batch = || run_str(&["batch", s(&root), "--out", s(&results), "--publish"]);
    assert_one_sentence_error(&batch(), "batch.json");
    plan.intact();
    std::fs::remove_file(&plan.0).unwrap();
    ok(&batch());
    draft.intact();
    // A note put in the tablet's web edition since it was published.
    let site = std::fs::read_dir(results.join("web-editions"))
        .unwrap()
        .flatten()
        .find(|e| e.path().is_dir())
        .unwrap()
        .path();
    let note = Precious::new(site.join("notes.txt"), "for the catalogue");
    let r = run_str(&[
        "batch",
        s(&root),
        "--out",
        s(&results),
        "--publish",
        "--redo",
    ]);
    assert!(!r.status.success());
    note.intact();
    draft.intact();
}

/// The frames of a capture folder decoded into a band store, as the kiosk
/// fills one during the capture.
fn band_store_of(paths: &[PathBuf], scratch: &Path) -> wedgelight_processing::bands::BandStore {
    use wedgelight_processing::bands::{self, BandPlan, Layout, Source};
    let info = wedgelight_processing::stack::probe(&paths[0]).unwrap();
    let source = bands::load(
        paths,
        Layout::Banded(BandPlan::new(info, paths.len(), 8)),
        scratch,
        &wedgelight_processing::transfer::Decoding::as_stored(),
        &wedgelight_processing::Progress::none(),
    )
    .unwrap();
    match source {
        Source::Banded(store) => store,
        _ => panic!("not a band store"),
    }
}

#[test]
fn a_head_start_skips_the_hash_only_when_its_store_is_used() {
    use wedgelight_core::pipeline::{run_with_head_start, HeadStart, Options};
    let dir = tempfile::tempdir().unwrap();
    let capture = capture_folder(dir.path());
    let frames = wedgelight_processing::lp::LightFile::read(&capture.join("capture.lp"))
        .unwrap()
        .images();
    let scratch = dir.path().join("scratch");
    std::fs::create_dir_all(&scratch).unwrap();
    // The kiosk's store, filled as the frames were saved; then a frame changes.
    let own = band_store_of(&frames, &scratch);
    same_size_other_png(&capture.join("led_007.png"));
    let options = |out: &str| Options {
        input: capture.clone(),
        out: dir.path().join(out),
        ..Default::default()
    };
    // Its own store: the files are not read, so not hashed either.
    let outcome = run_with_head_start(
        &options("preloaded"),
        HeadStart {
            stack: Some(own),
            heights_mm: None,
        },
    )
    .expect("processed from the store");
    assert!(outcome.report.memory.frames_preloaded);
    // A store of other frames is dropped and the files decoded: hashed first.
    let others = dir.path().join("others");
    std::fs::create_dir_all(&others).unwrap();
    let other_frames: Vec<PathBuf> = (0..3)
        .map(|j| {
            let p = others.join(format!("o{j}.png"));
            image::RgbImage::from_pixel(20, 10, image::Rgb([j as u8 * 40, 9, 9]))
                .save(&p)
                .unwrap();
            p
        })
        .collect();
    let foreign = band_store_of(&other_frames, &scratch);
    let e = run_with_head_start(
        &options("fallback"),
        HeadStart {
            stack: Some(foreign),
            heights_mm: None,
        },
    )
    .expect_err("a changed frame is refused");
    assert!(
        e.to_string()
            .contains("led_007.png does not match the SHA-256"),
        "{e}"
    );
    assert!(!dir.path().join("fallback").join("report.json").exists());
}

/// The pipeline draws nothing itself: its progress goes to the caller's
/// sink, stage by stage, and `solved` comes once, before the writes.
#[test]
fn a_run_reports_its_stages_to_the_callers_progress_sink_and_draws_nothing() {
    use std::sync::{Arc, Mutex};
    use wedgelight_core::pipeline::{run, Options, ProgressSink};

    #[derive(Default)]
    struct Recorder {
        updates: Mutex<Vec<(String, usize, usize)>>,
        solved: Mutex<usize>,
    }
    impl ProgressSink for Recorder {
        fn update(&self, stage: &str, done: usize, total: usize) {
            self.updates
                .lock()
                .unwrap()
                .push((stage.to_owned(), done, total));
        }
        fn solved(&self) {
            *self.solved.lock().unwrap() += 1;
        }
    }

    let dir = tempfile::tempdir().unwrap();
    let capture = capture_folder(dir.path());
    let recorder = Arc::new(Recorder::default());
    let outcome = run(&Options {
        input: capture,
        out: dir.path().join("results"),
        progress: Some(recorder.clone()),
        ..Default::default()
    })
    .expect("processed");
    assert!(outcome.result.stats.solved > 0);
    let updates = recorder.updates.lock().unwrap().clone();
    let stages: std::collections::BTreeSet<&str> =
        updates.iter().map(|(s, _, _)| s.as_str()).collect();
    assert!(stages.contains("solve"), "{stages:?}");
    assert!(
        updates.iter().all(|(_, done, total)| done <= total),
        "{updates:?}"
    );
    assert_eq!(*recorder.solved.lock().unwrap(), 1);
    // A run without a sink reports to no one, and gives the same result.
    let quiet = run(&Options {
        input: dir.path().join("capture"),
        out: dir.path().join("results-quiet"),
        ..Default::default()
    })
    .expect("processed");
    assert_eq!(quiet.result.normals, outcome.result.normals);
}
