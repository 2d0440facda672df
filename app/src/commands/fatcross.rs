//! `wedgelight fatcross --obverse DIR --reverse DIR [--top ...] --out FILE`:
//! every side of a tablet in one picture, the CDLI's "fatcross", each side
//! relit exactly as `wedgelight relight` renders it. The picture is
//! [`wedgelight_publish::fatcross`]'s.

use std::path::PathBuf;

use wedgelight_formats::fatcross::Side;

use super::relight::ViewArgs;
use crate::cli::PluginArgs;
use crate::CliError;
use wedgelight_publish::fatcross::FatcrossRequest;

#[derive(Debug, Clone, clap::Args)]
pub struct FatcrossArgs {
    /// The obverse's `process` result folder (normals.exr, albedo.exr, report.json).
    #[arg(long)]
    pub obverse: PathBuf,
    /// The reverse's, captured after turning the tablet over its bottom edge.
    #[arg(long, required = true)]
    pub reverse: Option<PathBuf>,
    /// The top edge's, captured long axis horizontal, obverse toward the frame's bottom.
    #[arg(long)]
    pub top: Option<PathBuf>,
    /// The bottom edge's, captured long axis horizontal, obverse toward the frame's top.
    #[arg(long)]
    pub bottom: Option<PathBuf>,
    /// The left edge's, captured long axis horizontal, obverse toward the frame's bottom
    /// (turned 90° counter-clockwise in the picture).
    #[arg(long)]
    pub left: Option<PathBuf>,
    /// The right edge's, captured long axis horizontal, obverse toward the frame's bottom
    /// (turned 90° clockwise in the picture).
    #[arg(long)]
    pub right: Option<PathBuf>,
    /// The picture to write: .png or .tif/.tiff (8-bit sRGB).
    #[arg(long)]
    pub out: PathBuf,
    #[command(flatten)]
    pub view: ViewArgs,
    /// Every side's scale, overriding what their reports and captures record.
    #[arg(long = "mm-per-pixel", value_name = "MM", value_parser = parse_mm)]
    pub mm_per_pixel: Option<f64>,
    /// The text under the picture (default: the capture manifest's museum number).
    #[arg(long = "museum-number", value_name = "TEXT")]
    pub museum_number: Option<String>,
    /// Render on the GPU (wgpu), as `relight --gpu`.
    #[arg(long)]
    pub gpu: bool,
    #[command(flatten)]
    pub plugins: PluginArgs,
}

fn parse_mm(s: &str) -> Result<f64, String> {
    s.trim()
        .parse::<f64>()
        .ok()
        .filter(|v| *v > 0.0 && v.is_finite())
        .ok_or_else(|| format!("{s:?} is not a number of millimetres above 0"))
}

impl FatcrossArgs {
    /// The sides given, in the order they are rendered.
    #[must_use]
    pub fn sides(&self) -> Vec<(Side, PathBuf)> {
        [
            (Side::Obverse, Some(&self.obverse)),
            (Side::Reverse, self.reverse.as_ref()),
            (Side::Top, self.top.as_ref()),
            (Side::Bottom, self.bottom.as_ref()),
            (Side::Left, self.left.as_ref()),
            (Side::Right, self.right.as_ref()),
        ]
        .into_iter()
        .filter_map(|(s, p)| p.map(|p| (s, p.clone())))
        .collect()
    }

    /// The fatcross these flags ask for.
    pub fn request(&self) -> Result<FatcrossRequest, CliError> {
        Ok(FatcrossRequest {
            sides: self.sides(),
            out: self.out.clone(),
            view: self.view.spec()?,
            mm_per_pixel: self.mm_per_pixel,
            museum_number: self.museum_number.clone(),
            gpu: self.gpu,
            plugins: self.plugins.dirs(),
        })
    }
}

/// The command: warnings on stderr; returns the sidecar's path.
pub fn run(args: &FatcrossArgs) -> Result<PathBuf, CliError> {
    let outcome =
        wedgelight_publish::fatcross::make(&args.request()?, &mut |w| eprintln!("warning: {w}"))?;
    let l = &outcome.layout;
    println!(
        "Wrote {} ({}x{} pixels, {} sides, {}); layout in {}.",
        outcome.out.display(),
        l.width,
        l.height,
        l.placements.len(),
        l.mm_per_pixel.map_or_else(
            || "native pixels".to_owned(),
            |mm| format!("{mm} mm per pixel")
        ),
        outcome.sidecar.display()
    );
    Ok(outcome.sidecar)
}
