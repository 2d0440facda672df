//! What a unit's result depends on, as one digest: the input files' names,
//! sizes and modification times, and the manifest's or `.lp`'s own bytes
//! (a manifest holds every frame's SHA-256). Nothing here reads an image.

use std::fmt::Write as _;
use std::path::Path;
use std::time::UNIX_EPOCH;

use serde::Deserialize;
use wedgelight_processing::capture::{sha256_hex, MANIFEST_NAME};
use wedgelight_processing::lp::LightFile;

use super::discover::UnitKind;

/// A unit's inputs as they are now.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct Fingerprint {
    /// Hex SHA-256.
    pub digest: String,
    /// The input files counted (manifest or `.lp`, frames, calibration).
    pub files: usize,
    pub bytes: u64,
    /// Why processing will fail, where that shows already (a missing frame,
    /// an unreadable manifest); the unit is still tried, and `process` says it.
    pub problem: Option<String>,
}

/// Size and modification time (ns since 1970) of a file, or `None` when it
/// is missing or not a file.
#[must_use]
pub fn stat(path: &Path) -> Option<(u64, u128)> {
    let m = std::fs::metadata(path)
        .ok()
        .filter(std::fs::Metadata::is_file)?;
    let t = m
        .modified()
        .ok()
        .and_then(|t| t.duration_since(UNIX_EPOCH).ok())
        .map_or(0, |d| d.as_nanos());
    Some((m.len(), t))
}

/// Builds the text that is hashed, line by line.
struct Lines {
    text: String,
    files: usize,
    bytes: u64,
    problem: Option<String>,
}

impl Lines {
    fn new() -> Self {
        Self {
            text: String::new(),
            files: 0,
            bytes: 0,
            problem: None,
        }
    }

    /// A file by its name (as the manifest or `.lp` gives it) and stat.
    fn file(&mut self, what: &str, name: &str, path: &Path) {
        match stat(path) {
            Some((len, mtime_ns)) => {
                let _ = writeln!(self.text, "{what} {name:?} {len} {mtime_ns}");
                self.files += 1;
                self.bytes += len;
            }
            None => {
                let _ = writeln!(self.text, "{what} {name:?} missing");
                self.problem
                    .get_or_insert_with(|| format!("{} is missing", path.display()));
            }
        }
    }

    /// The manifest or `.lp` itself, hashed whole: its bytes, or `None`
    /// (and the problem) when it cannot be read.
    fn head(&mut self, tag: &str, what: &str, path: &Path) -> Option<Vec<u8>> {
        match std::fs::read(path) {
            Ok(bytes) => {
                let _ = writeln!(self.text, "{tag} {}", sha256_hex(&bytes));
                self.files += 1;
                self.bytes += bytes.len() as u64;
                Some(bytes)
            }
            Err(e) => {
                let _ = writeln!(self.text, "{tag} unreadable");
                self.problem = Some(format!("{what} {} cannot be read: {e}", path.display()));
                None
            }
        }
    }

    fn finish(self) -> Fingerprint {
        Fingerprint {
            digest: sha256_hex(self.text.as_bytes()),
            files: self.files,
            bytes: self.bytes,
            problem: self.problem,
        }
    }
}

/// The fingerprint of the unit whose input is `input`.
#[must_use]
pub fn of_unit(input: &Path, kind: UnitKind) -> Fingerprint {
    match kind {
        UnitKind::Capture => of_capture(input),
        UnitKind::Lp => of_light_file(input),
    }
}

/// The part of a manifest the fingerprint reads.
#[derive(Deserialize)]
struct ManifestFiles {
    frames: Vec<FrameFile>,
    calibration: Option<CalibrationFile>,
}

#[derive(Deserialize)]
struct FrameFile {
    file: String,
    state: String,
}

#[derive(Deserialize)]
struct CalibrationFile {
    file: String,
}

fn of_capture(dir: &Path) -> Fingerprint {
    let mut lines = Lines::new();
    let path = dir.join(MANIFEST_NAME);
    let Some(bytes) = lines.head("manifest", "capture manifest", &path) else {
        return lines.finish();
    };
    match serde_json::from_slice::<ManifestFiles>(&bytes) {
        Ok(m) => {
            for f in m.frames.iter().filter(|f| f.state == "ok") {
                lines.file("frame", &f.file, &dir.join(&f.file));
            }
            if let Some(c) = &m.calibration {
                lines.file("calibration", &c.file, &dir.join(&c.file));
            }
        }
        Err(e) => {
            lines.problem = Some(format!(
                "capture manifest {} is not valid: {e}",
                path.display()
            ));
        }
    }
    lines.finish()
}

/// A `.lp` and the images it names (relative names from its folder).
#[must_use]
pub fn of_light_file(path: &Path) -> Fingerprint {
    let mut lines = Lines::new();
    let Some(bytes) = lines.head("lp", "light file", path) else {
        return lines.finish();
    };
    let base = path.parent().unwrap_or(Path::new("."));
    match LightFile::parse(&String::from_utf8_lossy(&bytes), base) {
        Ok(lights) => {
            for image in lights.images() {
                let name = image.strip_prefix(base).unwrap_or(&image);
                lines.file("image", &name.to_string_lossy(), &image);
            }
        }
        Err(e) => {
            let mut e = e;
            e.path = Some(path.to_path_buf());
            lines.problem = Some(e.to_string());
        }
    }
    lines.finish()
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn a_light_files_fingerprint_follows_its_images_sizes_and_times() {
        let dir = tempfile::tempdir().unwrap();
        let lp = dir.path().join("t.lp");
        std::fs::write(&lp, "2\na.png 0 0 1\nb.png 0.6 0 0.8\n").unwrap();
        std::fs::write(dir.path().join("a.png"), b"aaaa").unwrap();
        let missing = of_light_file(&lp);
        assert!(
            missing.problem.as_deref().unwrap().contains("b.png"),
            "{missing:?}"
        );
        std::fs::write(dir.path().join("b.png"), b"bb").unwrap();
        let first = of_light_file(&lp);
        assert_eq!(
            (first.files, first.bytes, first.problem.clone()),
            (3, 30 + 4 + 2, None)
        );
        assert_ne!(first.digest, missing.digest);
        assert_eq!(of_light_file(&lp), first, "nothing changed");
        std::fs::write(dir.path().join("b.png"), b"bbb").unwrap();
        let grown = of_light_file(&lp);
        assert_ne!(grown.digest, first.digest, "a frame changed size");
        let f = std::fs::File::options()
            .write(true)
            .open(dir.path().join("b.png"))
            .unwrap();
        f.set_modified(UNIX_EPOCH + std::time::Duration::from_secs(7))
            .unwrap();
        assert_ne!(
            of_light_file(&lp).digest,
            grown.digest,
            "a frame's time changed"
        );
    }

    #[test]
    fn a_capture_counts_its_usable_frames_and_its_calibration() {
        let dir = tempfile::tempdir().unwrap();
        let manifest = r#"{"frames":[{"file":"led_000.png","state":"ok"},{"file":"led_001.png","state":"dark"}],"calibration":{"file":"calibration.json"}}"#;
        std::fs::write(dir.path().join(MANIFEST_NAME), manifest).unwrap();
        std::fs::write(dir.path().join("led_000.png"), b"x").unwrap();
        std::fs::write(dir.path().join("calibration.json"), b"{}").unwrap();
        let fp = of_capture(dir.path());
        assert_eq!((fp.files, fp.problem.clone()), (3, None), "{fp:?}");
        std::fs::write(
            dir.path().join(MANIFEST_NAME),
            manifest.replace("dark", "ok"),
        )
        .unwrap();
        let fp2 = of_capture(dir.path());
        assert!(fp2.problem.unwrap().contains("led_001.png"));
        std::fs::write(dir.path().join(MANIFEST_NAME), "{").unwrap();
        assert!(of_capture(dir.path())
            .problem
            .unwrap()
            .contains("is not valid"));
    }
}
