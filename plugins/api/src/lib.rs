//! The Wedgelight plugin system: a versioned C ABI ([`abi`], the only file
//! with unsafe code), a safe trait per plugin kind with an export macro for
//! plugin authors, and the host's loader ([`PluginHost`]).
//!
//! A plugin author implements one of [`Solver`], [`PtmFitter`], [`Filter`]
//! or [`AnnotationStore`] and exports it:
//!
//! ```ignore
//! use wedgelight_plugin_api::{export_plugins, Context, Filter, FilterRequest, PluginError};
//!
//! struct Invert;
//! impl Filter for Invert {
//!     fn apply(&self, req: &FilterRequest<'_>, _: &Context<'_>, rgb: &mut [f32]) -> Result<String, PluginError> {
//!         for (o, a) in rgb.iter_mut().zip(req.albedo) { *o = 1.0 - a; }
//!         Ok(String::new())
//!     }
//! }
//! export_plugins! { filter "invert", "Inverts the albedo" => Invert }
//! ```
//!
//! See `plugins/README.md` for building and installing one.

pub mod abi;
mod host;
pub mod store;

pub use abi::{in_process, CallError, CancelFn, ProgressFn, Status};
pub use host::{LoadedPlugin, Origin, PluginHost, Refusal};

/// Version of the plugin ABI this host speaks; bumped on any layout change.
pub const ABI_VERSION: u32 = 1;

/// Version of the JSON documents that cross the boundary (options, stats,
/// records); each carries it as `"version"`.
pub const JSON_VERSION: u32 = 1;

/// Plugin ids of the workspace's photometric-stereo solvers.
pub const BUILTIN_SOLVERS: [&str; 2] = ["ps-robust", "ps-l2"];

/// What a plugin does.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash)]
#[repr(u32)]
pub enum Kind {
    Solver = 1,
    PtmFitter = 2,
    Filter = 3,
    AnnotationStore = 4,
}

impl Kind {
    #[must_use]
    pub fn from_raw(v: u32) -> Option<Self> {
        match v {
            1 => Some(Self::Solver),
            2 => Some(Self::PtmFitter),
            3 => Some(Self::Filter),
            4 => Some(Self::AnnotationStore),
            _ => None,
        }
    }

    #[must_use]
    pub fn name(self) -> &'static str {
        match self {
            Self::Solver => "solver",
            Self::PtmFitter => "ptm-fitter",
            Self::Filter => "filter",
            Self::AnnotationStore => "annotation-store",
        }
    }
}

/// Borrowed samples of a tiled stack.
#[derive(Debug, Clone, Copy)]
pub enum Samples<'a> {
    U8(&'a [u8]),
    U16(&'a [u16]),
    F32(&'a [f32]),
}

/// An image stack in `processing`'s tiled layout: tiles of `tile_pixels`
/// pixels, `[pixel][light][channel]` inside each.
#[derive(Debug, Clone, Copy)]
pub struct StackRef<'a> {
    pub width: usize,
    pub height: usize,
    pub channels: usize,
    pub lights: usize,
    pub tile_pixels: usize,
    pub samples: Samples<'a>,
    pub saturation_level: f32,
}

/// What a solver is given.
#[derive(Debug, Clone, Copy)]
pub struct SolveRequest<'a> {
    pub stack: StackRef<'a>,
    /// `3 * lights` floats: unit directions, image frame.
    pub directions: &'a [f32],
    /// One byte per pixel, non-zero = solve.
    pub mask: Option<&'a [u8]>,
    /// A `processing` light calibration as JSON.
    pub calibration_json: Option<&'a str>,
    /// `{"version":1, ...}` solver options.
    pub options_json: &'a str,
}

/// Where a solver writes, one entry per pixel (host-allocated).
#[derive(Debug)]
pub struct SolveBuffers<'a> {
    pub normals: &'a mut [f32],
    pub albedo: &'a mut [f32],
    pub inliers: &'a mut [u16],
    pub residual: &'a mut [f32],
}

/// What a PTM fitter is given.
#[derive(Debug, Clone, Copy)]
pub struct FitRequest<'a> {
    pub stack: StackRef<'a>,
    pub directions: &'a [f32],
    pub options_json: &'a str,
}

/// What a filter is given: normal and albedo maps (`3 * pixels` each).
#[derive(Debug, Clone, Copy)]
pub struct FilterRequest<'a> {
    pub width: usize,
    pub height: usize,
    pub normals: &'a [f32],
    pub albedo: &'a [f32],
    pub params_json: &'a str,
}

/// The host, as a plugin sees it during a call: progress and cancel.
/// It may be used from any thread of the plugin.
pub struct Context<'a> {
    pub(crate) inner: &'a abi::PluginCtx<'a>,
}

impl std::fmt::Debug for Context<'_> {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.write_str("Context")
    }
}

impl Context<'_> {
    /// Reports `done` of `total` units of `stage`.
    pub fn progress(&self, stage: &str, done: u64, total: u64) {
        self.inner.progress(stage, done, total);
    }

    /// Whether the host wants the call to stop; return [`PluginError::cancelled`] then.
    #[must_use]
    pub fn is_cancelled(&self) -> bool {
        self.inner.cancelled()
    }
}

/// A plugin's failure: a status and one sentence.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct PluginError {
    pub status: Status,
    pub message: String,
}

impl PluginError {
    pub fn failed(message: impl Into<String>) -> Self {
        Self {
            status: Status::Failed,
            message: message.into(),
        }
    }

    pub fn bad_input(message: impl Into<String>) -> Self {
        Self {
            status: Status::BadInput,
            message: message.into(),
        }
    }

    #[must_use]
    pub fn cancelled() -> Self {
        Self {
            status: Status::Cancelled,
            message: "cancelled".into(),
        }
    }
}

impl std::fmt::Display for PluginError {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.write_str(&self.message)
    }
}

impl std::error::Error for PluginError {}

/// A photometric-stereo solver. Returns its statistics as JSON.
pub trait Solver: Send + Sync + 'static {
    fn solve(
        &self,
        req: &SolveRequest<'_>,
        ctx: &Context<'_>,
        out: &mut SolveBuffers<'_>,
    ) -> Result<String, PluginError>;
}

/// A PTM fitter: per-pixel biquadratic coefficients (6 per pixel for LRGB
/// luminance, plus `rgb`; 18 per pixel for RGB). Returns metadata as JSON.
pub trait PtmFitter: Send + Sync + 'static {
    fn fit(
        &self,
        req: &FitRequest<'_>,
        ctx: &Context<'_>,
        coefficients: &mut [f32],
        rgb: &mut [f32],
    ) -> Result<String, PluginError>;
}

/// An image filter: normal and albedo maps in, linear RGB out.
pub trait Filter: Send + Sync + 'static {
    fn apply(
        &self,
        req: &FilterRequest<'_>,
        ctx: &Context<'_>,
        rgb: &mut [f32],
    ) -> Result<String, PluginError>;
}

/// An annotation store: JSON requests in, JSON responses out.
pub trait AnnotationStore: Send + Sync + 'static {
    fn handle(&self, request_json: &str, ctx: &Context<'_>) -> Result<String, PluginError>;
}

/// A plugin as registered by [`export_plugins!`].
#[doc(hidden)]
pub enum Registered {
    Solver {
        id: &'static str,
        version: &'static str,
        description: &'static str,
        plugin: Box<dyn Solver>,
    },
    PtmFitter {
        id: &'static str,
        version: &'static str,
        description: &'static str,
        plugin: Box<dyn PtmFitter>,
    },
    Filter {
        id: &'static str,
        version: &'static str,
        description: &'static str,
        plugin: Box<dyn Filter>,
    },
    AnnotationStore {
        id: &'static str,
        version: &'static str,
        description: &'static str,
        plugin: Box<dyn AnnotationStore>,
    },
}

impl Registered {
    pub fn solver(
        id: &'static str,
        version: &'static str,
        description: &'static str,
        p: impl Solver,
    ) -> Self {
        Self::Solver {
            id,
            version,
            description,
            plugin: Box::new(p),
        }
    }
    pub fn ptm_fitter(
        id: &'static str,
        version: &'static str,
        description: &'static str,
        p: impl PtmFitter,
    ) -> Self {
        Self::PtmFitter {
            id,
            version,
            description,
            plugin: Box::new(p),
        }
    }
    pub fn filter(
        id: &'static str,
        version: &'static str,
        description: &'static str,
        p: impl Filter,
    ) -> Self {
        Self::Filter {
            id,
            version,
            description,
            plugin: Box::new(p),
        }
    }
    pub fn annotation_store(
        id: &'static str,
        version: &'static str,
        description: &'static str,
        p: impl AnnotationStore,
    ) -> Self {
        Self::AnnotationStore {
            id,
            version,
            description,
            plugin: Box::new(p),
        }
    }

    #[must_use]
    pub fn kind(&self) -> Kind {
        match self {
            Self::Solver { .. } => Kind::Solver,
            Self::PtmFitter { .. } => Kind::PtmFitter,
            Self::Filter { .. } => Kind::Filter,
            Self::AnnotationStore { .. } => Kind::AnnotationStore,
        }
    }

    #[must_use]
    pub fn id(&self) -> &'static str {
        match self {
            Self::Solver { id, .. }
            | Self::PtmFitter { id, .. }
            | Self::Filter { id, .. }
            | Self::AnnotationStore { id, .. } => id,
        }
    }

    #[must_use]
    pub fn version(&self) -> &'static str {
        match self {
            Self::Solver { version, .. }
            | Self::PtmFitter { version, .. }
            | Self::Filter { version, .. }
            | Self::AnnotationStore { version, .. } => version,
        }
    }

    #[must_use]
    pub fn description(&self) -> &'static str {
        match self {
            Self::Solver { description, .. }
            | Self::PtmFitter { description, .. }
            | Self::Filter { description, .. }
            | Self::AnnotationStore { description, .. } => description,
        }
    }
}

impl std::fmt::Debug for Registered {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        write!(f, "{} {}", self.kind().name(), self.id())
    }
}
