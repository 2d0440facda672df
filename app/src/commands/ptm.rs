//! `wedgelight ptm info FILE` and `wedgelight ptm render FILE --light u,v --out IMAGE`.

use std::path::{Path, PathBuf};

use image::{ImageBuffer, Rgb};
use wedgelight_formats::ptm_file;
use wedgelight_processing::ptm::PtmFit;

use crate::CliError;

#[derive(Debug, clap::Subcommand)]
pub enum PtmCommand {
    /// The header of a PTM file: format, size, scales, biases.
    Info { file: PathBuf },
    /// Renders a PTM under one light, as RTIViewer does (LRGB: RGB·L/255).
    Render {
        file: PathBuf,
        /// The light's (u, v): its direction's x and y, e.g. -0.5,0.5.
        #[arg(long, value_parser = parse_uv, allow_hyphen_values = true)]
        light: (f32, f32),
        /// Output image (PNG, TIFF or JPEG by its extension), 8-bit.
        #[arg(long)]
        out: PathBuf,
    },
}

fn parse_uv(s: &str) -> Result<(f32, f32), String> {
    let (u, v) = s
        .split_once(',')
        .ok_or_else(|| format!("{s:?} is not u,v (e.g. -0.5,0.5)"))?;
    let p = |t: &str| t.trim().parse::<f32>().ok().filter(|x| x.is_finite());
    match (p(u), p(v)) {
        (Some(u), Some(v)) if u * u + v * v <= 1.0 + 1e-6 => Ok((u, v)),
        (Some(_), Some(_)) => Err(format!(
            "{s:?} lies outside the unit disc: u² + v² must be at most 1"
        )),
        _ => Err(format!("{s:?} is not two numbers u,v")),
    }
}

/// The image a PTM gives under light (u, v), 8-bit, rows top to bottom.
#[must_use]
pub fn render(fit: &PtmFit, u: f32, v: f32) -> ImageBuffer<Rgb<u8>, Vec<u8>> {
    let (w, h) = (fit.width as u32, fit.height as u32);
    ImageBuffer::from_fn(w, h, |x, y| {
        let p = (y * w + x) as usize;
        // RTIViewer evaluates with integer coefficients; ours are integers already.
        Rgb(fit
            .render_pixel(p, u, v)
            .map(|c| c.round().clamp(0.0, 255.0) as u8))
    })
}

pub fn run(cmd: &PtmCommand) -> Result<(), CliError> {
    match cmd {
        PtmCommand::Info { file } => {
            let data = ptm_file::read_bytes(file).map_err(|e| CliError::new(e.to_string()))?;
            let (h, _) =
                ptm_file::parse_header(&data, file).map_err(|e| CliError::new(e.to_string()))?;
            // Check the payload too, so `info` says whether the file is whole.
            let whole = ptm_file::decode(&data, file)
                .map(|_| ())
                .map_err(|e| e.to_string());
            println!("{}", file.display());
            println!("  format:  {}", h.format.name());
            println!("  size:    {} x {}", h.width, h.height);
            println!("  scales:  {:?}", h.scales);
            println!("  biases:  {:?}", h.biases);
            if let Some(q) = h.jpeg_quality {
                println!("  JPEG quality: {q}");
            }
            println!("  payload: {} bytes", h.payload_bytes);
            match whole {
                Ok(()) => println!("  payload decodes: yes"),
                Err(e) => return Err(CliError::new(e)),
            }
            Ok(())
        }
        PtmCommand::Render { file, light, out } => {
            let (_, fit) = ptm_file::read(file).map_err(|e| CliError::new(e.to_string()))?;
            let img = render(&fit, light.0, light.1);
            let input = wedgelight_core::outputs::InputFile {
                path: file.clone(),
                what: "the PTM rendered".into(),
            };
            wedgelight_core::outputs::write_named(out, &[input], |p| save(p, &img))?;
            println!(
                "Rendered {} under light ({}, {}) into {}.",
                file.display(),
                light.0,
                light.1,
                out.display()
            );
            Ok(())
        }
    }
}

fn save(out: &Path, img: &ImageBuffer<Rgb<u8>, Vec<u8>>) -> Result<(), CliError> {
    wedgelight_processing::maps::save_image(out, img).map_err(|e| CliError::new(e.to_string()))
}
