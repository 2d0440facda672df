//! The structure ARCHITECTURE.md promises, checked against the tree:
//! every crate of the workspace has its row, its dependencies on our own
//! crates are the edges that row allows, the kiosk never reaches into the
//! command-line front end. The length of functions is clippy's
//! `too_many_lines` (at most 150 lines of code, `clippy.toml`), which
//! `.ci/run` denies.

use std::collections::BTreeSet;
use std::path::{Path, PathBuf};
use std::process::Command;

use serde_json::Value;

fn workspace() -> PathBuf {
    Path::new(env!("CARGO_MANIFEST_DIR"))
        .parent()
        .expect("workspace root")
        .to_path_buf()
}

/// `cargo metadata` of the workspace's own packages.
fn metadata() -> Value {
    let out = Command::new(env!("CARGO"))
        .args([
            "metadata",
            "--format-version",
            "1",
            "--no-deps",
            "--offline",
        ])
        .current_dir(workspace())
        .output()
        .expect("cargo metadata runs");
    assert!(
        out.status.success(),
        "{}",
        String::from_utf8_lossy(&out.stderr)
    );
    serde_json::from_slice(&out.stdout).expect("cargo metadata's JSON")
}

/// One row of ARCHITECTURE.md's crate table.
#[derive(Debug)]
struct Row {
    krate: String,
    /// A folder relative to the workspace, maybe with one `*` segment.
    path: String,
    /// The folders of the crates it may depend on.
    allowed: BTreeSet<String>,
}

fn backticked(cell: &str) -> Vec<String> {
    cell.split('`')
        .skip(1)
        .step_by(2)
        .map(|s| s.trim_end_matches('/').to_string())
        .collect()
}

fn rows(architecture: &str) -> Vec<Row> {
    let table = architecture
        .split("## Crates")
        .nth(1)
        .expect("ARCHITECTURE.md has a `## Crates` section");
    table
        .lines()
        .skip_while(|l| !l.starts_with('|'))
        .take_while(|l| l.starts_with('|'))
        .filter(|l| l.starts_with("| `"))
        .map(|l| {
            let cells: Vec<&str> = l.split('|').collect();
            assert!(cells.len() >= 6, "a crate row has four cells: {l}");
            let krate = backticked(cells[1]).join("");
            let path = backticked(cells[2]).join("");
            let allowed = backticked(cells[cells.len() - 2]).into_iter().collect();
            Row {
                krate,
                path,
                allowed,
            }
        })
        .collect()
}

/// Does a folder match a row's path (`plugins/testing/*` matches each test plugin)?
fn matches(pattern: &str, dir: &str) -> bool {
    let p: Vec<&str> = pattern.split('/').collect();
    let d: Vec<&str> = dir.split('/').collect();
    p.len() == d.len() && p.iter().zip(&d).all(|(a, b)| *a == "*" || a == b)
}

fn relative(root: &Path, dir: &str) -> String {
    Path::new(dir)
        .strip_prefix(root)
        .unwrap_or_else(|_| panic!("{dir} lies outside the workspace"))
        .to_string_lossy()
        .replace('\\', "/")
}

#[test]
fn each_crate_depends_only_on_the_edges_architecture_md_allows() {
    let root = workspace();
    let architecture =
        std::fs::read_to_string(root.join("ARCHITECTURE.md")).expect("ARCHITECTURE.md");
    let rows = rows(&architecture);
    assert!(
        rows.len() >= 5,
        "too few crate rows in ARCHITECTURE.md: {rows:?}"
    );
    let meta = metadata();
    let root = PathBuf::from(meta["workspace_root"].as_str().expect("workspace_root"));
    let mut problems = Vec::new();
    let packages = meta["packages"].as_array().expect("packages");
    for package in packages {
        let name = package["name"].as_str().expect("package name");
        let manifest = Path::new(package["manifest_path"].as_str().expect("manifest_path"));
        let dir = relative(
            &root,
            &manifest.parent().expect("crate folder").to_string_lossy(),
        );
        let Some(row) = rows.iter().find(|r| matches(&r.path, &dir)) else {
            problems.push(format!(
                "crate {name} ({dir}/) has no row in ARCHITECTURE.md"
            ));
            continue;
        };
        let prefix = row.krate.trim_end_matches('*');
        if !name.starts_with(prefix) {
            problems.push(format!(
                "crate {name} ({dir}/) stands in the row of {}",
                row.krate
            ));
        }
        for dep in package["dependencies"].as_array().expect("dependencies") {
            let Some(dep_dir) = dep["path"].as_str() else {
                continue; // not a crate of ours
            };
            let dep_dir = relative(&root, dep_dir);
            if !row.allowed.contains(&dep_dir) {
                problems.push(format!(
                    "crate {name} ({dir}/) depends on {dep_dir}/, which its row does not allow ({:?})",
                    row.allowed
                ));
            }
        }
    }
    assert!(problems.is_empty(), "{}", problems.join("\n"));
}

/// The non-test Rust files under `dir`.
fn sources(dir: &Path, found: &mut Vec<PathBuf>) {
    let Ok(entries) = std::fs::read_dir(dir) else {
        return;
    };
    for entry in entries.flatten() {
        let path = entry.path();
        let name = entry.file_name();
        if path.is_dir() {
            if name != "tests" && name != "target" && name != "benches" {
                sources(&path, found);
            }
        } else if path.extension().is_some_and(|e| e == "rs") && name != "tests.rs" {
            found.push(path);
        }
    }
}

/// The crates of `wedgelight-*`'s normal dependency tree.
fn tree_of(package: &str) -> std::collections::BTreeSet<String> {
    let out = Command::new(env!("CARGO"))
        .args([
            "tree",
            "-p",
            package,
            "-e",
            "normal",
            "--prefix",
            "none",
            "--offline",
        ])
        .current_dir(workspace())
        .output()
        .expect("cargo tree runs");
    assert!(
        out.status.success(),
        "{}",
        String::from_utf8_lossy(&out.stderr)
    );
    String::from_utf8_lossy(&out.stdout)
        .lines()
        .filter_map(|l| l.split_whitespace().next())
        .map(str::to_owned)
        .collect()
}

/// The kiosk cannot reach the command line: neither the CLI crate nor
/// clap is in its tree, so it calls the core as any front end does.
#[test]
fn the_kiosk_never_calls_into_the_command_line_front_end() {
    let names = tree_of("wedgelight-kiosk");
    assert!(
        names.contains("wedgelight-core") && names.contains("eframe"),
        "the tree of wedgelight-kiosk was not read: {names:?}"
    );
    let found: Vec<&str> = ["wedgelight", "clap", "indicatif"]
        .into_iter()
        .filter(|f| names.contains(*f))
        .collect();
    assert!(found.is_empty(), "wedgelight-kiosk links {found:?}");
}

/// The core is what Slurm nodes, batch and every headless run link: none of
/// the GUI stack, the GPU or the command line may reach it, even through
/// another crate.
#[test]
fn the_core_links_no_gui_gpu_or_command_line_crate() {
    let names = tree_of("wedgelight-core");
    assert!(
        names.contains("wedgelight-processing") && names.contains("wedgelight-hal"),
        "the tree of wedgelight-core was not read: {names:?}"
    );
    let forbidden = [
        "eframe",
        "egui",
        "egui-wgpu",
        "wgpu",
        "winit",
        "clap",
        "indicatif",
        "wedgelight",
        "wedgelight-gpu",
    ];
    let found: Vec<&&str> = forbidden.iter().filter(|f| names.contains(**f)).collect();
    assert!(found.is_empty(), "wedgelight-core links {found:?}");
}

/// Lines of a source file before its test module (by convention its last
/// item, `#[cfg(test)] mod tests`).
fn non_test_lines(path: &Path) -> usize {
    std::fs::read_to_string(path)
        .expect("source")
        .lines()
        .take_while(|l| l.trim() != "#[cfg(test)]")
        .count()
}

/// The non-test Rust of each crate: `src/` and its binaries, not its
/// `tests/`, `benches/` or `examples/`, and not the crates nested in its
/// folder (`app/` holds `app/core`, ...).
fn lines_per_crate() -> Vec<(String, usize)> {
    let meta = metadata();
    let dirs: Vec<(String, PathBuf)> = meta["packages"]
        .as_array()
        .expect("packages")
        .iter()
        .map(|p| {
            let manifest = PathBuf::from(p["manifest_path"].as_str().expect("manifest_path"));
            let name = p["name"].as_str().expect("name").to_owned();
            (name, manifest.parent().expect("crate folder").to_path_buf())
        })
        .collect();
    dirs.iter()
        .filter(|(name, _)| name != "wedgelight-tests")
        .map(|(name, dir)| {
            let mut files = Vec::new();
            sources(&dir.join("src"), &mut files);
            let nested: Vec<&PathBuf> = dirs
                .iter()
                .map(|(_, d)| d)
                .filter(|d| *d != dir && d.starts_with(dir))
                .collect();
            let lines = files
                .iter()
                .filter(|f| !nested.iter().any(|d| f.starts_with(d)))
                .filter(|f| !f.components().any(|c| c.as_os_str() == "examples"))
                .map(|f| non_test_lines(f))
                .sum();
            (name.clone(), lines)
        })
        .collect()
}

/// No crate holds the whole program: each at most 30 % of the workspace's
/// non-test Rust, so that the crates show the architecture.
#[test]
fn no_crate_holds_more_than_30_percent_of_the_non_test_code() {
    let crates = lines_per_crate();
    let total: usize = crates.iter().map(|(_, n)| n).sum();
    assert!(total > 20_000, "too little code was counted: {crates:?}");
    let mut table: Vec<String> = crates
        .iter()
        .map(|(name, n)| format!("{name}: {n} ({:.1} %)", 100.0 * *n as f64 / total as f64))
        .collect();
    table.sort();
    // Seen with `--nocapture`: the crate table of ARCHITECTURE.md's sizes.
    eprintln!("{}", table.join("\n"));
    let over: Vec<&(String, usize)> = crates
        .iter()
        .filter(|(_, n)| *n as f64 > 0.30 * total as f64)
        .collect();
    assert!(
        over.is_empty(),
        "crates over 30 %: {over:?}\n{}",
        table.join("\n")
    );
    assert!(
        crates.iter().filter(|(_, n)| *n > 1000).count() >= 6,
        "{}",
        table.join("\n")
    );
}
