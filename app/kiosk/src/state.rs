//! What the kiosk remembers across restarts: the screen, the hardware, the
//! calibration, the tablet and side, the capture in progress, the results
//! and the light setup. Written atomically on every change, so a crash or a
//! pulled plug reopens the kiosk where it was.

use std::path::{Path, PathBuf};

use serde::{Deserialize, Serialize};
use wedgelight_processing::relight::LightSetup;

use super::jobs::Hardware;

/// The screens, in the order of the guided flow.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
pub enum Screen {
    Hardware,
    Calibration,
    Tablet,
    Capture,
    Processing,
    Preview,
    Sides,
    Annotate,
}

impl Screen {
    /// The steps shown across the top.
    pub const FLOW: [Screen; 6] = [
        Screen::Hardware,
        Screen::Calibration,
        Screen::Tablet,
        Screen::Capture,
        Screen::Processing,
        Screen::Preview,
    ];

    #[must_use]
    pub fn title(self) -> &'static str {
        match self {
            Self::Hardware => "Hardware",
            Self::Calibration => "Calibration",
            Self::Tablet => "Tablet",
            Self::Capture => "Capture",
            Self::Processing => "Processing",
            Self::Preview => "Relight",
            Self::Sides => "All sides",
            Self::Annotate => "Annotate",
        }
    }
}

/// The sides of a tablet a capture can be of.
pub const SIDES: [&str; 6] = ["obverse", "reverse", "top", "bottom", "left", "right"];

/// A side with results.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct SideRecord {
    pub museum_number: String,
    pub side: String,
    pub capture: PathBuf,
    pub results: PathBuf,
}

/// A calibration the kiosk made, for reuse on the same dome.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct CalibrationEntry {
    pub path: PathBuf,
    pub dome: String,
    pub camera: String,
    pub created: String,
}

/// Everything persisted.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(default)]
pub struct Saved {
    pub version: u32,
    pub screen: Screen,
    pub hardware: Hardware,
    pub calibration: Option<PathBuf>,
    pub calibrations: Vec<CalibrationEntry>,
    pub museum_number: String,
    pub side: String,
    /// The capture folder of the current side, once started.
    pub capture: Option<PathBuf>,
    /// Whether that capture finished.
    pub capture_complete: bool,
    /// The current side's full-resolution results, once processed.
    pub results: Option<PathBuf>,
    pub sides: Vec<SideRecord>,
    pub setup: LightSetup,
    pub style: String,
}

impl Default for Saved {
    fn default() -> Self {
        Self {
            version: 1,
            screen: Screen::Hardware,
            hardware: Hardware {
                dome: "mock".into(),
                camera: "mock".into(),
                exposure_ms: 0.0,
            },
            calibration: None,
            calibrations: Vec::new(),
            museum_number: String::new(),
            side: SIDES[0].into(),
            capture: None,
            capture_complete: false,
            results: None,
            sides: Vec::new(),
            setup: LightSetup::default(),
            style: "dry".into(),
        }
    }
}

impl Saved {
    /// The state file in `dir`.
    #[must_use]
    pub fn path(dir: &Path) -> PathBuf {
        dir.join("kiosk.json")
    }

    /// Reads the state, or starts afresh when there is none. A state file
    /// that cannot be read is kept aside (never overwritten) and named in
    /// the returned note.
    #[must_use]
    pub fn load(dir: &Path) -> (Self, Option<String>) {
        let path = Self::path(dir);
        let Ok(text) = std::fs::read_to_string(&path) else {
            return (Self::default(), None);
        };
        match serde_json::from_str::<Self>(&text) {
            Ok(s) => (s, None),
            Err(e) => {
                // A name not taken, so an earlier one kept aside stays.
                let aside = (1..=1000)
                    .map(|n| match n {
                        1 => dir.join("kiosk.json.unreadable"),
                        n => dir.join(format!("kiosk.json.unreadable-{n}")),
                    })
                    .find(|p| std::fs::symlink_metadata(p).is_err())
                    .unwrap_or_else(|| dir.join("kiosk.json.unreadable"));
                let _ = std::fs::rename(&path, &aside);
                (
                    Self::default(),
                    Some(format!(
                        "the kiosk's saved state {} could not be read ({e}); it is kept as {} and the kiosk starts afresh",
                        path.display(),
                        aside.display()
                    )),
                )
            }
        }
    }

    /// Writes the state atomically.
    pub fn store(&self, dir: &Path) -> Result<(), String> {
        std::fs::create_dir_all(dir).map_err(|e| format!("{}: {e}", dir.display()))?;
        let text = serde_json::to_string_pretty(self).map_err(|e| e.to_string())?;
        wedgelight_processing::capture::write_atomic(&Self::path(dir), text.as_bytes())
            .map_err(|e| format!("{}: {e}", Self::path(dir).display()))
    }

    /// Folder of the current side's capture and results.
    #[must_use]
    pub fn side_dir(&self, dir: &Path) -> PathBuf {
        let number: String = self
            .museum_number
            .chars()
            .map(|c| {
                if c.is_alphanumeric() || c == '-' || c == '.' {
                    c
                } else {
                    '_'
                }
            })
            .collect();
        let number = if number.is_empty() {
            "unnamed".to_owned()
        } else {
            number
        };
        dir.join("tablets").join(number).join(&self.side)
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn state_round_trips_and_a_broken_file_is_kept_aside() {
        let dir = tempfile::tempdir().expect("tmp");
        let s = Saved {
            museum_number: "BM 92670 / ᵈUTU".into(),
            screen: Screen::Capture,
            ..Saved::default()
        };
        s.store(dir.path()).expect("store");
        assert_eq!(Saved::load(dir.path()), (s.clone(), None));
        std::fs::write(Saved::path(dir.path()), "{ not json").expect("write");
        let (fresh, note) = Saved::load(dir.path());
        assert_eq!(fresh, Saved::default());
        assert!(note.expect("note").contains("kiosk.json.unreadable"));
        assert_eq!(
            std::fs::read_to_string(dir.path().join("kiosk.json.unreadable")).expect("aside"),
            "{ not json"
        );
        // A second broken state keeps the first one aside too.
        std::fs::write(Saved::path(dir.path()), "{ also not").expect("write");
        let (_, note) = Saved::load(dir.path());
        assert!(note.expect("note").contains("kiosk.json.unreadable-2"));
        assert_eq!(
            std::fs::read_to_string(dir.path().join("kiosk.json.unreadable")).expect("aside"),
            "{ not json"
        );
        assert!(s
            .side_dir(dir.path())
            .ends_with("tablets/BM_92670___ᵈUTU/obverse"));
    }
}
