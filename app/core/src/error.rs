//! The one error type of the core: what went wrong, in one sentence naming
//! the file or device, and of which kind, so that each front end can answer
//! in its own words (the CLI with an exit status, the kiosk on its screen).
//!
//! A sentence that advises changing a setting names it as a [`Setting`],
//! not as a flag: the CLI spells it as its flag (`--scratch-dir`), the
//! kiosk and the logs in words ([`Setting::words`]).

use std::fmt;

use wedgelight_processing::bands::{format_bytes, BandError};
use wedgelight_processing::stack::StackError;

/// A failure of a core operation. What was saved before it is intact.
#[derive(Debug, Clone, PartialEq, Eq, thiserror::Error)]
pub enum Error {
    /// A file, folder or device that the run was given is missing, damaged
    /// or unfit, or an output cannot be written.
    #[error("{}", one_sentence(&.0.to_string()))]
    Input(Sentence),
    /// Options that do not go together, or a value outside its range: the
    /// request itself is wrong, whatever the files hold.
    #[error("{}", one_sentence(&.0.to_string()))]
    Options(Sentence),
    /// The caller asked the run to stop.
    #[error("processing was cancelled.")]
    Cancelled,
}

/// A setting of a request that an error's advice names.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash)]
pub enum Setting {
    /// Where the outputs (or the capture) go.
    Out,
    /// Continue the capture already in the folder.
    Resume,
    /// Replace files of an output's name that Wedgelight did not write.
    Force,
    /// Where the band store of a large stack goes.
    ScratchDir,
    /// The most scratch on disk.
    ScratchLimit,
    /// The most memory to use.
    MemoryLimit,
    /// How samples relate to light.
    InputTransfer,
    /// A dome geometry file.
    DomeGeometry,
    /// A white-sheet folder to calibrate from.
    White,
    /// A mask image.
    Mask,
    /// A calibration file of an earlier run.
    Calibration,
    /// A light-intensities file.
    LightIntensities,
    /// A JPEG PTM.
    PtmJpeg,
    /// The LED drive level.
    Level,
    /// The camera's pixel format.
    PixelFormat,
    /// The exposure.
    ExposureMs,
    /// The camera's gain.
    Gain,
    /// The lens aperture.
    FNumber,
    /// Render on the GPU.
    Gpu,
    /// Write linear 16-bit samples.
    Linear,
}

impl Setting {
    /// The setting in plain words, for a front end without flags (the
    /// kiosk) and for logs.
    #[must_use]
    pub fn words(self) -> &'static str {
        match self {
            Self::Out => "output",
            Self::Resume => "resume turned on",
            Self::Force => "the go-ahead",
            Self::ScratchDir => "the scratch folder",
            Self::ScratchLimit => "the scratch limit",
            Self::MemoryLimit => "the memory limit",
            Self::InputTransfer => "the input transfer",
            Self::DomeGeometry => "the dome geometry",
            Self::White => "a white sheet",
            Self::Mask => "the mask",
            Self::Calibration => "a calibration file",
            Self::LightIntensities => "a light-intensities file",
            Self::PtmJpeg => "the JPEG PTM",
            Self::Level => "the LED level",
            Self::PixelFormat => "the pixel format",
            Self::ExposureMs => "the exposure",
            Self::Gain => "the gain",
            Self::FNumber => "the aperture",
            Self::Gpu => "the GPU",
            Self::Linear => "linear output",
        }
    }
}

/// One piece of a [`Sentence`].
#[derive(Debug, Clone, PartialEq, Eq)]
pub enum Part {
    Text(String),
    Setting(Setting),
}

impl From<&str> for Part {
    fn from(s: &str) -> Self {
        Self::Text(s.to_owned())
    }
}

impl From<String> for Part {
    fn from(s: String) -> Self {
        Self::Text(s)
    }
}

impl From<Setting> for Part {
    fn from(s: Setting) -> Self {
        Self::Setting(s)
    }
}

impl From<Setting> for Sentence {
    fn from(s: Setting) -> Self {
        Self(vec![Part::Setting(s)])
    }
}

/// How this process spells settings in `Display`: the CLI sets its flags
/// ([`spell_settings_as`]); unset, they are in words.
static SPELLING: std::sync::OnceLock<fn(Setting) -> &'static str> = std::sync::OnceLock::new();

/// Makes every sentence shown by this process spell settings with `spell`
/// (the command line's flags), so that a message passed along as text (a
/// batch unit's failure, a warning) reads as the front end's. Set once, by
/// a front end that has flags; the kiosk leaves it unset.
pub fn spell_settings_as(spell: fn(Setting) -> &'static str) {
    let _ = SPELLING.set(spell);
}

/// A message whose settings a front end spells: text and [`Setting`]s.
/// Shown as it is (`Display`), the settings are in words.
#[derive(Debug, Clone, Default, PartialEq, Eq)]
pub struct Sentence(Vec<Part>);

impl Sentence {
    #[must_use]
    pub fn from_parts(parts: Vec<Part>) -> Self {
        Self(parts)
    }

    /// The sentences one after the other.
    #[must_use]
    pub fn concat(pieces: Vec<Sentence>) -> Self {
        Self(pieces.into_iter().flat_map(|s| s.0).collect())
    }

    /// The sentence with each setting spelled by `spell`.
    #[must_use]
    pub fn render(&self, spell: &dyn Fn(Setting) -> String) -> String {
        self.0
            .iter()
            .map(|p| match p {
                Part::Text(t) => t.clone(),
                Part::Setting(s) => spell(*s),
            })
            .collect()
    }

    /// Its pieces, to build a longer sentence from it.
    #[must_use]
    pub fn into_parts(self) -> Vec<Part> {
        self.0
    }

    /// The settings it names, in order.
    pub fn settings(&self) -> impl Iterator<Item = Setting> + '_ {
        self.0.iter().filter_map(|p| match p {
            Part::Setting(s) => Some(*s),
            Part::Text(_) => None,
        })
    }
}

impl From<String> for Sentence {
    fn from(s: String) -> Self {
        Self(vec![Part::Text(s)])
    }
}

impl From<&str> for Sentence {
    fn from(s: &str) -> Self {
        Self(vec![Part::Text(s.to_owned())])
    }
}

impl fmt::Display for Sentence {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        match SPELLING.get() {
            Some(spell) => f.write_str(&self.render(&|s| spell(s).to_owned())),
            None => f.write_str(&self.render(&|s| s.words().to_owned())),
        }
    }
}

/// A [`Sentence`] from its pieces: text (`&str`, `String`), [`Setting`]s
/// and other sentences.
#[macro_export]
macro_rules! sentence {
    ($($part:expr),+ $(,)?) => {
        $crate::error::Sentence::concat(vec![$($crate::error::Sentence::from($part)),+])
    };
}

impl Error {
    /// A failure caused by the input.
    #[must_use]
    pub fn new(message: impl Into<Sentence>) -> Self {
        Self::Input(message.into())
    }

    /// A request whose options make no sense together.
    #[must_use]
    pub fn options(message: impl Into<Sentence>) -> Self {
        Self::Options(message.into())
    }

    /// The sentence with each setting spelled by `spell` (the CLI's flags).
    #[must_use]
    pub fn render(&self, spell: &dyn Fn(Setting) -> String) -> String {
        match self {
            Self::Input(s) | Self::Options(s) => one_sentence(&s.render(spell)),
            Self::Cancelled => self.to_string(),
        }
    }

    /// True when the request, not its input, is at fault.
    #[must_use]
    pub fn is_options(&self) -> bool {
        matches!(self, Self::Options(_))
    }

    /// The settings its advice names.
    #[must_use]
    pub fn settings(&self) -> Vec<Setting> {
        match self {
            Self::Input(s) | Self::Options(s) => s.settings().collect(),
            Self::Cancelled => Vec::new(),
        }
    }
}

/// Keeps a message one sentence: line breaks of underlying errors
/// flattened, and a full stop at its end.
fn one_sentence(message: &str) -> String {
    let m = message.trim_end().replace(['\n', '\r'], " ");
    if m.ends_with(['.', '!', '?']) {
        m
    } else {
        format!("{m}.")
    }
}

macro_rules! from_display {
    ($($t:ty),*) => {$(
        impl From<$t> for Error {
            fn from(e: $t) -> Self {
                Self::new(e.to_string())
            }
        }
    )*};
}

/// Processing states what is wrong; the advice that names a setting is the
/// core's to add.
impl From<StackError> for Error {
    fn from(e: StackError) -> Self {
        match &e {
            StackError::OverBudget { .. } => Self::new(crate::sentence!(
                e.to_string(),
                ", or, if it really is that large, raise ",
                Setting::MemoryLimit,
            )),
            _ => Self::new(e.to_string()),
        }
    }
}

impl From<BandError> for Error {
    fn from(e: BandError) -> Self {
        match e {
            BandError::Stack(inner) => inner.into(),
            BandError::BudgetTooSmall { need, .. } => Self::new(crate::sentence!(
                e.to_string(),
                "; raise ",
                Setting::MemoryLimit,
                format!(" to at least {}", format_bytes(need * 2)),
            )),
            BandError::ScratchWrite(..) => Self::new(crate::sentence!(
                e.to_string(),
                ": free space or point ",
                Setting::ScratchDir,
                " at a folder that has it",
            )),
            other => Self::new(other.to_string()),
        }
    }
}

from_display!(
    wedgelight_processing::lp::LpError,
    wedgelight_processing::calibration::CalibrationError,
    wedgelight_processing::ps::PsError,
    wedgelight_processing::maps::MapError,
    wedgelight_processing::capture::CaptureFolderError,
    wedgelight_processing::dome::DomeError,
    wedgelight_formats::pyramid::PyramidError
);

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn a_message_becomes_one_sentence() {
        let e = Error::new("frame 3 cannot be read:\nit is truncated");
        assert_eq!(e.to_string(), "frame 3 cannot be read: it is truncated.");
        assert_eq!(Error::options("done!").to_string(), "done!");
        assert!(Error::options("x").is_options() && !Error::new("x").is_options());
    }

    #[test]
    fn a_setting_is_spelled_by_the_front_end_and_in_words_otherwise() {
        let e = Error::new(sentence!(
            "no room; point ",
            Setting::ScratchDir,
            " at a disk with room"
        ));
        assert_eq!(
            e.to_string(),
            "no room; point the scratch folder at a disk with room."
        );
        let cli = e.render(&|s| match s {
            Setting::ScratchDir => "--scratch-dir".to_owned(),
            other => other.words().to_owned(),
        });
        assert_eq!(cli, "no room; point --scratch-dir at a disk with room.");
        assert_eq!(e.settings(), vec![Setting::ScratchDir]);
    }
}
