//! Pure imaging algorithms of Wedgelight.
//!
//! No hardware, no GUI: image stacks ([`stack`]), light files ([`lp`]),
//! light calibration ([`calibration`]), photometric stereo ([`ps`]), the
//! output maps ([`maps`]) and a simulated clay tablet with exact ground truth
//! ([`sim`]). Every input-dependent failure is a `Result`, never a panic.
//! The files written for outside tools (PTM, Relight's web format, Deep
//! Zoom, meshes, the fatcross) are `wedgelight-formats` (`processing/formats`).
//!
//! Frames follow DESIGN.md section 3: +x right, +y up (toward the image's top
//! row), +z toward the camera; row 0 of an image is its top row.

pub mod bands;
pub mod calibration;
pub mod capture;
pub mod depth;
pub mod dome;
pub mod falloff;
pub mod geometry;
pub mod headers;
pub mod hsh;
pub mod lp;
pub mod maps;
pub mod online;
pub mod progress;
pub mod ps;
pub mod ptm;
pub mod raw;
pub mod relight;
pub mod rows;
pub mod sim;
pub mod small_file;
pub mod stack;
pub mod stats;
pub mod time;
pub mod transfer;

pub use geometry::Vec3;
pub use progress::Progress;
