//! Camera RAW frames: linear sensor data, through rawler (dnglab's decoder).
//!
//! A RAW frame is linear by nature. [`decode`] subtracts the black level,
//! scales by the white level to 16 bits, marks clipped photosites as
//! saturated (full scale, which the solver leaves out), and demosaics:
//! every missing colour the mean of that colour's photosites around it
//! (bilinear on a Bayer sensor, the same rule on X-Trans), or, with
//! `half`, each 2x2 block binned into one RGB pixel. Camera white balance
//! is not applied: the white-sheet calibration measures each LED's colour.
//!
//! [`dng_bytes`] writes a minimal uncompressed Bayer DNG, for the simulator
//! and the tests.

use std::path::Path;

use rayon::prelude::*;

use crate::stack::{DecodeLimits, Decoded, Header, ImageInfo, Planar, SampleDepth, StackError};

/// Bytes a pixel of a RAW frame costs while it is decoded: the decoder's
/// 16-bit samples, our 16-bit mosaic and the 16-bit RGB demosaiced from it.
const RAW_DECODE_BYTES_PER_PX: u64 = 2 + 2 + 6;

std::thread_local! {
    /// Set while rawler decodes on this thread (it turns its own panics
    /// into errors; see [`panic_is_the_decoders`]).
    static IN_DECODER: std::cell::Cell<bool> = const { std::cell::Cell::new(false) };
}

/// Whether a panic at `file` (its location) is one that rawler catches and
/// returns as an error: the RAW file is refused with its own sentence, so a
/// panic hook should stay quiet about it.
#[must_use]
pub fn panic_is_the_decoders(file: &str) -> bool {
    IN_DECODER.with(std::cell::Cell::get) || file.contains("/rawler-")
}

/// What a RAW file claims, from its TIFF structure where it has one (DNG,
/// NEF, CR2, ARW, PEF, ORF, RW2 and most others): the largest image it
/// holds, capped in size and checked against `limits` before rawler, which
/// allocates what the header claims, sees it. A DNG's strips must also hold
/// their claim. Files that are not TIFF (CR3, RAF, CRW) are checked once
/// decoded.
pub(crate) fn header(path: &Path, limits: &DecodeLimits) -> Result<Header, StackError> {
    let open = |e: std::io::Error| StackError::Open(path.to_path_buf(), e.to_string());
    let mut file = std::fs::File::open(path).map_err(open)?;
    let mut head = [0u8; 4];
    let tiff =
        std::io::Read::read_exact(&mut file, &mut head).is_ok() && crate::headers::is_tiff(&head);
    // A TIFF-based RAW whose IFDs cannot be walked is refused: its
    // decoder would trust what it could read of them.
    let images = if tiff {
        crate::headers::tiff_images(&mut file)
            .map_err(|why| StackError::Damaged(path.to_path_buf(), why))?
    } else {
        Vec::new()
    };
    let dng = path
        .extension()
        .is_some_and(|e| e.eq_ignore_ascii_case("dng"));
    let mut largest: Option<&crate::headers::TiffImage> = None;
    for img in &images {
        let checked = if dng {
            crate::headers::tiff_plausible(img)
        } else {
            crate::headers::tiff_plausible(&crate::headers::TiffImage {
                compression: 0,
                past_end: false,
                ..img.clone()
            })
        };
        checked.map_err(|why| StackError::Damaged(path.to_path_buf(), why))?;
        if largest.is_none_or(|l| img.width * img.height > l.width * l.height) {
            largest = Some(img);
        }
    }
    let (w, h, cpp) = largest.map_or((0, 0, 1), |l| (l.width, l.height, l.samples_per_pixel));
    let need = w * h * RAW_DECODE_BYTES_PER_PX.max(2 * cpp + 8);
    limits.check_raw(path, w, h, need)?;
    Ok(Header {
        format: "RAW",
        info: ImageInfo {
            width: w as usize,
            height: h as usize,
            channels: 3,
            depth: SampleDepth::U16,
        },
        decode_bytes: need,
    })
}

/// File extensions read as camera RAW.
pub const RAW_EXTENSIONS: &[&str] = &[
    "dng", "cr2", "cr3", "crw", "nef", "nrw", "arw", "srf", "sr2", "raf", "orf", "rw2", "pef",
    "srw", "iiq", "3fr", "erf", "kdc", "dcr", "mef", "mos", "mrw", "x3f",
];

/// Whether `path` names a camera RAW file (by its extension).
#[must_use]
pub fn is_raw(path: &Path) -> bool {
    path.extension()
        .and_then(|e| e.to_str())
        .is_some_and(|e| RAW_EXTENSIONS.iter().any(|r| r.eq_ignore_ascii_case(e)))
}

/// Which colour (0 R, 1 G, 2 B) each photosite of a RAW frame measured:
/// the filter array's repeating tile, aligned with the decoded image's origin.
#[derive(Debug, Clone, PartialEq, Eq, serde::Serialize, serde::Deserialize)]
pub struct CfaPattern {
    pub width: usize,
    pub height: usize,
    /// Row-major, `width * height` colours.
    pub colours: Vec<u8>,
}

impl CfaPattern {
    #[must_use]
    pub fn colour_at(&self, x: usize, y: usize) -> usize {
        usize::from(self.colours[(y % self.height) * self.width + x % self.width])
    }

    /// `RGGB` and the like, for reports.
    #[must_use]
    pub fn name(&self) -> String {
        self.colours
            .iter()
            .map(|&c| ['R', 'G', 'B'][usize::from(c.min(2))])
            .collect()
    }
}

/// Which colour of each pixel of RAW file `path`, decoded as [`decode`]
/// does, to take the normal from: the filter array's own at full
/// resolution; `None` when binned (every pixel holds all three) or for a
/// sensor without one (monochrome, linear DNG).
pub fn cfa_pattern(path: &Path, half: bool) -> Result<Option<CfaPattern>, StackError> {
    Ok(decode_with_pattern(path, half, &DecodeLimits::default())?.1)
}

/// The size and format of RAW file `path` as [`decode`] gives it (at half
/// resolution with `half`), and [`cfa_pattern`]'s pattern: one decode for both.
pub fn probe(
    path: &Path,
    half: bool,
) -> Result<(crate::stack::ImageInfo, Option<CfaPattern>), StackError> {
    probe_limited(path, half, &DecodeLimits::default())
}

/// [`probe`] within `limits`.
pub fn probe_limited(
    path: &Path,
    half: bool,
    limits: &DecodeLimits,
) -> Result<(crate::stack::ImageInfo, Option<CfaPattern>), StackError> {
    let (d, pattern) = decode_with_pattern(path, half, limits)?;
    Ok((d.info(), pattern))
}

/// A mosaic normalised to 0..=65535 (clipped photosites exactly at 65535),
/// with each photosite's colour (0 R, 1 G, 2 B).
struct Mosaic {
    width: usize,
    height: usize,
    values: Vec<u16>,
    colour: Box<dyn Fn(usize, usize) -> usize + Sync>,
}

/// Decodes a RAW file into linear 16-bit RGB, within `limits`.
pub(crate) fn decode(
    path: &Path,
    half: bool,
    limits: &DecodeLimits,
) -> Result<Decoded, StackError> {
    Ok(decode_with_pattern(path, half, limits)?.0)
}

/// What rawler says it does not support, led by the camera when it knows
/// one (a file with no make or model gave "(: No decoder found)").
fn unsupported_why(make: &str, model: &str, what: &str) -> String {
    let camera = format!("{} {}", make.trim(), model.trim());
    match camera.trim() {
        "" => what.trim().to_owned(),
        camera => format!("{camera}: {}", what.trim()),
    }
}

/// [`decode`], and the filter array's pattern when the result is demosaiced.
fn decode_with_pattern(
    path: &Path,
    half: bool,
    limits: &DecodeLimits,
) -> Result<(Decoded, Option<CfaPattern>), StackError> {
    header(path, limits)?;
    let raw = read_raw(path)?;
    let fail = |why: String| StackError::Decode(path.to_path_buf(), why);
    let cpp = raw.cpp.max(1);
    // rawler's width is in pixels; the data hold `cpp` samples a pixel.
    let (full_w, full_h) = (raw.width, raw.height);
    // Files that are not TIFF were not checked before: check them now.
    limits.check_raw(
        path,
        full_w as u64,
        full_h as u64,
        (full_w * full_h) as u64 * RAW_DECODE_BYTES_PER_PX.max(2 * cpp as u64 + 8),
    )?;
    // The decoder's samples read in place, not copied (a copy as f32 was
    // 4 bytes more a sample).
    #[derive(Clone, Copy)]
    enum Samples<'a> {
        Integer(&'a [u16]),
        Float(&'a [f32]),
    }
    let samples = match &raw.data {
        rawler::RawImageData::Integer(v) => Samples::Integer(v),
        rawler::RawImageData::Float(v) => Samples::Float(v),
    };
    let sample_count = match samples {
        Samples::Integer(v) => v.len(),
        Samples::Float(v) => v.len(),
    };
    if sample_count < full_w * full_h * cpp {
        return Err(fail(format!(
            "it holds {sample_count} samples for {full_w}x{full_h}"
        )));
    }
    // The recommended area, else the active one, else all of it.
    let (x0, y0, w, h) = match raw.crop_area.or(raw.active_area) {
        Some(r) if r.d.w > 0 && r.d.h > 0 && r.p.x + r.d.w <= full_w && r.p.y + r.d.h <= full_h => {
            (r.p.x, r.p.y, r.d.w, r.d.h)
        }
        _ => (0, 0, full_w, full_h),
    };
    if w < 2 || h < 2 {
        return Err(fail(format!("its image area is {w}x{h}")));
    }
    let black = raw.blacklevel.as_vec();
    let (bw, bh, bcpp) = (
        raw.blacklevel.width.max(1),
        raw.blacklevel.height.max(1),
        raw.blacklevel.cpp.max(1),
    );
    let white = raw.whitelevel.as_vec();
    let black_at = |x: usize, y: usize, c: usize| -> f32 {
        black
            .get(((y % bh) * bw + (x % bw)) * bcpp + c.min(bcpp - 1))
            .copied()
            .unwrap_or(0.0)
    };
    let white_at = |c: usize| -> f32 {
        white
            .get(c.min(white.len().saturating_sub(1)))
            .copied()
            .unwrap_or(65535.0)
    };
    // Sample (x, y, c) of the full image scaled to 0..=65535; clipped at the white level.
    let scale = |x: usize, y: usize, c: usize| -> u16 {
        let i = (y * full_w + x) * cpp + c;
        let s = match samples {
            Samples::Integer(v) => f32::from(v[i]),
            Samples::Float(v) => v[i],
        };
        let (b, wl) = (black_at(x, y, c), white_at(c));
        if !s.is_finite() || s >= wl {
            return u16::MAX;
        }
        let v = ((s - b) / (wl - b).max(1.0)).clamp(0.0, 1.0);
        // Just below full scale: only clipped photosites reach 65535.
        (v * 65534.0).round() as u16
    };
    match &raw.photometric {
        rawler::rawimage::RawPhotometricInterpretation::Cfa(config) if cpp == 1 => {
            let cfa = config.cfa.clone();
            let mut values = vec![0u16; w * h];
            values.par_chunks_mut(w).enumerate().for_each(|(y, row)| {
                for (x, v) in row.iter_mut().enumerate() {
                    *v = scale(x0 + x, y0 + y, 0);
                }
            });
            let (cw, ch) = (cfa.width.max(1), cfa.height.max(1));
            let colour = move |x: usize, y: usize| match cfa.color_at(y0 + y, x0 + x) {
                // A fourth colour (emerald, a second green) counts as green.
                c @ 0..=2 => c,
                _ => 1,
            };
            let pattern = CfaPattern {
                width: cw,
                height: ch,
                colours: (0..cw * ch).map(|i| colour(i % cw, i / cw) as u8).collect(),
            };
            let mosaic = Mosaic {
                width: w,
                height: h,
                values,
                colour: Box::new(colour),
            };
            Ok(if half {
                (bin_half(&mosaic), None)
            } else {
                (demosaic(&mosaic), Some(pattern))
            })
        }
        // Linear RGB (a demosaiced DNG): levels only.
        _ if cpp == 3 => Ok((linear_rgb(&scale, [x0, y0, w, h], half), None)),
        _ if cpp == 1 => {
            // A monochrome sensor.
            let mut out = vec![0u16; w * h];
            out.par_chunks_mut(w).enumerate().for_each(|(y, row)| {
                for (x, v) in row.iter_mut().enumerate() {
                    *v = scale(x0 + x, y0 + y, 0);
                }
            });
            Ok((
                Decoded {
                    width: w,
                    height: h,
                    channels: 1,
                    pixels: Planar::U16(out),
                },
                None,
            ))
        }
        _ => Err(StackError::RawUnsupported(
            path.to_path_buf(),
            format!("{} samples per pixel", raw.cpp),
        )),
    }
}

/// The RAW file decoded by rawler, its errors in one sentence naming it.
fn read_raw(path: &Path) -> Result<rawler::RawImage, StackError> {
    IN_DECODER.with(|f| f.set(true));
    let raw = rawler::decode_file(path);
    IN_DECODER.with(|f| f.set(false));
    raw.map_err(|e| match e {
        rawler::RawlerError::Unsupported {
            what, make, model, ..
        } => StackError::RawUnsupported(path.to_path_buf(), unsupported_why(&make, &model, &what)),
        // rawler's own message on a caught panic asks for a bug report
        // (to rawler); what the user needs is that this file cannot be read.
        rawler::RawlerError::DecoderFailed(m) if m.contains("panic") => StackError::Decode(
            path.to_path_buf(),
            "the RAW decoder failed on its data: it is damaged, or a variant the decoder does not know"
                .to_owned(),
        ),
        rawler::RawlerError::DecoderFailed(m) => StackError::Decode(path.to_path_buf(), m),
    })
}

/// An RGB image area `[x0, y0, w, h]` of a file already demosaiced, from
/// `scale(x, y, c)` (its samples at 0..=65535); `half` bins 2x2, and a bin
/// holding a clipped sample is clipped.
fn linear_rgb(
    scale: &(impl Fn(usize, usize, usize) -> u16 + Sync),
    [x0, y0, w, h]: [usize; 4],
    half: bool,
) -> Decoded {
    let (w2, h2) = if half { (w / 2, h / 2) } else { (w, h) };
    let step = if half { 2 } else { 1 };
    let mut out = vec![0u16; w2 * h2 * 3];
    out.par_chunks_mut(w2 * 3).enumerate().for_each(|(y, row)| {
        for x in 0..w2 {
            for c in 0..3 {
                let mut acc = 0u32;
                let mut clipped = false;
                for (dy, dx) in (0..step).flat_map(|a| (0..step).map(move |b| (a, b))) {
                    let v = scale(x0 + x * step + dx, y0 + y * step + dy, c);
                    clipped |= v == u16::MAX;
                    acc += u32::from(v);
                }
                row[x * 3 + c] = if clipped {
                    u16::MAX
                } else {
                    (acc / (step * step) as u32) as u16
                };
            }
        }
    });
    Decoded {
        width: w2,
        height: h2,
        channels: 3,
        pixels: Planar::U16(out),
    }
}

/// Full-resolution RGB: each missing colour the mean of that colour's
/// photosites in the 3x3 neighbourhood (5x5 where none is that close).
/// A clipped photosite makes every pixel it feeds saturated in its colour.
fn demosaic(m: &Mosaic) -> Decoded {
    let (w, h) = (m.width, m.height);
    let mut out = vec![0u16; w * h * 3];
    out.par_chunks_mut(w * 3).enumerate().for_each(|(y, row)| {
        for x in 0..w {
            let own = (m.colour)(x, y);
            for c in 0..3 {
                row[x * 3 + c] = if c == own {
                    m.values[y * w + x]
                } else {
                    let mut v = None;
                    for r in [1isize, 2] {
                        v = mean_of_colour(m, x, y, c, r);
                        if v.is_some() {
                            break;
                        }
                    }
                    v.unwrap_or(0)
                };
            }
        }
    });
    Decoded {
        width: w,
        height: h,
        channels: 3,
        pixels: Planar::U16(out),
    }
}

/// Mean of the photosites of colour `c` within `r` of (x, y); full scale if any is clipped.
fn mean_of_colour(m: &Mosaic, x: usize, y: usize, c: usize, r: isize) -> Option<u16> {
    let (w, h) = (m.width as isize, m.height as isize);
    let (mut sum, mut n, mut clipped) = (0u32, 0u32, false);
    for dy in -r..=r {
        for dx in -r..=r {
            let (xx, yy) = (x as isize + dx, y as isize + dy);
            if xx < 0 || yy < 0 || xx >= w || yy >= h || (dx == 0 && dy == 0) {
                continue;
            }
            let (xx, yy) = (xx as usize, yy as usize);
            if (m.colour)(xx, yy) == c {
                let v = m.values[yy * m.width + xx];
                clipped |= v == u16::MAX;
                sum += u32::from(v);
                n += 1;
            }
        }
    }
    (n > 0).then(|| if clipped { u16::MAX } else { (sum / n) as u16 })
}

/// Half resolution: each 2x2 block binned per colour into one RGB pixel
/// (a colour a block lacks, as on X-Trans, from the 4x4 block around it).
fn bin_half(m: &Mosaic) -> Decoded {
    let (w2, h2) = (m.width / 2, m.height / 2);
    let mut out = vec![0u16; w2 * h2 * 3];
    out.par_chunks_mut(w2 * 3)
        .enumerate()
        .for_each(|(by, row)| {
            for bx in 0..w2 {
                for c in 0..3 {
                    let mut v = None;
                    for (lo, hi) in [(0isize, 2isize), (-1, 3)] {
                        let (mut sum, mut n, mut clipped) = (0u32, 0u32, false);
                        for dy in lo..hi {
                            for dx in lo..hi {
                                let (x, y) = (2 * bx as isize + dx, 2 * by as isize + dy);
                                if x < 0 || y < 0 || x >= m.width as isize || y >= m.height as isize
                                {
                                    continue;
                                }
                                let (x, y) = (x as usize, y as usize);
                                if (m.colour)(x, y) == c {
                                    let s = m.values[y * m.width + x];
                                    clipped |= s == u16::MAX;
                                    sum += u32::from(s);
                                    n += 1;
                                }
                            }
                        }
                        if let Some(mean) = sum.checked_div(n) {
                            v = Some(if clipped { u16::MAX } else { mean as u16 });
                            break;
                        }
                    }
                    row[bx * 3 + c] = v.unwrap_or(0);
                }
            }
        });
    Decoded {
        width: w2,
        height: h2,
        channels: 3,
        pixels: Planar::U16(out),
    }
}

/// What the sensor of a simulated DNG is like.
#[derive(Debug, Clone, PartialEq)]
pub struct DngSensor {
    pub make: String,
    pub model: String,
    /// Black and white levels in sensor counts (a 14-bit sensor: 512 and 16383).
    pub black: u16,
    pub white: u16,
}

impl Default for DngSensor {
    fn default() -> Self {
        Self {
            make: "Wedgelight".to_owned(),
            model: "Simulated Bayer sensor".to_owned(),
            black: 512,
            white: 16383,
        }
    }
}

/// A minimal uncompressed DNG 1.4 of an RGGB Bayer mosaic (`width` x
/// `height` sensor counts, row-major): what a camera's DNG converter writes,
/// less the preview and the colour profile.
#[must_use]
pub fn dng_bytes(mosaic: &[u16], width: usize, height: usize, sensor: &DngSensor) -> Vec<u8> {
    dng_with(mosaic, width, height, 1, sensor)
}

/// [`dng_bytes`] of demosaiced linear RGB (`LinearRaw`, three samples a pixel).
#[must_use]
pub fn linear_dng_bytes(rgb: &[u16], width: usize, height: usize, sensor: &DngSensor) -> Vec<u8> {
    dng_with(rgb, width, height, 3, sensor)
}

fn dng_with(samples: &[u16], width: usize, height: usize, cpp: u16, sensor: &DngSensor) -> Vec<u8> {
    // TIFF field types.
    const BYTE: u16 = 1;
    const ASCII: u16 = 2;
    const SHORT: u16 = 3;
    const LONG: u16 = 4;
    const RATIONAL: u16 = 5;
    const SRATIONAL: u16 = 10;
    let ascii = |s: &str| {
        let mut b = s.as_bytes().to_vec();
        b.push(0);
        b
    };
    let shorts = |v: &[u16]| v.iter().flat_map(|x| x.to_le_bytes()).collect::<Vec<u8>>();
    let longs = |v: &[u32]| v.iter().flat_map(|x| x.to_le_bytes()).collect::<Vec<u8>>();
    let rationals = |v: &[(i32, i32)]| {
        v.iter()
            .flat_map(|(n, d)| n.to_le_bytes().into_iter().chain(d.to_le_bytes()))
            .collect::<Vec<u8>>()
    };
    let image_bytes = (width * height * 2 * usize::from(cpp)) as u32;
    let photometric = if cpp == 1 { 32803 } else { 34892 };
    // (tag, type, count, value bytes); the strip offset is patched below.
    let mut entries: Vec<(u16, u16, u32, Vec<u8>)> = vec![
        (254, LONG, 1, longs(&[0])),
        (256, LONG, 1, longs(&[width as u32])),
        (257, LONG, 1, longs(&[height as u32])),
        (
            258,
            SHORT,
            u32::from(cpp),
            shorts(&vec![16; usize::from(cpp)]),
        ),
        (259, SHORT, 1, shorts(&[1])),
        (262, SHORT, 1, shorts(&[photometric])),
        (271, ASCII, 0, ascii(&sensor.make)),
        (272, ASCII, 0, ascii(&sensor.model)),
        (273, LONG, 1, longs(&[0])),
        (274, SHORT, 1, shorts(&[1])),
        (277, SHORT, 1, shorts(&[cpp])),
        (278, LONG, 1, longs(&[height as u32])),
        (279, LONG, 1, longs(&[image_bytes])),
        (284, SHORT, 1, shorts(&[1])),
        (33421, SHORT, 2, shorts(&[2, 2])),
        (33422, BYTE, 4, vec![0, 1, 1, 2]),
        (50706, BYTE, 4, vec![1, 4, 0, 0]),
        (50707, BYTE, 4, vec![1, 1, 0, 0]),
        (
            50708,
            ASCII,
            0,
            ascii(&format!("{} {}", sensor.make, sensor.model)),
        ),
        (50710, BYTE, 3, vec![0, 1, 2]),
        (50711, SHORT, 1, shorts(&[1])),
        (
            50714,
            SHORT,
            u32::from(cpp),
            shorts(&vec![sensor.black; usize::from(cpp)]),
        ),
        (50717, LONG, 1, longs(&[u32::from(sensor.white)])),
        (
            50721,
            SRATIONAL,
            9,
            rationals(&[
                (1, 1),
                (0, 1),
                (0, 1),
                (0, 1),
                (1, 1),
                (0, 1),
                (0, 1),
                (0, 1),
                (1, 1),
            ]),
        ),
        (50728, RATIONAL, 3, rationals(&[(1, 1), (1, 1), (1, 1)])),
        (50778, SHORT, 1, shorts(&[21])),
    ];
    if cpp != 1 {
        // No filter array: drop its pattern, plane colours and layout.
        entries.retain(|e| !matches!(e.0, 33421 | 33422 | 50710 | 50711));
    }
    for e in &mut entries {
        if e.1 == ASCII {
            e.2 = e.3.len() as u32;
        }
    }
    let ifd_offset = 8u32;
    let ifd_len = 2 + 12 * entries.len() as u32 + 4;
    let mut extra_at = ifd_offset + ifd_len;
    let mut extra: Vec<u8> = Vec::new();
    let mut ifd: Vec<u8> = Vec::new();
    ifd.extend_from_slice(&(entries.len() as u16).to_le_bytes());
    let extra_len: u32 = entries
        .iter()
        .filter(|e| e.3.len() > 4)
        .map(|e| (e.3.len() as u32).div_ceil(2) * 2)
        .sum();
    let strip_offset = ifd_offset + ifd_len + extra_len;
    for (tag, ty, count, mut value) in entries {
        if tag == 273 {
            value = longs(&[strip_offset]);
        }
        ifd.extend_from_slice(&tag.to_le_bytes());
        ifd.extend_from_slice(&ty.to_le_bytes());
        ifd.extend_from_slice(&count.to_le_bytes());
        if value.len() <= 4 {
            value.resize(4, 0);
            ifd.extend_from_slice(&value);
        } else {
            ifd.extend_from_slice(&extra_at.to_le_bytes());
            if value.len() % 2 == 1 {
                value.push(0);
            }
            extra_at += value.len() as u32;
            extra.extend_from_slice(&value);
        }
    }
    ifd.extend_from_slice(&0u32.to_le_bytes());
    let mut out = Vec::with_capacity(strip_offset as usize + image_bytes as usize);
    out.extend_from_slice(b"II*\0");
    out.extend_from_slice(&ifd_offset.to_le_bytes());
    out.extend_from_slice(&ifd);
    out.extend_from_slice(&extra);
    debug_assert_eq!(out.len(), strip_offset as usize);
    out.extend(samples.iter().flat_map(|s| s.to_le_bytes()));
    out
}

/// Samples linear RGB (interleaved, 1.0 = full scale) onto an RGGB mosaic
/// of sensor counts between the sensor's black and white levels.
#[must_use]
pub fn rggb_mosaic(
    linear_rgb: &[f32],
    width: usize,
    height: usize,
    sensor: &DngSensor,
) -> Vec<u16> {
    let (b, wl) = (f32::from(sensor.black), f32::from(sensor.white));
    (0..width * height)
        .map(|p| {
            let (x, y) = (p % width, p / width);
            let c = match (y % 2, x % 2) {
                (0, 0) => 0,
                (1, 1) => 2,
                _ => 1,
            };
            let v = linear_rgb.get(p * 3 + c).copied().unwrap_or(0.0);
            (b + v.clamp(0.0, 1.0) * (wl - b)).round() as u16
        })
        .collect()
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn an_unsupported_raw_names_the_camera_only_when_known() {
        assert_eq!(
            unsupported_why("", "", "No decoder found"),
            "No decoder found"
        );
        assert_eq!(
            unsupported_why("Canon", "", "No decoder found"),
            "Canon: No decoder found"
        );
        assert_eq!(
            unsupported_why("Canon ", "EOS 5D", "mode"),
            "Canon EOS 5D: mode"
        );
    }

    fn write(dir: &Path, name: &str, bytes: &[u8]) -> std::path::PathBuf {
        let p = dir.join(name);
        std::fs::write(&p, bytes).unwrap();
        p
    }

    #[test]
    fn a_bayer_dng_round_trips_through_levels_and_demosaic() {
        let (w, h) = (8, 6);
        let sensor = DngSensor::default();
        // A flat field: R 0.2, G 0.5, B 0.8 of full scale, one clipped red photosite.
        let rgb: Vec<f32> = (0..w * h).flat_map(|_| [0.2, 0.5, 0.8]).collect();
        let mut mosaic = rggb_mosaic(&rgb, w, h, &sensor);
        mosaic[2 * w + 2] = sensor.white; // (2, 2) is red
        let dir = tempfile::tempdir().unwrap();
        let p = write(dir.path(), "flat.dng", &dng_bytes(&mosaic, w, h, &sensor));
        assert!(is_raw(&p));
        let d = decode(&p, false, &DecodeLimits::default()).unwrap();
        assert_eq!((d.width, d.height, d.channels), (w, h, 3));
        let Planar::U16(v) = &d.pixels else { panic!() };
        let at = |x: usize, y: usize, c: usize| v[(y * w + x) * 3 + c];
        let near = |a: u16, frac: f32| (f32::from(a) / 65534.0 - frac).abs() < 2e-4;
        assert!(near(at(5, 4, 1), 0.5) && near(at(5, 4, 2), 0.8) && near(at(5, 4, 0), 0.2));
        // The clipped photosite and every red value interpolated from it are saturated.
        assert_eq!(at(2, 2, 0), u16::MAX);
        assert_eq!(at(3, 2, 0), u16::MAX);
        assert!(near(at(2, 2, 1), 0.5));
        let pattern = cfa_pattern(&p, false).unwrap().unwrap();
        assert_eq!(pattern.name(), "RGGB");
        assert_eq!((pattern.colour_at(2, 2), pattern.colour_at(3, 3)), (0, 2));
        let half = decode(&p, true, &DecodeLimits::default()).unwrap();
        assert_eq!((half.width, half.height), (w / 2, h / 2));
        let Planar::U16(hv) = &half.pixels else {
            panic!()
        };
        assert_eq!(
            hv[(3 + 2) * 3],
            u16::MAX,
            "block (1, 1) holds the clipped red"
        );
        assert!(near(hv[3 * 3 + 2], 0.8));
    }

    #[test]
    fn a_linear_rgb_dng_keeps_its_width_and_levels() {
        let (w, h) = (6, 4);
        let sensor = DngSensor::default();
        // Each pixel's red encodes its column, green its row.
        let span = f32::from(sensor.white - sensor.black);
        let rgb: Vec<u16> = (0..w * h)
            .flat_map(|p| {
                let (x, y) = (p % w, p / w);
                [x as f32 / 8.0, y as f32 / 8.0, 0.5]
                    .map(|v| sensor.black + (v * span).round() as u16)
            })
            .collect();
        let dir = tempfile::tempdir().unwrap();
        let p = write(
            dir.path(),
            "rgb.dng",
            &linear_dng_bytes(&rgb, w, h, &sensor),
        );
        let d = decode(&p, false, &DecodeLimits::default()).unwrap();
        assert_eq!((d.width, d.height, d.channels), (w, h, 3));
        assert!(cfa_pattern(&p, false).unwrap().is_none());
        let Planar::U16(v) = &d.pixels else { panic!() };
        let at = |x: usize, y: usize, c: usize| f32::from(v[(y * w + x) * 3 + c]) / 65534.0;
        for (x, y) in [(5, 0), (0, 3), (4, 2)] {
            assert!(
                (at(x, y, 0) - x as f32 / 8.0).abs() < 2e-4,
                "red at ({x}, {y})"
            );
            assert!(
                (at(x, y, 1) - y as f32 / 8.0).abs() < 2e-4,
                "green at ({x}, {y})"
            );
        }
        let half = decode(&p, true, &DecodeLimits::default()).unwrap();
        assert_eq!((half.width, half.height), (w / 2, h / 2));
    }

    #[test]
    fn truncated_and_foreign_raws_are_refused_with_the_file_named() {
        let sensor = DngSensor::default();
        let mosaic = vec![1000u16; 16 * 16];
        let bytes = dng_bytes(&mosaic, 16, 16, &sensor);
        let dir = tempfile::tempdir().unwrap();
        let cut = write(dir.path(), "cut.dng", &bytes[..bytes.len() / 3]);
        let e = decode(&cut, false, &DecodeLimits::default())
            .unwrap_err()
            .to_string();
        assert!(e.contains("cut.dng"), "{e}");
        let junk = write(
            dir.path(),
            "junk.nef",
            b"II*\0\x08\0\0\0garbage that is no camera",
        );
        let e = decode(&junk, false, &DecodeLimits::default())
            .unwrap_err()
            .to_string();
        assert!(e.contains("junk.nef"), "{e}");
    }
}
