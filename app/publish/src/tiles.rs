//! The Deep Zoom pyramids of a side: the albedo as it is in `albedo.png`,
//! and the normals packed for the web viewer, both read from their PNGs a
//! row at a time.

use std::fs::File;
use std::io::BufReader;
use std::path::{Path, PathBuf};

use rayon::prelude::*;
use wedgelight_formats::pyramid::{PyramidBuilder, PyramidGeometry, Reduce, Tile};
use wedgelight_processing::maps;

use wedgelight_core::Error;

/// Tile edge in pixels, and the overlap each tile has with its neighbours:
/// one pixel, so that the viewer can filter and take the curvature's
/// neighbours across tile edges.
pub const TILE_SIZE: usize = 256;
pub const OVERLAP: usize = 1;

/// Normals are packed into 8-bit RGB tiles with 12 bits for each of x and y
/// (z follows, toward the viewer): R and G hold the high 8 bits of x and
/// y, B their low 4 bits each. Code 0 is "no normal". 12 bits steps the
/// normal by 0.03°, far below what an 8-bit view can show; 8 bits a
/// component would band under raking light.
pub const NORMAL_CODES: u32 = 4095;

#[must_use]
pub fn pack_normal(n: Option<[f32; 3]>) -> [u8; 3] {
    let Some(n) = n else { return [0, 0, 0] };
    let code = |v: f32| -> u32 {
        let t = ((v.clamp(-1.0, 1.0) + 1.0) * 0.5 * (NORMAL_CODES - 1) as f32).round() as u32;
        t + 1
    };
    let (qx, qy) = (code(n[0]), code(n[1]));
    [
        (qx >> 4) as u8,
        (qy >> 4) as u8,
        (((qx & 15) << 4) | (qy & 15)) as u8,
    ]
}

/// The viewer's decoding of [`pack_normal`] (viewer.js does the same).
#[must_use]
pub fn unpack_normal(px: [u8; 3]) -> Option<[f32; 3]> {
    let qx = u32::from(px[0]) * 16 + u32::from(px[2] >> 4);
    let qy = u32::from(px[1]) * 16 + u32::from(px[2] & 15);
    if qx == 0 {
        return None;
    }
    let v = |q: u32| (q - 1) as f32 / (NORMAL_CODES - 1) as f32 * 2.0 - 1.0;
    let (x, y) = (v(qx), v(qy));
    Some([x, y, (1.0 - x * x - y * y).max(0.0).sqrt()])
}

/// 8-bit sRGB to linear, exactly as [`maps::srgb8`] inverts.
fn srgb_table() -> [f32; 256] {
    let mut t = [0.0f32; 256];
    for (i, v) in t.iter_mut().enumerate() {
        let c = i as f32 / 255.0;
        *v = if c <= 0.040_45 {
            c / 12.92
        } else {
            ((c + 0.055) / 1.055).powf(2.4)
        };
    }
    t
}

/// A PNG read one row at a time, as 8-bit or 16-bit samples.
struct RowReader {
    reader: png::Reader<BufReader<File>>,
    path: PathBuf,
    width: usize,
    height: usize,
    channels: usize,
    sixteen: bool,
}

impl RowReader {
    fn open(path: &Path) -> Result<Self, Error> {
        let bad = |e: &dyn std::fmt::Display| {
            Error::new(format!("{} cannot be read: {e}", path.display()))
        };
        let file = File::open(path).map_err(|e| bad(&e))?;
        let mut decoder = png::Decoder::new(BufReader::new(file));
        // Palettes and low bit depths become 8-bit samples; 16 bits stay.
        decoder.set_transformations(png::Transformations::EXPAND);
        let reader = decoder.read_info().map_err(|e| bad(&e))?;
        let info = reader.info();
        if info.interlaced {
            return Err(Error::new(format!(
                "{} is an interlaced PNG; save it without interlacing",
                path.display()
            )));
        }
        let (width, height) = (info.width as usize, info.height as usize);
        let (color, depth) = reader.output_color_type();
        let channels = color.samples();
        Ok(Self {
            reader,
            path: path.to_path_buf(),
            width,
            height,
            channels,
            sixteen: depth == png::BitDepth::Sixteen,
        })
    }

    /// The next row's first three samples per pixel (grey repeated), full scale 65535.
    fn next_rgb16(&mut self) -> Result<Vec<[u16; 3]>, Error> {
        let path = self.path.clone();
        let row = self
            .reader
            .next_row()
            .map_err(|e| Error::new(format!("{} cannot be read: {e}", path.display())))?
            .ok_or_else(|| Error::new(format!("{} ends early: it is truncated", path.display())))?;
        let data = row.data();
        let (c, sixteen) = (self.channels, self.sixteen);
        let sample = |i: usize| -> u16 {
            if sixteen {
                u16::from_be_bytes([data[2 * i], data[2 * i + 1]])
            } else {
                u16::from(data[i]) * 257
            }
        };
        Ok((0..self.width)
            .map(|x| {
                let base = x * c;
                if c >= 3 {
                    [sample(base), sample(base + 1), sample(base + 2)]
                } else {
                    let g = sample(base);
                    [g, g, g]
                }
            })
            .collect())
    }
}

/// Linear albedo, carried so that level `max` gives back the PNG's bytes.
#[derive(Debug, Clone, Copy)]
struct Albedo([f32; 3]);

impl Reduce for Albedo {
    fn reduce(block: &[Self]) -> Self {
        let v: Vec<[f32; 3]> = block.iter().map(|a| a.0).collect();
        Self(<[f32; 3]>::reduce(&v))
    }
}

/// What tiling a side's maps found on the way.
#[derive(Debug, Clone, Copy)]
pub struct Tiled {
    pub width: usize,
    pub height: usize,
    pub levels: usize,
    pub tiles: usize,
    pub bytes: u64,
    /// The 98th percentile of |mean curvature| (1/pixel), as
    /// `relight::curvature_map` finds it, to within 0.4 %.
    pub curvature_scale: f32,
}

fn encode_png(width: usize, height: usize, rgb: &[u8]) -> Result<Vec<u8>, String> {
    let mut out = Vec::new();
    let enc = image::codecs::png::PngEncoder::new_with_quality(
        &mut out,
        image::codecs::png::CompressionType::Default,
        image::codecs::png::FilterType::Adaptive,
    );
    image::ImageEncoder::write_image(
        enc,
        rgb,
        width as u32,
        height as u32,
        image::ExtendedColorType::Rgb8,
    )
    .map_err(|e| e.to_string())?;
    Ok(out)
}

/// Writes one row of tiles (in parallel) under `files_dir/LEVEL/COL_ROW.png`.
fn write_tiles<P: Sync>(
    files_dir: &Path,
    tiles: &[Tile<P>],
    to_rgb: &(dyn Fn(&P) -> [u8; 3] + Sync),
) -> Result<u64, Error> {
    tiles
        .par_iter()
        .map(|t| {
            let r = t.rect;
            let rgb: Vec<u8> = t.pixels.iter().flat_map(to_rgb).collect();
            let dir = files_dir.join(r.level.to_string());
            let path = dir.join(format!("{}_{}.png", r.col, r.row));
            let bytes = encode_png(r.width(), r.height(), &rgb)
                .map_err(|e| Error::new(format!("{} cannot be encoded: {e}", path.display())))?;
            std::fs::write(&path, &bytes)
                .map_err(|e| Error::new(format!("{} cannot be written: {e}", path.display())))?;
            Ok(bytes.len() as u64)
        })
        .sum()
}

fn make_level_dirs(files_dir: &Path, g: &PyramidGeometry) -> Result<(), Error> {
    for l in 0..=g.max_level() {
        let d = files_dir.join(l.to_string());
        std::fs::create_dir_all(&d)
            .map_err(|e| Error::new(format!("{} cannot be made: {e}", d.display())))?;
    }
    Ok(())
}

/// Tiles `albedo.png` into `out_dir/NAME.dzi` and `NAME_files/`: the full
/// level holds the PNG's own values, lower levels the mean in linear light.
pub fn tile_albedo(png_path: &Path, out_dir: &Path, name: &str) -> Result<Tiled, Error> {
    let mut rows = RowReader::open(png_path)?;
    let g = PyramidGeometry::new(rows.width, rows.height, TILE_SIZE, OVERLAP)
        .map_err(|e| Error::new(format!("{}: {e}", png_path.display())))?;
    let files = out_dir.join(format!("{name}_files"));
    make_level_dirs(&files, &g)?;
    let table = srgb_table();
    let to_rgb = |a: &Albedo| a.0.map(maps::srgb8);
    let mut builder = PyramidBuilder::<Albedo>::new(g);
    let (mut tiles, mut bytes) = (0usize, 0u64);
    for _ in 0..rows.height {
        let row: Vec<Albedo> = rows
            .next_rgb16()?
            .into_iter()
            .map(|p| Albedo(p.map(|v| table[(usize::from(v) + 128) / 257])))
            .collect();
        builder.push_row(row, &mut |ts: Vec<Tile<Albedo>>| -> Result<(), Error> {
            tiles += ts.len();
            bytes += write_tiles(&files, &ts, &to_rgb)?;
            Ok(())
        })?;
    }
    builder.finish()?;
    write_dzi(out_dir, name, &g)?;
    Ok(Tiled {
        width: g.width,
        height: g.height,
        levels: g.max_level() + 1,
        tiles,
        bytes,
        curvature_scale: 0.0,
    })
}

fn write_dzi(out_dir: &Path, name: &str, g: &PyramidGeometry) -> Result<(), Error> {
    let path = out_dir.join(format!("{name}.dzi"));
    std::fs::write(&path, g.dzi_xml("png"))
        .map_err(|e| Error::new(format!("{} cannot be written: {e}", path.display())))
}

/// A histogram of |H| over the top 16 bits of its f32 pattern: 0.4 %
/// relative steps, in 512 KB, for a percentile of any image size.
struct MagnitudeHistogram {
    counts: Vec<u64>,
    total: u64,
}

impl MagnitudeHistogram {
    fn new() -> Self {
        Self {
            counts: vec![0; 1 << 16],
            total: 0,
        }
    }

    fn add(&mut self, v: f32) {
        let m = v.abs();
        if m > 0.0 && m.is_finite() {
            self.counts[(m.to_bits() >> 16) as usize] += 1;
            self.total += 1;
        }
    }

    /// The value with `total * 98 / 100` values below it (the bin's middle).
    fn percentile_98(&self) -> f32 {
        if self.total == 0 {
            return 1.0;
        }
        let k = self.total * 98 / 100;
        let mut seen = 0u64;
        for (bin, &c) in self.counts.iter().enumerate() {
            seen += c;
            if seen > k {
                let mid = f32::from_bits(((bin as u32) << 16) | 0x8000);
                return mid.max(1e-6);
            }
        }
        1.0
    }
}

/// Mean curvature of row `y` from rows `y-1`, `y`, `y+1` (clamped at the
/// image's edges), as `relight::mean_curvature` takes it; undefined
/// normals give 0.
fn curvature_row(
    above: &[Option<[f32; 3]>],
    row: &[Option<[f32; 3]>],
    below: &[Option<[f32; 3]>],
    dy_span: f32,
    hist: &mut MagnitudeHistogram,
) {
    let w = row.len();
    for x in 0..w {
        let (x0, x1) = (x.saturating_sub(1), (x + 1).min(w - 1));
        let h = match (row[x1], row[x0], above[x], below[x]) {
            (Some(r), Some(l), Some(a), Some(b)) => {
                let dx = (r[0] - l[0]) / (x1 - x0).max(1) as f32;
                let dy = (a[1] - b[1]) / dy_span;
                0.5 * (dx + dy)
            }
            _ => 0.0,
        };
        hist.add(h);
    }
}

/// Tiles `normals.png` (16-bit, (n + 1) / 2, 0 where undefined) into packed
/// normal tiles, and finds the curvature style's colour scale on the way.
pub fn tile_normals(png_path: &Path, out_dir: &Path, name: &str) -> Result<Tiled, Error> {
    let mut rows = RowReader::open(png_path)?;
    if rows.channels < 3 {
        return Err(Error::new(format!(
            "{} is a grey image, not a normal map (RGB = (n + 1) / 2)",
            png_path.display()
        )));
    }
    let (w, h) = (rows.width, rows.height);
    let g = PyramidGeometry::new(w, h, TILE_SIZE, OVERLAP)
        .map_err(|e| Error::new(format!("{}: {e}", png_path.display())))?;
    let files = out_dir.join(format!("{name}_files"));
    make_level_dirs(&files, &g)?;
    let to_rgb = |n: &Option<[f32; 3]>| pack_normal(*n);
    let mut builder = PyramidBuilder::<Option<[f32; 3]>>::new(g);
    let (mut tiles, mut bytes) = (0usize, 0u64);
    let mut hist = MagnitudeHistogram::new();
    // The last two rows, for the curvature of the row between.
    let mut window: std::collections::VecDeque<Vec<Option<[f32; 3]>>> = Default::default();
    for y in 0..h {
        let row: Vec<Option<[f32; 3]>> = rows
            .next_rgb16()?
            .into_iter()
            .map(maps::normal_from_png16)
            .collect();
        window.push_back(row.clone());
        // Row y-1 now has both neighbours (row 0 uses itself above).
        if y >= 1 {
            let yc = y - 1;
            let (above, centre, below) = if yc == 0 {
                (&window[0], &window[0], &window[1])
            } else {
                (&window[0], &window[1], &window[2])
            };
            let span = if yc == 0 { 1.0 } else { 2.0 };
            curvature_row(above, centre, below, span, &mut hist);
            if window.len() > 2 {
                window.pop_front();
            }
        }
        builder.push_row(
            row,
            &mut |ts: Vec<Tile<Option<[f32; 3]>>>| -> Result<(), Error> {
                tiles += ts.len();
                bytes += write_tiles(&files, &ts, &to_rgb)?;
                Ok(())
            },
        )?;
    }
    // The last row (or the only one) uses itself below.
    let n = window.len();
    if n >= 1 {
        let (above, centre) = if n >= 2 {
            (&window[n - 2], &window[n - 1])
        } else {
            (&window[0], &window[0])
        };
        curvature_row(above, centre, centre, 1.0, &mut hist);
    }
    builder.finish()?;
    write_dzi(out_dir, name, &g)?;
    Ok(Tiled {
        width: w,
        height: h,
        levels: g.max_level() + 1,
        tiles,
        bytes,
        curvature_scale: hist.percentile_98(),
    })
}

#[cfg(test)]
mod tests {
    #![allow(clippy::unwrap_used)]
    use super::*;

    #[test]
    fn srgb_codes_survive_the_linear_round_trip() {
        let t = srgb_table();
        for v in 0..=255u8 {
            assert_eq!(maps::srgb8(t[usize::from(v)]), v);
        }
    }

    #[test]
    fn packed_normals_keep_12_bits() {
        assert_eq!(unpack_normal(pack_normal(None)), None);
        let mut worst = 0.0f32;
        for i in 0..200 {
            let a = i as f32 * 0.031;
            let (s, c) = a.sin_cos();
            let r = (i as f32 / 200.0).min(0.999);
            let n = [r * c, r * s, (1.0 - r * r).sqrt()];
            let m = unpack_normal(pack_normal(Some(n))).unwrap();
            worst = worst.max((m[0] - n[0]).abs()).max((m[1] - n[1]).abs());
        }
        assert!(worst <= 0.5 / 4094.0 * 2.0 + 1e-6, "{worst}");
        // -1 and +1 are codes 1 and 4095, never the reserved 0.
        assert_eq!(pack_normal(Some([-1.0, -1.0, 0.0])), [0, 0, 0x11]);
        assert_eq!(pack_normal(Some([1.0, 1.0, 0.0])), [255, 255, 0xff]);
    }

    #[test]
    fn the_histogram_percentile_is_within_its_bin() {
        let mut h = MagnitudeHistogram::new();
        let vals: Vec<f32> = (1..=1000).map(|i| i as f32 * 1e-3).collect();
        for v in &vals {
            h.add(*v);
            h.add(-0.0);
        }
        let p = h.percentile_98();
        let exact = vals[vals.len() * 98 / 100];
        assert!((p - exact).abs() / exact < 0.005, "{p} vs {exact}");
    }
}
