//! The files Wedgelight writes for outside tools, from the maps and fits of
//! `wedgelight-processing`: PTM 1.2 files as HP's PTMviewer and RTIViewer
//! read them ([`ptm_file`]), Relight's web format for OpenLIME
//! ([`relight_web`]), Deep Zoom pyramids built row by row ([`pyramid`]),
//! meshes as PLY and OBJ ([`mesh`]), and CDLI's fatcross layout
//! ([`fatcross`]). DESIGN.md section 3 and `docs/conventions.md` hold the
//! conventions each format keeps.
//!
//! Pure like `processing`: no hardware, no GUI; every input failure is a
//! `Result`.

pub mod fatcross;
pub mod mesh;
pub mod ptm_file;
pub mod pyramid;
pub mod relight_web;
