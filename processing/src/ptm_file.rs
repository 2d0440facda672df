//! HP PTM 1.2 files: the writer (RGB, LRGB, and JPEG_LRGB in its simple
//! form) and the reader (RGB, LRGB, LUM, and the JPEG forms in full:
//! reference planes, inversion transforms, decode order, side information).
//!
//! Layout (DESIGN.md section 5): ASCII header lines `PTM_1.2`, the format
//! name, width, height, six float scales, six integer biases; then the
//! payload, rows bottom to top. A coefficient is `(byte - bias) * scale`.
//!
//! Scales are whole numbers (at least 1) and biases integers, so every
//! coefficient a reader reconstructs is an integer: RTIViewer's truncation
//! of coefficients to integers then loses nothing.

use std::path::{Path, PathBuf};

use crate::ptm::{PtmFit, PtmFormat};

/// The layouts a file can have.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum FileFormat {
    Rgb,
    Lrgb,
    Lum,
    JpegRgb,
    JpegLrgb,
}

impl FileFormat {
    #[must_use]
    pub fn name(self) -> &'static str {
        match self {
            Self::Rgb => "PTM_FORMAT_RGB",
            Self::Lrgb => "PTM_FORMAT_LRGB",
            Self::Lum => "PTM_FORMAT_LUM",
            Self::JpegRgb => "PTM_FORMAT_JPEG_RGB",
            Self::JpegLrgb => "PTM_FORMAT_JPEG_LRGB",
        }
    }

    fn parse(s: &str) -> Option<Self> {
        [
            Self::Rgb,
            Self::Lrgb,
            Self::Lum,
            Self::JpegRgb,
            Self::JpegLrgb,
        ]
        .into_iter()
        .find(|f| f.name() == s)
    }

    /// Byte planes: 6 per coefficient set, 3 for LRGB's colour.
    fn planes(self) -> usize {
        match self {
            Self::Rgb | Self::JpegRgb => 18,
            Self::Lrgb | Self::JpegLrgb => 9,
            Self::Lum => 6,
        }
    }
}

#[derive(Debug, thiserror::Error)]
pub enum PtmFileError {
    #[error("{}: {source}", path.display())]
    Io {
        path: PathBuf,
        source: std::io::Error,
    },
    #[error("PTM file {}: {message}", path.display())]
    Invalid { path: PathBuf, message: String },
}

/// What `ptm info` shows.
#[derive(Debug, Clone, PartialEq)]
pub struct PtmHeader {
    pub format: FileFormat,
    pub width: usize,
    pub height: usize,
    pub scales: [f32; 6],
    pub biases: [i32; 6],
    /// JPEG forms: the quality line.
    pub jpeg_quality: Option<i32>,
    /// Bytes of payload after the header.
    pub payload_bytes: usize,
}

fn invalid(path: &Path, message: impl Into<String>) -> PtmFileError {
    PtmFileError::Invalid {
        path: path.to_path_buf(),
        message: message.into(),
    }
}

/// Scale and bias for one coefficient over the image: whole-number scale.
fn quantiser(values: impl Iterator<Item = f32>) -> (f32, i32) {
    let (lo, hi) = values
        .filter(|v| v.is_finite())
        .fold((f32::INFINITY, f32::NEG_INFINITY), |(lo, hi), v| {
            (lo.min(v), hi.max(v))
        });
    if !lo.is_finite() {
        return (1.0, 0);
    }
    let scale = ((hi - lo) / 255.0).ceil().max(1.0);
    let bias = -(lo / scale).floor() as i32;
    (scale, bias)
}

fn quantise(v: f32, scale: f32, bias: i32) -> u8 {
    let b = if v.is_finite() {
        (v / scale).round() + bias as f32
    } else {
        bias as f32
    };
    b.clamp(0.0, 255.0) as u8
}

/// File row of image pixel `p` (rows bottom-up on disk).
fn disk_index(p: usize, width: usize, height: usize) -> usize {
    let (x, y) = (p % width, p / width);
    (height - 1 - y) * width + x
}

fn header_text(
    format: FileFormat,
    w: usize,
    h: usize,
    scales: &[f32; 6],
    biases: &[i32; 6],
) -> String {
    let s: Vec<String> = scales.iter().map(|v| format!("{v:.6}")).collect();
    let b: Vec<String> = biases.iter().map(ToString::to_string).collect();
    format!(
        "PTM_1.2\n{}\n{w}\n{h}\n{}\n{}\n",
        format.name(),
        s.join(" "),
        b.join(" ")
    )
}

/// The file's bytes for `fit`. `jpeg_quality` asks for JPEG_LRGB (LRGB fits
/// whose width is a multiple of 8).
pub fn encode(fit: &PtmFit, jpeg_quality: Option<u8>) -> Result<Vec<u8>, String> {
    let (w, h) = (fit.width, fit.height);
    let pixels = w * h;
    let sets = match fit.format {
        PtmFormat::Lrgb => 1,
        PtmFormat::Rgb => 3,
    };
    if w == 0 || h == 0 || fit.coefficients.len() != 6 * sets * pixels {
        return Err("the fit's size and coefficients do not agree".into());
    }
    // One scale and bias per coefficient index, over every pixel (and channel).
    let mut scales = [1.0f32; 6];
    let mut biases = [0i32; 6];
    for k in 0..6 {
        let (s, b) = quantiser(fit.coefficients.iter().skip(k).step_by(6).copied());
        scales[k] = s;
        biases[k] = b;
    }
    let plane = |set: usize, k: usize| -> Vec<u8> {
        let mut out = vec![0u8; pixels];
        for p in 0..pixels {
            out[disk_index(p, w, h)] = quantise(
                fit.coefficients[(p * sets + set) * 6 + k],
                scales[k],
                biases[k],
            );
        }
        out
    };
    match (fit.format, jpeg_quality) {
        (PtmFormat::Rgb, Some(_)) => Err("JPEG PTMs are written as LRGB only".into()),
        (PtmFormat::Lrgb, Some(q)) => {
            if w % 8 != 0 {
                return Err(format!("a JPEG PTM needs a width that is a multiple of 8, and this one is {w}; write LRGB instead"));
            }
            let mut planes: Vec<Vec<u8>> = (0..6).map(|k| plane(0, k)).collect();
            for c in 0..3 {
                let mut out = vec![0u8; pixels];
                for p in 0..pixels {
                    out[disk_index(p, w, h)] = fit.rgb[p][c].round().clamp(0.0, 255.0) as u8;
                }
                planes.push(out);
            }
            let streams: Vec<Vec<u8>> = planes
                .iter()
                .map(|pl| {
                    let mut bytes = Vec::new();
                    let mut enc = image::codecs::jpeg::JpegEncoder::new_with_quality(
                        &mut bytes,
                        q.clamp(1, 100),
                    );
                    enc.encode(pl, w as u32, h as u32, image::ExtendedColorType::L8)
                        .map(|()| bytes)
                        .map_err(|e| format!("JPEG encoding failed: {e}"))
                })
                .collect::<Result<_, _>>()?;
            let n = streams.len();
            let line = |v: &dyn Fn(usize) -> i64| {
                (0..n)
                    .map(|i| v(i).to_string())
                    .collect::<Vec<_>>()
                    .join(" ")
            };
            let mut out = header_text(FileFormat::JpegLrgb, w, h, &scales, &biases).into_bytes();
            out.extend(format!("{q}\n").bytes());
            out.extend(format!("{}\n", line(&|_| 0)).bytes()); // transforms
            out.extend(format!("{}\n", line(&|_| 0)).bytes()); // motion x
            out.extend(format!("{}\n", line(&|_| 0)).bytes()); // motion y
            out.extend(format!("{}\n", line(&|i| i as i64)).bytes()); // decode order
            out.extend(format!("{}\n", line(&|_| -1)).bytes()); // reference planes
            out.extend(format!("{}\n", line(&|i| streams[i].len() as i64)).bytes());
            out.extend(format!("{}\n", line(&|_| 0)).bytes()); // side-info sizes
            for s in &streams {
                out.extend(s);
            }
            Ok(out)
        }
        (PtmFormat::Lrgb, None) => {
            let mut out = header_text(FileFormat::Lrgb, w, h, &scales, &biases).into_bytes();
            let mut body = vec![0u8; pixels * 9];
            for p in 0..pixels {
                let d = disk_index(p, w, h);
                for k in 0..6 {
                    body[d * 6 + k] = quantise(fit.coefficients[p * 6 + k], scales[k], biases[k]);
                }
                for c in 0..3 {
                    body[pixels * 6 + d * 3 + c] = fit.rgb[p][c].round().clamp(0.0, 255.0) as u8;
                }
            }
            out.extend(body);
            Ok(out)
        }
        (PtmFormat::Rgb, None) => {
            let mut out = header_text(FileFormat::Rgb, w, h, &scales, &biases).into_bytes();
            let mut body = vec![0u8; pixels * 18];
            for c in 0..3 {
                for p in 0..pixels {
                    let d = disk_index(p, w, h);
                    for k in 0..6 {
                        body[c * pixels * 6 + d * 6 + k] =
                            quantise(fit.coefficients[(p * 3 + c) * 6 + k], scales[k], biases[k]);
                    }
                }
            }
            out.extend(body);
            Ok(out)
        }
    }
}

/// Writes `fit` to `path` (see [`encode`]).
pub fn write(path: &Path, fit: &PtmFit, jpeg_quality: Option<u8>) -> Result<(), PtmFileError> {
    let bytes = encode(fit, jpeg_quality).map_err(|m| invalid(path, m))?;
    std::fs::write(path, bytes).map_err(|source| PtmFileError::Io {
        path: path.to_path_buf(),
        source,
    })
}

/// Reads header tokens: lines for the names and sizes, whitespace-separated
/// numbers for scales and biases (old HP files split them over lines).
struct Cursor<'a> {
    data: &'a [u8],
    pos: usize,
}

impl<'a> Cursor<'a> {
    fn line(&mut self) -> Option<&'a str> {
        let rest = &self.data[self.pos..];
        let end = rest.iter().position(|&b| b == b'\n')?;
        self.pos += end + 1;
        let line = std::str::from_utf8(&rest[..end]).ok()?;
        Some(line.strip_suffix('\r').unwrap_or(line).trim())
    }

    /// The next whitespace-separated token, never past a line end that ends the header.
    fn token(&mut self) -> Option<&'a str> {
        while self.pos < self.data.len() && self.data[self.pos].is_ascii_whitespace() {
            self.pos += 1;
        }
        let start = self.pos;
        while self.pos < self.data.len() && !self.data[self.pos].is_ascii_whitespace() {
            self.pos += 1;
        }
        (self.pos > start)
            .then(|| std::str::from_utf8(&self.data[start..self.pos]).ok())
            .flatten()
    }

    /// Skips to just after the current line's newline.
    fn end_line(&mut self) -> Option<()> {
        let rest = &self.data[self.pos..];
        let end = rest.iter().position(|&b| b == b'\n')?;
        if !rest[..end].iter().all(u8::is_ascii_whitespace) {
            return None;
        }
        self.pos += end + 1;
        Some(())
    }
}

/// Parses a PTM header; returns it and the payload's offset.
pub fn parse_header(data: &[u8], path: &Path) -> Result<(PtmHeader, usize), PtmFileError> {
    let mut c = Cursor { data, pos: 0 };
    let magic = c
        .line()
        .ok_or_else(|| invalid(path, "it is empty or has no header line"))?;
    if magic != "PTM_1.2" {
        return Err(invalid(
            path,
            format!("its first line is {:?}, not PTM_1.2", truncate(magic)),
        ));
    }
    let name = c
        .line()
        .ok_or_else(|| invalid(path, "the header ends before the format name"))?;
    let format = FileFormat::parse(name).ok_or_else(|| {
        invalid(
            path,
            format!("its format {:?} is not one this reader knows (PTM_FORMAT_RGB, _LRGB, _LUM, _JPEG_RGB, _JPEG_LRGB)", truncate(name)),
        )
    })?;
    let mut number = |what: &str| -> Result<usize, PtmFileError> {
        let t = c
            .token()
            .ok_or_else(|| invalid(path, format!("the header ends before the {what}")))?;
        t.parse::<usize>()
            .ok()
            .filter(|&n| n > 0 && n <= 1 << 16)
            .ok_or_else(|| {
                invalid(
                    path,
                    format!("its {what} {:?} is not a size of 1 to 65536", truncate(t)),
                )
            })
    };
    let width = number("width")?;
    let height = number("height")?;
    let mut scales = [0f32; 6];
    for (i, s) in scales.iter_mut().enumerate() {
        let t = c
            .token()
            .ok_or_else(|| invalid(path, "the header ends before the six scales"))?;
        *s = t
            .parse::<f32>()
            .ok()
            .filter(|v| v.is_finite())
            .ok_or_else(|| {
                invalid(
                    path,
                    format!("scale {i} is {:?}, not a number", truncate(t)),
                )
            })?;
    }
    let mut biases = [0i32; 6];
    for (i, b) in biases.iter_mut().enumerate() {
        let t = c
            .token()
            .ok_or_else(|| invalid(path, "the header ends before the six biases"))?;
        *b = t.parse::<i32>().map_err(|_| {
            invalid(
                path,
                format!("bias {i} is {:?}, not a whole number", truncate(t)),
            )
        })?;
    }
    let mut jpeg_quality = None;
    if matches!(format, FileFormat::JpegRgb | FileFormat::JpegLrgb) {
        let t = c
            .token()
            .ok_or_else(|| invalid(path, "the header ends before the JPEG quality"))?;
        jpeg_quality = Some(t.parse().map_err(|_| {
            invalid(
                path,
                format!("the JPEG quality {:?} is not a number", truncate(t)),
            )
        })?);
    }
    c.end_line()
        .ok_or_else(|| invalid(path, "the header's last line has extra text or no newline"))?;
    let header = PtmHeader {
        format,
        width,
        height,
        scales,
        biases,
        jpeg_quality,
        payload_bytes: data.len() - c.pos,
    };
    Ok((header, c.pos))
}

fn truncate(s: &str) -> String {
    s.chars().take(40).collect()
}

/// Reads a PTM file of any supported layout into a fit (rows top to bottom).
pub fn read(path: &Path) -> Result<(PtmHeader, PtmFit), PtmFileError> {
    let data = std::fs::read(path).map_err(|source| PtmFileError::Io {
        path: path.to_path_buf(),
        source,
    })?;
    decode(&data, path)
}

/// Decodes PTM bytes; `path` names the file in errors.
pub fn decode(data: &[u8], path: &Path) -> Result<(PtmHeader, PtmFit), PtmFileError> {
    let (header, start) = parse_header(data, path)?;
    let (w, h) = (header.width, header.height);
    let pixels = w * h;
    let body = &data[start..];
    let planes: Vec<Vec<u8>> = match header.format {
        FileFormat::Rgb | FileFormat::Lrgb | FileFormat::Lum => {
            let need = pixels * header.format.planes();
            if body.len() < need {
                return Err(invalid(
                    path,
                    format!(
                        "it is truncated: a {w}x{h} {} needs {need} payload bytes and it has {}",
                        header.format.name(),
                        body.len()
                    ),
                ));
            }
            if body.len() > need {
                return Err(invalid(path, format!("its payload is {} bytes, more than the {need} of a {w}x{h} {}; the size in the header is wrong", body.len(), header.format.name())));
            }
            raw_planes(header.format, body, pixels)
        }
        FileFormat::JpegRgb | FileFormat::JpegLrgb => jpeg_planes(&header, body, path)?,
    };
    let sets = if header.format == FileFormat::Rgb || header.format == FileFormat::JpegRgb {
        3
    } else {
        1
    };
    let mut coefficients = vec![0f32; pixels * 6 * sets];
    for set in 0..sets {
        for k in 0..6 {
            let pl = &planes[set * 6 + k];
            for p in 0..pixels {
                let b = f32::from(pl[disk_index(p, w, h)]);
                coefficients[(p * sets + set) * 6 + k] =
                    (b - header.biases[k] as f32) * header.scales[k];
            }
        }
    }
    let (format, rgb) = if sets == 3 {
        (PtmFormat::Rgb, Vec::new())
    } else if header.format == FileFormat::Lum {
        (PtmFormat::Lrgb, vec![[255.0; 3]; pixels])
    } else {
        let rgb = (0..pixels)
            .map(|p| {
                let d = disk_index(p, w, h);
                std::array::from_fn(|c| f32::from(planes[6 + c][d]))
            })
            .collect();
        (PtmFormat::Lrgb, rgb)
    };
    Ok((
        header,
        PtmFit {
            width: w,
            height: h,
            format,
            coefficients,
            rgb,
        },
    ))
}

/// Raw layouts as planes in disk pixel order.
fn raw_planes(format: FileFormat, body: &[u8], pixels: usize) -> Vec<Vec<u8>> {
    let mut planes = vec![vec![0u8; pixels]; format.planes()];
    match format {
        FileFormat::Rgb => {
            for set in 0..3 {
                let block = &body[set * pixels * 6..(set + 1) * pixels * 6];
                for d in 0..pixels {
                    for k in 0..6 {
                        planes[set * 6 + k][d] = block[d * 6 + k];
                    }
                }
            }
        }
        _ => {
            for d in 0..pixels {
                for k in 0..6 {
                    planes[k][d] = body[d * 6 + k];
                }
            }
            if format == FileFormat::Lrgb {
                for d in 0..pixels {
                    for c in 0..3 {
                        planes[6 + c][d] = body[pixels * 6 + d * 3 + c];
                    }
                }
            }
        }
    }
    planes
}

/// The JPEG forms: per-plane tables, then one greyscale JPEG per plane
/// (in file order), decoded in decode order against reference planes.
fn jpeg_planes(header: &PtmHeader, body: &[u8], path: &Path) -> Result<Vec<Vec<u8>>, PtmFileError> {
    let n = header.format.planes();
    let (w, h) = (header.width, header.height);
    let pixels = w * h;
    let mut c = Cursor { data: body, pos: 0 };
    let mut table = |what: &str| -> Result<Vec<i64>, PtmFileError> {
        (0..n)
            .map(|i| {
                let t = c.token().ok_or_else(|| {
                    invalid(path, format!("the JPEG header ends in the {what} line"))
                })?;
                t.parse::<i64>().map_err(|_| {
                    invalid(
                        path,
                        format!(
                            "entry {i} of the {what} line is {:?}, not a whole number",
                            truncate(t)
                        ),
                    )
                })
            })
            .collect()
    };
    let transforms = table("transforms")?;
    let _motion_x = table("motion x")?;
    let _motion_y = table("motion y")?;
    let order = table("decode order")?;
    let refs = table("reference planes")?;
    let sizes = table("compressed sizes")?;
    let side = table("side-info sizes")?;
    c.end_line().ok_or_else(|| {
        invalid(
            path,
            "the JPEG header's last line has extra text or no newline",
        )
    })?;
    let mut pos = c.pos;
    let mut streams: Vec<&[u8]> = Vec::with_capacity(n);
    let mut side_info: Vec<&[u8]> = Vec::with_capacity(n);
    for i in 0..n {
        let (size, extra) = (sizes[i], side[i]);
        if size < 0 || extra < 0 || extra % 5 != 0 {
            return Err(invalid(
                path,
                format!("plane {i} declares {size} JPEG bytes and {extra} side-info bytes"),
            ));
        }
        let end = pos
            .checked_add(size as usize)
            .filter(|&e| e <= body.len())
            .ok_or_else(|| {
                invalid(
                    path,
                    format!("it is truncated inside the JPEG stream of plane {i}"),
                )
            })?;
        streams.push(&body[pos..end]);
        let side_end = end
            .checked_add(extra as usize)
            .filter(|&e| e <= body.len())
            .ok_or_else(|| {
                invalid(
                    path,
                    format!("it is truncated inside the side information of plane {i}"),
                )
            })?;
        side_info.push(&body[end..side_end]);
        pos = side_end;
    }
    let mut seen = vec![false; n];
    for &o in &order {
        let o = usize::try_from(o)
            .ok()
            .filter(|&o| o < n)
            .ok_or_else(|| invalid(path, "the decode order names a plane that does not exist"))?;
        if std::mem::replace(&mut seen[o], true) {
            return Err(invalid(path, "the decode order names a plane twice"));
        }
    }
    let mut planes: Vec<Option<Vec<u8>>> = vec![None; n];
    for &o in &order {
        let i = o as usize;
        let img = image::load_from_memory_with_format(streams[i], image::ImageFormat::Jpeg)
            .map_err(|e| {
                invalid(
                    path,
                    format!("the JPEG stream of plane {i} cannot be decoded ({e})"),
                )
            })?
            .to_luma8();
        if img.width() as usize != w || img.height() as usize != h {
            return Err(invalid(
                path,
                format!("plane {i} is {}x{}, not {w}x{h}", img.width(), img.height()),
            ));
        }
        let mut values = img.into_raw();
        if refs[i] >= 0 {
            let r = refs[i] as usize;
            let reference = planes.get(r).and_then(Option::as_ref).ok_or_else(|| {
                invalid(
                    path,
                    format!("plane {i} refers to plane {r}, which is not decoded before it"),
                )
            })?;
            let invert = transforms[i] & 1 == 1;
            for (v, &rv) in values.iter_mut().zip(reference) {
                let base = if invert {
                    255 - i32::from(rv)
                } else {
                    i32::from(rv)
                };
                *v = (i32::from(*v) - 128 + base).clamp(0, 255) as u8;
            }
        }
        // Side information: exact values for pixels the lossy path got wrong.
        for rec in side_info[i].chunks_exact(5) {
            let idx = u32::from_be_bytes([rec[0], rec[1], rec[2], rec[3]]) as usize;
            if idx >= pixels {
                return Err(invalid(
                    path,
                    format!("side information of plane {i} names pixel {idx}, outside the image"),
                ));
            }
            values[idx] = rec[4];
        }
        planes[i] = Some(values);
    }
    Ok(planes.into_iter().map(Option::unwrap_or_default).collect())
}

#[cfg(test)]
mod tests {
    use super::*;

    fn asymmetric(format: PtmFormat) -> PtmFit {
        // 16x3: the top-left pixel is bright, and a4 (the v term) grows to the right.
        let (w, h) = (16, 3);
        let sets = if format == PtmFormat::Rgb { 3 } else { 1 };
        let mut coefficients = vec![0f32; w * h * 6 * sets];
        for p in 0..w * h {
            for s in 0..sets {
                let c = &mut coefficients[(p * sets + s) * 6..(p * sets + s) * 6 + 6];
                c[4] = (p % w) as f32 * 4.0 - 30.0;
                c[5] = if p == 0 { 250.0 } else { 100.0 + s as f32 };
            }
        }
        PtmFit {
            width: w,
            height: h,
            format,
            coefficients,
            rgb: if format == PtmFormat::Lrgb {
                vec![[255.0, 128.0, 64.0]; w * h]
            } else {
                Vec::new()
            },
        }
    }

    #[test]
    fn rows_are_bottom_up_on_disk_and_v_keeps_its_sign() {
        let fit = asymmetric(PtmFormat::Lrgb);
        let bytes = encode(&fit, None).expect("encode");
        let (header, start) = parse_header(&bytes, Path::new("t.ptm")).expect("header");
        // The first pixel on disk is the bottom-left pixel: a5 = 100, not 250.
        let a5 = |byte: u8| (f32::from(byte) - header.biases[5] as f32) * header.scales[5];
        assert_eq!(a5(bytes[start + 5]), 100.0);
        // Top-left (image row 0) is the first pixel of the last disk row.
        let top_left = start + (2 * 16) * 6 + 5;
        assert_eq!(a5(bytes[top_left]), 250.0);
        let (_, back) = decode(&bytes, Path::new("t.ptm")).expect("decode");
        assert_eq!(
            back.coefficients, fit.coefficients,
            "integer coefficients survive exactly"
        );
        // Light from the top (v = +1) brightens the right side, where a4 > 0.
        let right = back.render_pixel(15, 0.0, 1.0)[0];
        let right_low = back.render_pixel(15, 0.0, -1.0)[0];
        assert!(right > right_low);
    }

    #[test]
    fn every_layout_round_trips() {
        for (format, jpeg) in [
            (PtmFormat::Lrgb, None),
            (PtmFormat::Rgb, None),
            (PtmFormat::Lrgb, Some(100)),
        ] {
            let fit = asymmetric(format);
            let bytes = encode(&fit, jpeg).expect("encode");
            let (header, back) = decode(&bytes, Path::new("t.ptm")).expect("decode");
            assert_eq!((back.width, back.height, back.format), (16, 3, format));
            let worst = back
                .coefficients
                .iter()
                .zip(&fit.coefficients)
                .map(|(a, b)| (a - b).abs())
                .fold(0.0, f32::max);
            let tolerance = if jpeg.is_some() { 4.0 } else { 0.0 };
            assert!(
                worst <= tolerance * header.scales.iter().copied().fold(1.0, f32::max),
                "{format:?} {jpeg:?}: {worst}"
            );
        }
        assert!(
            encode(
                &PtmFit {
                    width: 10,
                    ..asymmetric(PtmFormat::Lrgb)
                },
                Some(90)
            )
            .is_err(),
            "width not a multiple of 8"
        );
    }

    #[test]
    fn bad_files_are_clear_errors() {
        let good = encode(&asymmetric(PtmFormat::Lrgb), None).expect("encode");
        let p = Path::new("bad.ptm");
        let text = String::from_utf8_lossy(&good[..40]).into_owned();
        let cases: Vec<(Vec<u8>, &str)> = vec![
            (good[..good.len() - 10].to_vec(), "truncated"),
            ([good.clone(), vec![0; 7]].concat(), "size in the header"),
            (good.replacen_bytes(b"PTM_1.2", b"PTM_9.9"), "PTM_1.2"),
            (
                good.replacen_bytes(b"PTM_FORMAT_LRGB", b"PTM_FORMAT_WOW"),
                "PTM_FORMAT_WOW",
            ),
            (good.replacen_bytes(b"\n16\n", b"\nxx\n"), "width"),
            (Vec::new(), "empty"),
        ];
        let _ = text;
        for (bytes, needle) in cases {
            let e = decode(&bytes, p).expect_err(needle).to_string();
            assert!(
                e.starts_with("PTM file bad.ptm: ") && e.contains(needle),
                "{needle}: {e}"
            );
        }
    }

    trait Replace {
        fn replacen_bytes(&self, from: &[u8], to: &[u8]) -> Vec<u8>;
    }
    impl Replace for Vec<u8> {
        fn replacen_bytes(&self, from: &[u8], to: &[u8]) -> Vec<u8> {
            let i = self
                .windows(from.len())
                .position(|w| w == from)
                .expect("present");
            [&self[..i], to, &self[i + from.len()..]].concat()
        }
    }

    proptest::proptest! {
        #[test]
        fn decoder_never_panics(bytes in proptest::collection::vec(proptest::num::u8::ANY, 0..600)) {
            let _ = decode(&bytes, Path::new("f.ptm"));
        }

        #[test]
        fn mutated_files_never_panic(i in 0usize..1000, b in proptest::num::u8::ANY) {
            let mut bytes = encode(&asymmetric(PtmFormat::Lrgb), Some(90)).expect("encode");
            let i = i % bytes.len();
            bytes[i] = b;
            let _ = decode(&bytes, Path::new("f.ptm"));
        }
    }
}
