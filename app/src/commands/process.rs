//! `wedgelight process INPUT --out DIR`: images and lights to normal and
//! albedo maps. Parses the flags; the work is [`wedgelight_core::pipeline`].

use std::path::PathBuf;

use wedgelight_core::pipeline::{
    self, CalibrationSource, DepthSolver, MeshRequest, Options, Outcome, ProcessOptions,
    PtmRequest, Solver,
};
use wedgelight_processing::ptm::PtmFormat;

use crate::CliError;

/// The arguments of `process` (clap reads them straight into this struct).
#[derive(Debug, Clone, Default, clap::Args)]
pub struct ProcessArgs {
    /// A capture folder (its manifest.json), a .lp light file, or a folder holding exactly one.
    pub input: PathBuf,
    /// Output folder.
    #[arg(long)]
    pub out: PathBuf,
    #[command(flatten)]
    pub flags: ProcessFlags,
}

/// The flags of `process` besides INPUT and `--out`, which `batch` takes
/// too. They say what the core's [`ProcessOptions`] holds, which is what a
/// batch plan records: [`ProcessFlags::to_process`] converts, refusing
/// what makes no sense together.
#[derive(Debug, Clone, Default, PartialEq, clap::Args)]
pub struct ProcessFlags {
    /// White-sheet folder (same lights, its own .lp) to calibrate from.
    #[arg(long)]
    pub white: Option<PathBuf>,
    /// A calibration file written by an earlier run (calibration.json).
    #[arg(long)]
    pub calibration: Option<PathBuf>,
    /// Light intensities: N lines `r g b`, in the order of the lights.
    #[arg(long = "light-intensities")]
    pub light_intensities: Option<PathBuf>,
    /// Mask image, non-zero = inside; only those pixels are solved.
    #[arg(long)]
    pub mask: Option<PathBuf>,
    /// Solver id: ps-robust (default) or ps-l2.
    #[arg(long)]
    pub solver: Option<String>,
    /// Dome model to record in a white-sheet calibration.
    #[arg(long = "dome-model", requires = "white")]
    pub dome_model: Option<String>,
    /// Calibrate light intensities only, without the spatial fall-off field.
    #[arg(long = "no-falloff", requires = "white")]
    pub no_falloff: bool,
    /// Iterate ps-robust to a tight convergence: about 30 % slower, a little more accurate.
    #[arg(long)]
    pub precise: bool,
    /// Also fit a Polynomial Texture Map: writes tablet.ptm and normals_ptm.exr.
    #[arg(long)]
    pub ptm: bool,
    /// The PTM's layout: lrgb (default) or rgb.
    #[arg(long = "ptm-format", value_parser = parse_ptm_format, default_value = "lrgb")]
    pub ptm_format: wedgelight_processing::ptm::PtmFormat,
    /// Write the PTM as JPEG_LRGB at this quality (1 to 100; the width must be a multiple of 8).
    #[arg(long = "ptm-jpeg", value_parser = clap::value_parser!(u8).range(1..=100))]
    pub ptm_jpeg: Option<u8>,
    /// With --ptm-jpeg: HP PTMfitter's full form, where a1, a5, red and blue
    /// are coded as differences from reference planes in HP's decode order.
    #[arg(long = "ptm-references")]
    pub ptm_references: bool,
    /// Also fit a hemispherical-harmonics RTI: writes tablet.rti (RTIBuilder's HSH format).
    #[arg(long)]
    pub rti: bool,
    /// Integrate the normals: writes depth.exr (height toward the camera).
    #[arg(long)]
    pub depth: bool,
    /// auto (masked with --mask, else poisson), poisson (whole rectangle, DCT) or masked.
    #[arg(long = "depth-solver", default_value = "auto", value_parser = parse_depth_solver)]
    pub depth_solver: DepthSolver,
    /// Pixel size on the tablet: heights and meshes in millimetres (default: pixels;
    /// a capture folder's `--set mm-per-pixel=X` is used when given).
    #[arg(long = "mm-per-pixel")]
    pub mm_per_pixel: Option<f64>,
    /// Write the surface as a mesh: mesh.ply (binary, normals and albedo colours).
    #[arg(long)]
    pub mesh: bool,
    /// Also write mesh.obj.
    #[arg(long, requires = "mesh")]
    pub obj: bool,
    /// One mesh vertex every N pixels (default 1, or more to stay within 4 million vertices).
    #[arg(long = "mesh-step", requires = "mesh", value_parser = clap::value_parser!(u32).range(1..=64))]
    pub mesh_step: Option<u32>,
    /// The most memory to use, such as 512M or 4G (default: half the RAM, at most 3 GiB).
    /// Stacks larger than a share of it are processed in bands of rows.
    #[arg(long = "memory-limit", value_parser = parse_size)]
    pub memory_limit: Option<u64>,
    /// How the images' samples relate to light: auto (each image's ICC profile,
    /// PNG sRGB/gAMA chunk or EXIF colour space; else sRGB for 8-bit and
    /// linear for 16-bit and float), linear, srgb or gamma:G. Applies to the
    /// white sheet too.
    #[arg(long = "input-transfer", default_value = "auto", value_parser = parse_transfer)]
    pub input_transfer: wedgelight_processing::transfer::TransferRequest,
    /// Camera RAW frames binned 2x2 to half resolution instead of demosaiced
    /// (four times fewer pixels, and often enough).
    #[arg(long = "raw-half")]
    pub raw_half: bool,
    /// A dome geometry file (Relight's `.dome` JSON) placing each LED: the
    /// lights are then modelled as near point sources (a capture folder
    /// whose manifest records its dome's geometry needs no flag).
    #[arg(long = "dome-geometry")]
    pub dome_geometry: Option<PathBuf>,
    /// Folder for the band store of a large stack (default: the output folder).
    #[arg(long = "scratch-dir")]
    pub scratch_dir: Option<PathBuf>,
    /// The most scratch on disk for a stack larger than memory, such as 0 or
    /// 10G (default 4G): above it, PNG frames are read a band of rows at a
    /// time from every file at once, with no scratch store.
    #[arg(long = "scratch-limit", value_parser = parse_scratch_size)]
    pub scratch_limit: Option<u64>,
    /// No progress bar.
    #[arg(long, short)]
    pub quiet: bool,
    /// Replace files in the output folder that are named like outputs but
    /// were not written by Wedgelight (never an input of the run).
    #[arg(long)]
    pub force: bool,
    #[command(flatten)]
    pub plugins: crate::cli::PluginArgs,
}

impl ProcessArgs {
    /// The pipeline's options for these arguments.
    pub fn to_options(&self) -> Result<Options, CliError> {
        Ok(Options::new(
            &self.input,
            &self.out,
            self.flags.to_process()?,
        ))
    }
}

impl ProcessFlags {
    /// The core's options for these flags; flags that need each other, or
    /// exclude each other, are a usage error naming them.
    pub fn to_process(&self) -> Result<ProcessOptions, CliError> {
        let sources = [
            self.white
                .clone()
                .map(|folder| CalibrationSource::WhiteSheet {
                    folder,
                    falloff: !self.no_falloff,
                    dome_model: self.dome_model.clone(),
                }),
            self.calibration.clone().map(CalibrationSource::File),
            self.light_intensities
                .clone()
                .map(CalibrationSource::Intensities),
        ];
        let mut given = sources.into_iter().flatten();
        let calibration = given.next();
        if given.next().is_some() {
            return Err(CliError::usage(
                "--white, --calibration and --light-intensities each give the light calibration; use only one",
            ));
        }
        let ptm =
            match (
                self.ptm,
                self.ptm_format,
                self.ptm_jpeg,
                self.ptm_references,
            ) {
                (_, _, None, true) => return Err(CliError::usage(
                    "--ptm-references lays out a JPEG_LRGB PTM: it needs --ptm and --ptm-jpeg Q",
                )),
                (false, _, Some(_), _) | (_, PtmFormat::Rgb, Some(_), _) => {
                    return Err(CliError::usage(
                        "--ptm-jpeg writes a JPEG_LRGB PTM: it needs --ptm and the lrgb format",
                    ))
                }
                (false, _, None, false) => None,
                (true, _, Some(quality), references) => Some(PtmRequest::JpegLrgb {
                    quality,
                    references,
                }),
                (true, PtmFormat::Lrgb, None, false) => Some(PtmRequest::Lrgb),
                (true, PtmFormat::Rgb, None, false) => Some(PtmRequest::Rgb),
            };
        Ok(ProcessOptions {
            calibration,
            mask: self.mask.clone(),
            solver: self.solver.clone().map(Solver::from).unwrap_or_default(),
            precise: self.precise,
            ptm,
            rti: self.rti,
            depth: self.depth,
            depth_solver: self.depth_solver,
            mesh: self.mesh.then_some(MeshRequest {
                obj: self.obj,
                step: self.mesh_step,
            }),
            mm_per_pixel: self.mm_per_pixel,
            memory_limit_bytes: self.memory_limit,
            scratch_dir: self.scratch_dir.clone(),
            scratch_limit_bytes: self.scratch_limit,
            input_transfer: self.input_transfer,
            dome_geometry: self.dome_geometry.clone(),
            raw_half: self.raw_half,
            plugins: self.plugins.dirs(),
            force: self.force,
        })
    }
}

/// Runs `process` with these flags.
pub fn run(args: &ProcessArgs) -> Result<Outcome, CliError> {
    let bar = std::sync::Arc::new(crate::term::Bar::new(args.flags.quiet));
    let mut opts = args.to_options()?;
    opts.progress = Some(bar.clone());
    let outcome = pipeline::run(&opts);
    bar.finish();
    Ok(outcome?)
}

fn parse_transfer(s: &str) -> Result<wedgelight_processing::transfer::TransferRequest, String> {
    s.parse()
        .map_err(|e: wedgelight_processing::transfer::TransferError| e.to_string())
}

fn parse_depth_solver(s: &str) -> Result<DepthSolver, String> {
    match s {
        "auto" => Ok(DepthSolver::Auto),
        "poisson" => Ok(DepthSolver::Poisson),
        "masked" => Ok(DepthSolver::Masked),
        _ => Err(format!("{s:?} is not auto, poisson or masked")),
    }
}

fn parse_ptm_format(s: &str) -> Result<wedgelight_processing::ptm::PtmFormat, String> {
    match s.to_ascii_lowercase().as_str() {
        "lrgb" => Ok(wedgelight_processing::ptm::PtmFormat::Lrgb),
        "rgb" => Ok(wedgelight_processing::ptm::PtmFormat::Rgb),
        _ => Err(format!("{s:?} is not lrgb or rgb")),
    }
}

/// A size in bytes: `123`, `512K`, `600M`, `4G`, `1.5GiB` (powers of 1024).
/// [`parse_size`], where 0 means none.
fn parse_scratch_size(s: &str) -> Result<u64, String> {
    if s.trim() == "0" {
        Ok(0)
    } else {
        parse_size(s)
    }
}

pub fn parse_size(s: &str) -> Result<u64, String> {
    let t = s.trim();
    let split = t
        .find(|c: char| !(c.is_ascii_digit() || c == '.'))
        .unwrap_or(t.len());
    let (num, unit) = t.split_at(split);
    let value: f64 = num
        .parse()
        .map_err(|_| format!("{s:?} is not a size such as 512M or 4G"))?;
    let mult: u64 = match unit.trim().to_ascii_lowercase().as_str() {
        "" | "b" => 1,
        "k" | "kb" | "kib" => 1 << 10,
        "m" | "mb" | "mib" => 1 << 20,
        "g" | "gb" | "gib" => 1 << 30,
        "t" | "tb" | "tib" => 1 << 40,
        other => {
            return Err(format!(
                "{s:?} has an unknown unit {other:?}; use K, M, G or T"
            ))
        }
    };
    let bytes = value * mult as f64;
    if !(1.0..1.0e18).contains(&bytes) {
        return Err(format!("{s:?} is not a usable size"));
    }
    Ok(bytes as u64)
}

#[cfg(test)]
mod tests {
    use super::parse_size;

    #[test]
    fn sizes_parse_with_binary_units() {
        assert_eq!(parse_size("123"), Ok(123));
        assert_eq!(parse_size("512K"), Ok(512 << 10));
        assert_eq!(parse_size("600M"), Ok(600 << 20));
        assert_eq!(parse_size("4GiB"), Ok(4 << 30));
        assert_eq!(parse_size("1.5g"), Ok(3 << 29));
        for bad in ["", "M", "4X", "-1", "0", "1e99G"] {
            assert!(parse_size(bad).is_err(), "{bad}");
        }
    }
}
