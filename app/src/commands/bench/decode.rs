//! PNG decoding speed: the `image` crate against the `png` crate into a
//! reused buffer, on the data set's frames.

use std::path::PathBuf;
use std::time::Instant;

use super::dataset::ensure_dataset;
use super::{cpu_model, BenchArgs};
use crate::CliError;

/// Decoders side by side on the bench set's first `frames` PNGs, one
/// thread, each frame decoded once per decoder: the `image` crate (what
/// `process` uses) and the `png` crate called directly into a reused
/// buffer (no per-frame allocation or zeroing).
pub fn decoders(args: &BenchArgs, frames: usize) -> Result<(), CliError> {
    ensure_dataset(args)?;
    let lp =
        wedgelight_processing::lp::LightFile::read(&args.dir.join("capture").join("capture.lp"))?;
    let paths: Vec<PathBuf> = lp.images().into_iter().take(frames.max(1)).collect();
    let bytes: Vec<Vec<u8>> = paths
        .iter()
        .map(|p| std::fs::read(p).map_err(|e| CliError::new(format!("{}: {e}", p.display()))))
        .collect::<Result<_, _>>()?;
    let t = Instant::now();
    for b in &bytes {
        let img = image::load_from_memory_with_format(b, image::ImageFormat::Png)
            .map_err(|e| CliError::new(e.to_string()))?;
        std::hint::black_box(&img);
    }
    let image_s = t.elapsed().as_secs_f64() / bytes.len() as f64;
    let mut buf = Vec::new();
    let t = Instant::now();
    for b in &bytes {
        let mut decoder = png::Decoder::new(std::io::Cursor::new(b.as_slice()));
        decoder.set_transformations(png::Transformations::EXPAND);
        let mut reader = decoder
            .read_info()
            .map_err(|e| CliError::new(e.to_string()))?;
        buf.resize(reader.output_buffer_size().unwrap_or(0), 0);
        reader
            .next_frame(&mut buf)
            .map_err(|e| CliError::new(e.to_string()))?;
        std::hint::black_box(&buf);
    }
    let png_s = t.elapsed().as_secs_f64() / bytes.len() as f64;
    let mb = bytes.iter().map(Vec::len).sum::<usize>() as f64 / bytes.len() as f64 / 1e6;
    println!(
        "PNG decoding, {} frames of {}x{} ({mb:.1} MB each on disk), one thread ({}):",
        bytes.len(),
        args.width,
        args.height,
        cpu_model()
    );
    println!(
        "  image crate (process's path):      {:.1} ms a frame",
        image_s * 1000.0
    );
    println!(
        "  png crate, reused output buffer:   {:.1} ms a frame",
        png_s * 1000.0
    );
    Ok(())
}
