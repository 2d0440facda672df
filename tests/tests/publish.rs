//! `wedgelight publish` and `serve`: the web edition, checked in a real
//! browser (Debian's headless Chromium, WebGL2 through SwiftShader) against
//! `wedgelight relight`, and its pyramids against the result's own maps.

use std::path::{Path, PathBuf};
use std::sync::OnceLock;

use wedgelight_processing::stack::SampleDepth;
use wedgelight_tests::web::{chromium, headless_chromium, Server};
use wedgelight_tests::{assert_one_sentence_error, binary, ok, run_str, s, Fixture};

/// The capture's size: two tiles of 256 across and down, so that tile
/// edges and overlaps are crossed.
const W: u32 = 320;
const H: u32 = 272;

/// One processed capture (with its PTM and HSH fits), shared by the tests.
fn results() -> &'static (Fixture, PathBuf) {
    static R: OnceLock<(Fixture, PathBuf)> = OnceLock::new();
    R.get_or_init(|| {
        let f = Fixture::new(W as usize, H as usize, 16, SampleDepth::U16);
        let out = f.process_white_ok("results", &["--ptm", "--rti"]);
        (f, out)
    })
}

fn publish(out: &Path, extra: &[&str]) -> String {
    let (_, res) = results();
    let side = format!("obverse={}", s(res));
    let mut args = vec!["publish", side.as_str(), "--out", s(out)];
    args.extend(extra);
    ok(&run_str(&args))
}

/// What a headless Chromium run left: the console's lines, and the DOM or
/// the screenshot.
struct Page {
    console: Vec<String>,
    dom: String,
    stderr: String,
}

fn browse(chromium: &Path, url: &str, size: (u32, u32), screenshot: Option<&Path>) -> Page {
    // One browser at a time: SwiftShader renders on the CPU, and CI has two cores.
    static ONE: std::sync::Mutex<()> = std::sync::Mutex::new(());
    let _turn = ONE
        .lock()
        .unwrap_or_else(std::sync::PoisonError::into_inner);
    let profile = tempfile::tempdir().expect("profile");
    let mut cmd = headless_chromium(chromium, profile.path(), size, 15_000);
    match screenshot {
        Some(p) => cmd.arg(format!("--screenshot={}", p.display())),
        None => cmd.arg("--dump-dom"),
    };
    if let Some(p) = screenshot {
        let _ = std::fs::remove_file(p);
    }
    let out = cmd.arg(url).output().expect("chromium runs");
    let stderr = String::from_utf8_lossy(&out.stderr);
    assert!(out.status.success(), "chromium failed on {url}: {stderr}");
    if let Some(p) = screenshot {
        assert!(
            p.is_file(),
            "chromium wrote no screenshot of {url}: {stderr}"
        );
    }
    let console = stderr
        .lines()
        .filter(|l| l.contains(":CONSOLE"))
        .map(str::to_owned)
        .collect();
    Page {
        console,
        dom: String::from_utf8_lossy(&out.stdout).into_owned(),
        stderr: stderr.into_owned(),
    }
}

/// The PNG the page put in `<pre id="snapshot">` as a data URL.
fn snapshot_png(dom: &str) -> Vec<u8> {
    let start = dom
        .find("data:image/png;base64,")
        .unwrap_or_else(|| panic!("the page has no snapshot: {dom}"))
        + "data:image/png;base64,".len();
    let text = &dom[start..];
    let end = text.find('<').unwrap_or(text.len());
    let value = |c: u8| -> Option<u32> {
        Some(match c {
            b'A'..=b'Z' => c - b'A',
            b'a'..=b'z' => c - b'a' + 26,
            b'0'..=b'9' => c - b'0' + 52,
            b'+' => 62,
            b'/' => 63,
            _ => return None,
        } as u32)
    };
    let digits: Vec<u32> = text[..end].bytes().filter_map(value).collect();
    let mut out = Vec::with_capacity(digits.len() * 3 / 4);
    for chunk in digits.chunks(4) {
        let n = chunk.iter().fold(0u32, |acc, d| (acc << 6) | d) << (6 * (4 - chunk.len()));
        let bytes = n.to_be_bytes();
        out.extend_from_slice(&bytes[1..chunk.len()]);
    }
    out
}

fn rgb(path: &Path) -> image::RgbImage {
    image::open(path)
        .unwrap_or_else(|e| panic!("{}: {e}", path.display()))
        .to_rgb8()
}

/// Mean and largest difference in 8-bit levels.
fn difference(a: &image::RgbImage, b: &image::RgbImage) -> (f64, u8) {
    assert_eq!(a.dimensions(), b.dimensions());
    let (mut sum, mut max) = (0u64, 0u8);
    for (p, q) in a.as_raw().iter().zip(b.as_raw()) {
        let d = p.abs_diff(*q);
        sum += u64::from(d);
        max = max.max(d);
    }
    (sum as f64 / a.as_raw().len() as f64, max)
}

#[test]
fn the_full_level_reassembles_the_maps() {
    let (_, res) = results();
    let dir = tempfile::tempdir().expect("tmp");
    let site = dir.path().join("site");
    let said = publish(&site, &[]);
    assert!(said.contains("Published 1 (obverse)"), "{said}");
    let dzi = std::fs::read_to_string(site.join("obverse/albedo.dzi")).expect("dzi");
    assert!(
        dzi.contains("TileSize=\"256\"") && dzi.contains("Overlap=\"1\""),
        "{dzi}"
    );
    assert!(
        dzi.contains(&format!("<Size Width=\"{W}\" Height=\"{H}\"/>")),
        "{dzi}"
    );
    // DZI: level ceil(log2(320)) = 9 is the full image, level 0 one pixel.
    let files = site.join("obverse/albedo_files");
    assert!(files.join("0/0_0.png").is_file() && !files.join("10").exists());
    let albedo = rgb(&res.join("albedo.png"));
    let normals16 = image::open(res.join("normals.png"))
        .expect("normals")
        .to_rgb16();
    let mut assembled = image::RgbImage::new(W, H);
    let mut worst_normal = 0.0f32;
    for (col, row) in [(0, 0), (1, 0), (0, 1), (1, 1)] {
        let tile = rgb(&files.join(format!("9/{col}_{row}.png")));
        let packed = rgb(&site.join(format!("obverse/normals_files/9/{col}_{row}.png")));
        assert_eq!(tile.dimensions(), packed.dimensions());
        // Tiles carry one pixel of each neighbour.
        let (x0, y0) = (if col > 0 { 255 } else { 0 }, if row > 0 { 255 } else { 0 });
        let want_w = if col > 0 { W - 255 } else { 257 };
        let want_h = if row > 0 { H - 255 } else { 257 };
        assert_eq!(tile.dimensions(), (want_w, want_h), "tile {col}_{row}");
        for (x, y, p) in tile.enumerate_pixels() {
            let (ix, iy) = (x0 + x, y0 + y);
            assembled.put_pixel(ix, iy, *p);
            let n = wedgelight_publish::tiles::unpack_normal(packed.get_pixel(x, y).0);
            let truth =
                wedgelight_processing::maps::normal_from_png16(normals16.get_pixel(ix, iy).0);
            match (n, truth) {
                (Some(n), Some(t)) => {
                    let len = (t[0] * t[0] + t[1] * t[1] + t[2] * t[2]).sqrt();
                    for k in 0..3 {
                        worst_normal = worst_normal.max((n[k] - t[k] / len).abs());
                    }
                }
                (None, None) => {}
                other => panic!("definedness differs at {ix},{iy}: {other:?}"),
            }
        }
    }
    assert_eq!(assembled, albedo, "the full level is albedo.png, exactly");
    assert!(
        worst_normal < 2e-3,
        "normals within 12 bits: {worst_normal}"
    );
    // Relight's web format for OpenLIME, for the PTM and the HSH fit.
    for kind in ["ptm", "hsh"] {
        let info = std::fs::read_to_string(site.join(format!("obverse/relight-{kind}/info.json")))
            .expect("info.json");
        let v: serde_json::Value = serde_json::from_str(&info).expect("json");
        assert_eq!(v["type"], kind);
        assert_eq!(v["width"], W);
        // The capture's 16 lights, from report.json; the simulated frames
        // are linear, so no sRGB profile is claimed.
        assert_eq!(v["lights"].as_array().map(Vec::len), Some(3 * 16), "{kind}");
        assert!(v.get("colorprofile").is_none(), "{kind}");
        assert!(site
            .join(format!("obverse/relight-{kind}/plane_0.jpg"))
            .is_file());
    }
    let tablet: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(site.join("tablet.json")).expect("tablet"))
            .expect("json");
    assert_eq!(
        tablet["sides"][0]["relight"]["ptm"],
        "relight-ptm/info.json"
    );
    let page: serde_json::Value = serde_json::from_str(
        &std::fs::read_to_string(site.join("annotations.json")).expect("annotations"),
    )
    .expect("json");
    assert_eq!(page["type"], "AnnotationPage");
}

#[test]
fn the_browser_view_matches_relight() {
    let Some(chromium) = chromium() else { return };
    let (_, res) = results();
    let dir = tempfile::tempdir().expect("tmp");
    let site = dir.path().join("site");
    publish(&site, &["--no-relight-web"]);
    let server = Server::start(&site);
    let lights = [
        "-0.6,0.45,0.66:1,0.85,0.7:1.1",
        "0.5,-0.2,0.84:0.4,0.5,1:0.6",
    ];
    for style in ["shaded", "dry", "wet", "exaggerated:3", "dry+curvature"] {
        let relit = dir
            .path()
            .join(format!("relight-{}.png", style.replace([':', '+'], "_")));
        let mut args = vec!["relight", s(res), "--out", s(&relit), "--style", style];
        for l in &lights {
            args.push("--light");
            args.push(l);
        }
        ok(&run_str(&args));
        let fragment = format!(
            "zoom=1&x={}&y={}&style={}&{}&ui=0",
            W / 2,
            H / 2,
            style.replace('+', "%2B"),
            lights.map(|l| format!("light={l}")).join("&")
        );
        let shot = dir
            .path()
            .join(format!("browser-{}.png", style.replace([':', '+'], "_")));
        let page = browse(
            &chromium,
            &format!("{}index.html#{fragment}&snapshot=1", server.url),
            (640, 480),
            None,
        );
        assert!(
            page.console.is_empty(),
            "{style}: the console says {:?}",
            page.console
        );
        if !page.dom.contains("data-state=\"ready\"") {
            let keep = std::env::temp_dir().join("wedgelight-publish-failure");
            let _ = std::process::Command::new("cp")
                .arg("-r")
                .arg(&site)
                .arg(&keep)
                .status();
            eprintln!("URL {}index.html#{fragment}&snapshot=1", server.url);
        }
        assert!(
            page.dom.contains("data-state=\"ready\""),
            "{style}: the view did not finish loading: {}\n{}",
            page.stderr,
            page.dom
        );
        // The side is centred at 1:1 on whole pixels: cut it out.
        let view = image::load_from_memory(&snapshot_png(&page.dom))
            .expect("the snapshot is a PNG")
            .to_rgb8();
        let (vw, vh) = view.dimensions();
        assert!(
            vw >= W && vh >= H,
            "the page is {vw}x{vh}, smaller than the side"
        );
        let x0 = (f64::from(vw) / 2.0 - f64::from(W / 2)).round() as u32;
        let y0 = (f64::from(vh) / 2.0 - f64::from(H / 2)).round() as u32;
        image::imageops::crop_imm(&view, x0, y0, W, H)
            .to_image()
            .save(&shot)
            .expect("save the view");
        let (mean, max) = difference(&rgb(&shot), &rgb(&relit));
        eprintln!("{style}: the browser's view differs from relight by {mean:.3} levels on average, {max} at most");
        if mean > 2.0 {
            // Keep the two pictures for whoever reads the failure.
            let keep = std::env::temp_dir().join("wedgelight-publish-failure");
            let _ = std::fs::create_dir_all(&keep);
            let _ = std::fs::copy(&shot, keep.join("browser.png"));
            let _ = std::fs::copy(&relit, keep.join("relight.png"));
            panic!(
                "{style}: mean difference {mean:.2} levels (max {max}); both pictures are in {}",
                keep.display()
            );
        }
    }
}

#[test]
fn annotations_from_the_database_are_drawn_with_their_text() {
    let Some(chromium) = chromium() else { return };
    let (_, res) = results();
    let dir = tempfile::tempdir().expect("tmp");
    let db = dir.path().join("notes.sqlite");
    let albedo = res.join("albedo.png");
    let w3c = serde_json::json!({
        "@context": "http://www.w3.org/ns/anno.jsonld",
        "type": "AnnotationPage",
        "items": [
            {
                "type": "Annotation",
                "body": { "type": "TextualBody", "value": "broken sign, read ša" },
                "target": { "source": s(&albedo), "selector": {
                    "type": "FragmentSelector",
                    "conformsTo": "http://www.w3.org/TR/media-frags/",
                    "value": "xywh=pixel:120,80,60,40" } }
            },
            {
                "type": "Annotation",
                "body": { "type": "TextualBody", "value": "erasure" },
                "target": { "source": s(&albedo), "selector": {
                    "type": "SvgSelector",
                    "value": "<svg xmlns=\"http://www.w3.org/2000/svg\"><polygon points=\"250,200 300,210 280,260\"/></svg>" } }
            }
        ]
    });
    let file = dir.path().join("notes.json");
    std::fs::write(&file, w3c.to_string()).expect("write");
    ok(&run_str(&["db", "--db", s(&db), "import", s(&file)]));
    let site = dir.path().join("site");
    publish(
        &site,
        &["--db", s(&db), "--tablet", "1", "--no-relight-web"],
    );
    let page: serde_json::Value = serde_json::from_str(
        &std::fs::read_to_string(site.join("annotations.json")).expect("annotations"),
    )
    .expect("json");
    let items = page["items"].as_array().expect("items");
    assert_eq!(items.len(), 2, "{page}");
    assert!(items
        .iter()
        .all(|a| a["target"]["source"] == "obverse/albedo.dzi"));
    let server = Server::start(&site);
    let page = browse(
        &chromium,
        &format!("{}index.html", server.url),
        (900, 600),
        None,
    );
    assert!(
        page.console.is_empty(),
        "the console says {:?}",
        page.console
    );
    assert!(page.dom.contains("broken sign, read ša"), "{}", page.dom);
    assert!(page.dom.contains("erasure"));
    assert_eq!(
        page.dom.matches("class=\"region").count(),
        2,
        "{}",
        page.dom
    );
    assert!(
        page.dom.contains("data-state=\"ready\""),
        "the view finished loading"
    );
}

#[test]
fn publish_and_serve_refuse_bad_input() {
    let (f, res) = results();
    let dir = tempfile::tempdir().expect("tmp");
    let site = dir.path().join("site");
    std::fs::create_dir_all(&site).expect("mkdir");
    std::fs::write(site.join("keep.txt"), "mine").expect("write");
    let side = format!("obverse={}", s(res));
    let out = run_str(&["publish", &side, "--out", s(&site), "--no-relight-web"]);
    assert_one_sentence_error(&out, "--force");
    assert_eq!(
        std::fs::read_to_string(site.join("keep.txt")).expect("kept"),
        "mine"
    );
    // A folder without normals: nothing is written, the old site stays.
    let bare = dir.path().join("bare");
    std::fs::create_dir_all(&bare).expect("mkdir");
    std::fs::copy(res.join("albedo.png"), bare.join("albedo.png")).expect("copy");
    let out = run_str(&["publish", s(&bare), "--out", s(&site), "--force"]);
    assert_one_sentence_error(&out, "normals.png");
    assert!(site.join("keep.txt").is_file());
    // --force replaces only a site: this folder is someone's own.
    let out = run_str(&[
        "publish",
        &side,
        "--out",
        s(&site),
        "--force",
        "--no-relight-web",
    ]);
    assert_one_sentence_error(&out, "holds no site");
    assert!(site.join("keep.txt").is_file());
    // Nor may a site go into (or around) a result folder.
    let out = run_str(&[
        "publish",
        &side,
        "--out",
        s(&res.join("web")),
        "--no-relight-web",
    ]);
    assert_one_sentence_error(&out, "hold one another");
    assert!(!res.join("web").exists());
    // An earlier site is replaced whole by --force, and only once the new
    // one is done; a file put in it since is the user's, and is refused.
    let fresh = dir.path().join("fresh");
    ok(&run_str(&[
        "publish",
        &side,
        "--out",
        s(&fresh),
        "--no-relight-web",
    ]));
    std::fs::write(fresh.join("stale.txt"), "old").expect("write");
    let republish = || {
        run_str(&[
            "publish",
            &side,
            "--out",
            s(&fresh),
            "--force",
            "--no-relight-web",
        ])
    };
    assert_one_sentence_error(&republish(), "stale.txt");
    assert!(fresh.join("stale.txt").is_file());
    std::fs::remove_file(fresh.join("stale.txt")).expect("rm");
    ok(&republish());
    assert!(fresh.join("index.html").is_file());
    // `--out .` works from inside an empty folder.
    let here = dir.path().join("here");
    std::fs::create_dir_all(&here).expect("mkdir");
    let run = std::process::Command::new(binary())
        .current_dir(&here)
        .args(["publish", &side, "--out", ".", "--no-relight-web"])
        .output()
        .expect("runs");
    ok(&run);
    assert!(here.join("tablet.json").is_file());
    let leftovers: Vec<_> = std::fs::read_dir(dir.path())
        .expect("ls")
        .flatten()
        .filter(|e| e.file_name().to_string_lossy().contains("partial"))
        .collect();
    assert!(leftovers.is_empty(), "no staging folder is left behind");
    // Two sides of one name.
    let out = run_str(&["publish", &side, &side, "--out", s(&dir.path().join("s2"))]);
    assert_one_sentence_error(&out, "NAME=FOLDER");
    let missing = f.path("no-such-site");
    let out = run_str(&["serve", s(&missing), "--port", "0"]);
    assert_one_sentence_error(&out, "does not exist");
}

#[test]
fn serve_keeps_to_its_folder() {
    let dir = tempfile::tempdir().expect("tmp");
    let site = dir.path().join("site");
    std::fs::create_dir_all(&site).expect("mkdir");
    std::fs::write(site.join("index.html"), "<p>hello</p>").expect("write");
    std::fs::write(dir.path().join("secret.txt"), "private").expect("write");
    let server = Server::start(&site);
    let addr = server
        .url
        .trim_start_matches("http://")
        .trim_end_matches('/');
    let get = |path: &str| -> String {
        use std::io::{Read, Write};
        let mut c = std::net::TcpStream::connect(addr).expect("connect");
        write!(
            c,
            "GET {path} HTTP/1.1\r\nHost: x\r\nConnection: close\r\n\r\n"
        )
        .expect("send");
        let mut answer = String::new();
        c.read_to_string(&mut answer).expect("read");
        answer
    };
    let index = get("/");
    assert!(
        index.starts_with("HTTP/1.1 200") && index.contains("<p>hello</p>"),
        "{index}"
    );
    assert!(index
        .to_ascii_lowercase()
        .contains("content-type: text/html"));
    for path in ["/../secret.txt", "/%2e%2e/secret.txt", "/..%2fsecret.txt"] {
        let a = get(path);
        assert!(!a.contains("private"), "{path}: {a}");
        assert!(
            a.starts_with("HTTP/1.1 403") || a.starts_with("HTTP/1.1 404"),
            "{path}: {a}"
        );
    }
    assert!(get("/missing.png").starts_with("HTTP/1.1 404"));
}

/// A synthetic 24 MP side (6000x4000) is tiled holding a few tile rows, not
/// the maps: run with `--ignored`, ideally on a release build, for the
/// numbers in docs/web-edition.md.
#[test]
#[ignore = "24 MP: minutes in a debug build"]
fn a_24_megapixel_side_is_tiled_in_little_memory() {
    let dir = tempfile::tempdir().expect("tmp");
    // WEDGELIGHT_24MP_DIR keeps the synthetic side there, to time a release build on it.
    let res = std::env::var_os("WEDGELIGHT_24MP_DIR")
        .map_or_else(|| dir.path().join("results"), PathBuf::from);
    std::fs::create_dir_all(&res).expect("mkdir");
    let (w, h) = (6000u32, 4000u32);
    let albedo = image::RgbImage::from_fn(w, h, |x, y| {
        image::Rgb([(x % 251) as u8, (y % 241) as u8, ((x + y) % 239) as u8])
    });
    albedo.save(res.join("albedo.png")).expect("albedo");
    drop(albedo);
    let normals = image::ImageBuffer::<image::Rgb<u16>, Vec<u16>>::from_fn(w, h, |x, y| {
        let (nx, ny) = (
            (x as f32 * 0.01).sin() * 0.4,
            (y as f32 * 0.013).cos() * 0.4,
        );
        let nz = (1.0 - nx * nx - ny * ny).sqrt();
        image::Rgb([nx, ny, nz].map(|c| ((c + 1.0) * 0.5 * 65535.0).round() as u16))
    });
    normals.save(res.join("normals.png")).expect("normals");
    drop(normals);
    std::fs::write(res.join("report.json"), r#"{"albedo_png_scale": 1.0}"#).expect("report");
    let site = dir.path().join("site");
    let said = ok(&run_str(&["publish", s(&res), "--out", s(&site)]));
    eprintln!("{said}");
    let peak_mb: u64 = said
        .split("peak memory ")
        .nth(1)
        .and_then(|t| t.split(' ').next())
        .and_then(|n| n.parse().ok())
        .expect("the summary names the peak memory");
    assert!(peak_mb < 400, "24 MP tiled in {peak_mb} MB");
}
