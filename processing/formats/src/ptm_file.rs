//! HP PTM 1.2 files: the writer (RGB, LRGB, and JPEG_LRGB in its simple
//! form or in HP's full form with reference planes) and the reader (RGB, LRGB, LUM, and the JPEG forms in full:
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

use wedgelight_processing::ptm::{PtmFit, PtmFormat};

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

/// The decode-order line HP's PTMfitter writes for JPEG_LRGB with reference
/// planes: each plane's position in the decoding sequence (planes 0 to 5 are
/// a0 to a5, 6 to 8 are red, green and blue).
pub const HP_DECODE_POSITIONS: [usize; 9] = [4, 8, 3, 0, 1, 7, 5, 2, 6];
/// HP's reference line beside [`HP_DECODE_POSITIONS`]: a1 is coded against
/// a5, a5 against a0, red and blue against green (-1: no reference).
pub const HP_REFERENCES: [i64; 9] = [-1, 5, -1, -1, -1, 0, 7, -1, 7];

/// How [`encode_with`] lays a file out.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default)]
pub struct EncodeOptions {
    /// JPEG_LRGB at this quality (1 to 100); `None`: the fit's raw layout.
    pub jpeg_quality: Option<u8>,
    /// JPEG only: HP's full form, with planes coded as differences from
    /// reference planes in HP's decode order ([`HP_DECODE_POSITIONS`],
    /// [`HP_REFERENCES`]); otherwise every plane stands alone in index order.
    pub references: bool,
}

/// The file's bytes for `fit`. `jpeg_quality` asks for JPEG_LRGB (LRGB fits
/// whose width is a multiple of 8), every plane standing alone.
pub fn encode(fit: &PtmFit, jpeg_quality: Option<u8>) -> Result<Vec<u8>, String> {
    encode_with(
        fit,
        &EncodeOptions {
            jpeg_quality,
            references: false,
        },
    )
}

/// The file's bytes for `fit`, laid out as `options` asks.
pub fn encode_with(fit: &PtmFit, options: &EncodeOptions) -> Result<Vec<u8>, String> {
    let (w, h) = (fit.width, fit.height);
    let pixels = w * h;
    let sets = match fit.format {
        PtmFormat::Lrgb => 1,
        PtmFormat::Rgb => 3,
    };
    if w == 0 || h == 0 || fit.coefficients.len() != 6 * sets * pixels {
        return Err("the fit's size and coefficients do not agree".into());
    }
    if options.references && options.jpeg_quality.is_none() {
        return Err("reference planes belong to the JPEG form: they need a JPEG quality".into());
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
    match (fit.format, options.jpeg_quality) {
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
            let q = q.clamp(1, 100);
            let (positions, refs) = if options.references {
                (HP_DECODE_POSITIONS, HP_REFERENCES)
            } else {
                (std::array::from_fn(|i| i), [-1; 9])
            };
            let coded = jpeg_encode_planes(&planes, w, h, q, &positions, &refs)?;
            let n = planes.len();
            let line = |v: &dyn Fn(usize) -> i64| {
                (0..n)
                    .map(|i| v(i).to_string())
                    .collect::<Vec<_>>()
                    .join(" ")
            };
            let mut out = header_text(FileFormat::JpegLrgb, w, h, &scales, &biases).into_bytes();
            out.extend(format!("{q}\n").bytes());
            out.extend(format!("{}\n", line(&|i| coded[i].transform)).bytes());
            out.extend(format!("{}\n", line(&|_| 0)).bytes()); // motion x
            out.extend(format!("{}\n", line(&|_| 0)).bytes()); // motion y
            out.extend(format!("{}\n", line(&|i| positions[i] as i64)).bytes());
            out.extend(format!("{}\n", line(&|i| refs[i])).bytes());
            out.extend(format!("{}\n", line(&|i| coded[i].stream.len() as i64)).bytes());
            out.extend(format!("{}\n", line(&|i| coded[i].side_info.len() as i64)).bytes());
            for c in &coded {
                out.extend(&c.stream);
                out.extend(&c.side_info);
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
    write_with(
        path,
        fit,
        &EncodeOptions {
            jpeg_quality,
            references: false,
        },
    )
}

/// Writes `fit` to `path` laid out as `options` asks (see [`encode_with`]).
pub fn write_with(path: &Path, fit: &PtmFit, options: &EncodeOptions) -> Result<(), PtmFileError> {
    let bytes = encode_with(fit, options).map_err(|m| invalid(path, m))?;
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
    // A coefficient is (byte - bias) * scale: a finite scale can still
    // overflow, and an infinite coefficient renders as NaN downstream.
    for (k, (&s, &b)) in scales.iter().zip(&biases).enumerate() {
        let reach = f64::from(s).abs() * f64::from(b).abs().max((255.0 - f64::from(b)).abs());
        if reach > f64::from(f32::MAX) {
            return Err(invalid(
                path,
                format!("coefficient {k} (scale {s}, bias {b}) reaches {reach:.1e}, past what a 32-bit float holds"),
            ));
        }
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

/// The largest PTM file read: an RGB PTM at the decoder's 65535-pixel side
/// limit would be larger, but no real one comes near (24 MP LRGB is 216 MB).
pub const MAX_PTM_FILE_BYTES: u64 = 4 << 30;

/// The bytes of a PTM file: a regular file within [`MAX_PTM_FILE_BYTES`]
/// (a device such as `/dev/zero` would be read until memory runs out).
pub fn read_bytes(path: &Path) -> Result<Vec<u8>, PtmFileError> {
    wedgelight_processing::small_file::read(path, MAX_PTM_FILE_BYTES).map_err(|e| {
        PtmFileError::Invalid {
            path: path.to_path_buf(),
            message: e.to_string(),
        }
    })
}

/// Reads a PTM file of any supported layout into a fit (rows top to bottom).
pub fn read(path: &Path) -> Result<(PtmHeader, PtmFit), PtmFileError> {
    let data = read_bytes(path)?;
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

/// One plane as written: its transform bits, JPEG stream and side information.
struct CodedPlane {
    transform: i64,
    stream: Vec<u8>,
    side_info: Vec<u8>,
}

fn jpeg_encode(plane: &[u8], w: usize, h: usize, quality: u8) -> Result<Vec<u8>, String> {
    let mut bytes = Vec::new();
    let (w32, h32) = (
        u32::try_from(w).map_err(|_| format!("a width of {w} is too large for JPEG"))?,
        u32::try_from(h).map_err(|_| format!("a height of {h} is too large for JPEG"))?,
    );
    image::codecs::jpeg::JpegEncoder::new_with_quality(&mut bytes, quality)
        .encode(plane, w32, h32, image::ExtendedColorType::L8)
        .map(|()| bytes)
        .map_err(|e| format!("JPEG encoding failed: {e}"))
}

/// A plane's greyscale JPEG stream as bytes, or why not (without the plane's name).
fn jpeg_decode(stream: &[u8], w: usize, h: usize) -> Result<Vec<u8>, String> {
    use image::ImageDecoder as _;
    // The decoder's messages may span lines; the sentence must not.
    let fail = |e: image::ImageError| {
        let text = e.to_string();
        format!(
            "cannot be decoded ({})",
            text.split_whitespace().collect::<Vec<_>>().join(" ")
        )
    };
    // The size from the stream's header first: a few bytes may claim
    // 65535x65535, and nothing is allocated for a size the PTM does not say.
    let (sw, sh) = image::codecs::jpeg::JpegDecoder::new(std::io::Cursor::new(stream))
        .map_err(fail)?
        .dimensions();
    if sw as usize != w || sh as usize != h {
        return Err(format!("is {sw}x{sh}, not {w}x{h}"));
    }
    // Through the reader, whose default limits (512 MB) hold the decode;
    // `DynamicImage::from_decoder` would allocate whatever the size says.
    let img = image::load_from_memory_with_format(stream, image::ImageFormat::Jpeg)
        .map_err(fail)?
        .to_luma8();
    Ok(img.into_raw())
}

/// What a residual of 128 stands for at a reference byte: the byte itself,
/// or `255 - byte` when the plane's transform sets the invert bit.
fn reference_base(reference: u8, invert: bool) -> i32 {
    if invert {
        255 - i32::from(reference)
    } else {
        i32::from(reference)
    }
}

/// Residuals to values against a decoded reference plane, in place.
fn add_reference(values: &mut [u8], reference: &[u8], invert: bool) {
    for (v, &rv) in values.iter_mut().zip(reference) {
        *v = (i32::from(*v) - 128 + reference_base(rv, invert)).clamp(0, 255) as u8;
    }
}

/// Codes `planes` (disk order) as JPEG streams in the order `positions`
/// gives, each against its reference in `refs`. Closed loop: a residual is
/// taken against the reference as a reader decodes it (JPEG losses and side
/// information included), so errors do not accumulate along the chain.
/// Pixels whose residual falls outside a byte go in the side information,
/// exactly.
fn jpeg_encode_planes(
    planes: &[Vec<u8>],
    w: usize,
    h: usize,
    quality: u8,
    positions: &[usize],
    refs: &[i64],
) -> Result<Vec<CodedPlane>, String> {
    let n = planes.len();
    let order: Vec<i64> = positions.iter().map(|&p| p as i64).collect();
    let sequence = decode_sequence(&order, refs)?;
    let referenced = |i: usize| refs.contains(&(i as i64));
    let mut decoded: Vec<Option<Vec<u8>>> = vec![None; n];
    let mut coded: Vec<Option<CodedPlane>> = (0..n).map(|_| None).collect();
    for &i in &sequence {
        let values = &planes[i];
        let base = usize::try_from(refs[i])
            .ok()
            .and_then(|r| decoded.get(r).cloned().flatten());
        let (plane, reconstructed) = match base {
            None => {
                let stream = jpeg_encode(values, w, h, quality)?;
                let back = if referenced(i) {
                    Some(jpeg_decode(&stream, w, h).map_err(|e| format!("our own JPEG {e}"))?)
                } else {
                    None
                };
                let plane = CodedPlane {
                    transform: 0,
                    stream,
                    side_info: Vec::new(),
                };
                (plane, back)
            }
            Some(base) => {
                // A plane that runs against its reference leaves smaller residuals inverted.
                let cost = |invert: bool| -> u64 {
                    values
                        .iter()
                        .zip(&base)
                        .map(|(&v, &b)| {
                            u64::from((i32::from(v) - reference_base(b, invert)).unsigned_abs())
                        })
                        .sum()
                };
                let invert = cost(true) < cost(false);
                let residual: Vec<u8> = values
                    .iter()
                    .zip(&base)
                    .map(|(&v, &b)| {
                        (i32::from(v) - reference_base(b, invert) + 128).clamp(0, 255) as u8
                    })
                    .collect();
                let stream = jpeg_encode(&residual, w, h, quality)?;
                let mut back =
                    jpeg_decode(&stream, w, h).map_err(|e| format!("our own JPEG {e}"))?;
                add_reference(&mut back, &base, invert);
                let mut side_info = Vec::new();
                for (d, (&v, &b)) in values.iter().zip(&base).enumerate() {
                    let r = i32::from(v) - reference_base(b, invert) + 128;
                    if !(0..=255).contains(&r) {
                        let index = u32::try_from(d).map_err(|_| {
                            "the image has too many pixels for side information".to_owned()
                        })?;
                        side_info.extend(index.to_be_bytes());
                        side_info.push(v);
                        back[d] = v;
                    }
                }
                let plane = CodedPlane {
                    transform: i64::from(invert),
                    stream,
                    side_info,
                };
                (plane, Some(back))
            }
        };
        decoded[i] = reconstructed;
        coded[i] = Some(plane);
    }
    Ok(coded.into_iter().flatten().collect())
}

/// The order the planes decode in, from the decode-order line. HP's
/// PTMfitter writes each plane's position in the sequence (`4 8 3 0 1 7 5 2 6`
/// decodes plane 3 first); a writer that wrote the sequence itself is read
/// that way when only that reading decodes every reference before its use.
fn decode_sequence(order: &[i64], refs: &[i64]) -> Result<Vec<usize>, String> {
    let n = order.len();
    let listed: Vec<usize> = order
        .iter()
        .map(|&o| usize::try_from(o).ok().filter(|&o| o < n))
        .collect::<Option<_>>()
        .ok_or("the decode order names a plane that does not exist")?;
    let mut seen = vec![false; n];
    for &o in &listed {
        if std::mem::replace(&mut seen[o], true) {
            return Err("the decode order names a plane twice".into());
        }
    }
    let reference = |i: usize| usize::try_from(refs.get(i).copied().unwrap_or(-1)).ok();
    for i in 0..n {
        if let Some(r) = reference(i).filter(|&r| r >= n) {
            return Err(format!(
                "plane {i} refers to plane {r}, which does not exist"
            ));
        }
    }
    let mut from_positions = vec![0; n];
    for (plane, &position) in listed.iter().enumerate() {
        from_positions[position] = plane;
    }
    // The first plane whose reference is not decoded before it.
    let unmet = |sequence: &[usize]| -> Option<(usize, usize)> {
        let mut done = vec![false; n];
        for &i in sequence {
            if let Some(r) = reference(i).filter(|&r| !done[r]) {
                return Some((i, r));
            }
            done[i] = true;
        }
        None
    };
    match unmet(&from_positions) {
        None => Ok(from_positions),
        Some(_) if unmet(&listed).is_none() => Ok(listed),
        Some((i, r)) => Err(format!(
            "plane {i} refers to plane {r}, which is decoded after it whether the decode-order line gives each plane's position or the sequence itself"
        )),
    }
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
    let sequence = decode_sequence(&order, &refs).map_err(|m| invalid(path, m))?;
    let mut planes: Vec<Option<Vec<u8>>> = vec![None; n];
    for &i in &sequence {
        let mut values = jpeg_decode(streams[i], w, h)
            .map_err(|e| invalid(path, format!("the JPEG stream of plane {i} {e}")))?;
        if let Ok(r) = usize::try_from(refs[i]) {
            // `decode_sequence` put plane r before plane i.
            let reference = planes.get(r).and_then(Option::as_ref).ok_or_else(|| {
                invalid(
                    path,
                    format!("plane {i} refers to plane {r}, which is not decoded before it"),
                )
            })?;
            add_reference(&mut values, reference, transforms[i] & 1 == 1);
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

    /// 64x32 LRGB with smooth, correlated planes, as real fits have: a5 and
    /// a1 follow a0, red follows green and blue runs against it; a bright patch where a5
    /// runs far from a0 leaves residuals outside a byte (side information).
    fn textured() -> PtmFit {
        let (w, h) = (64, 32);
        let mut coefficients = vec![0f32; w * h * 6];
        let mut rgb = vec![[0f32; 3]; w * h];
        for p in 0..w * h {
            let (x, y) = ((p % w) as f32, (p / w) as f32);
            let shade = 60.0 + 40.0 * (x / 9.0).sin() + 30.0 * (y / 6.0).cos();
            let c = &mut coefficients[p * 6..p * 6 + 6];
            c[0] = -0.4 * shade + 5.0 * (y / 3.0).sin();
            c[1] = -0.5 * shade + 3.0 * (x / 4.0).cos();
            c[2] = 8.0 * ((x + y) / 11.0).sin();
            c[3] = 0.3 * shade - 20.0;
            c[4] = -0.2 * shade + 10.0 * (x / 13.0).cos();
            c[5] = if (40..48).contains(&(p % w)) && (8..16).contains(&(p / w)) {
                250.0
            } else {
                shade + 50.0
            };
            let g = 120.0 + 60.0 * (x / 15.0).sin() * (y / 10.0).cos();
            rgb[p] = [g * 0.9 + 20.0, g, 250.0 - g * 0.8];
        }
        PtmFit {
            width: w,
            height: h,
            format: PtmFormat::Lrgb,
            coefficients,
            rgb,
        }
    }

    /// The header lines after the JPEG quality: transforms, motion x and y,
    /// decode order, references, sizes, side-info sizes.
    fn jpeg_lines(bytes: &[u8]) -> Vec<String> {
        let text = String::from_utf8_lossy(&bytes[..bytes.len().min(2000)]).into_owned();
        text.lines().skip(7).take(7).map(str::to_owned).collect()
    }

    /// Per plane byte (quantised) mean and worst error of `back` against `fit`.
    fn byte_errors(fit: &PtmFit, back: &PtmFit, scales: &[f32; 6]) -> (f64, f64) {
        let (mut sum, mut worst, mut n) = (0.0f64, 0.0f64, 0usize);
        for (i, (a, b)) in back.coefficients.iter().zip(&fit.coefficients).enumerate() {
            // The original quantised to a whole number of scale steps.
            let step = f64::from(scales[i % 6]);
            let e = (f64::from(*a) - (f64::from(*b) / step).round() * step).abs() / step;
            sum += e;
            worst = worst.max(e);
            n += 1;
        }
        for (a, b) in back.rgb.iter().zip(&fit.rgb) {
            for c in 0..3 {
                let e = f64::from((a[c] - b[c].round()).abs());
                sum += e;
                worst = worst.max(e);
                n += 1;
            }
        }
        (sum / n as f64, worst)
    }

    #[test]
    fn decode_order_is_each_planes_position_or_else_the_sequence() {
        let hp: Vec<i64> = HP_DECODE_POSITIONS.iter().map(|&p| p as i64).collect();
        let hp_sequence = vec![3, 4, 7, 2, 0, 6, 8, 5, 1];
        assert_eq!(
            decode_sequence(&hp, &HP_REFERENCES),
            Ok(hp_sequence.clone())
        );
        // A writer that wrote the sequence itself: only that reading holds.
        let listed: Vec<i64> = hp_sequence.iter().map(|&p| p as i64).collect();
        assert_eq!(decode_sequence(&listed, &HP_REFERENCES), Ok(hp_sequence));
        // The identity is the same under both.
        let identity: Vec<i64> = (0..9).collect();
        assert_eq!(
            decode_sequence(&identity, &[-1, 0, 1, 2, 3, 4, 5, 6, 7]),
            Ok((0..9).collect())
        );
        // Plane 1 and plane 5 refer to each other: no reading decodes both.
        let cycle = [-1, 5, -1, -1, -1, 1, 7, -1, 7];
        let e = decode_sequence(&hp, &cycle).expect_err("cycle");
        assert!(
            e.starts_with("plane 5 refers to plane 1, which is decoded after it whether"),
            "{e}"
        );
        let e = decode_sequence(&identity, &[-1, 9, -1, -1, -1, -1, -1, -1, -1]).expect_err("9");
        assert!(
            e.contains("plane 1 refers to plane 9, which does not exist"),
            "{e}"
        );
        assert!(decode_sequence(&[0, 0, 1], &[-1; 3]).is_err());
        assert!(decode_sequence(&[0, 3, 1], &[-1; 3]).is_err());
    }

    #[test]
    fn the_full_form_decodes_within_jpeg_error_of_the_fit() {
        let fit = textured();
        let p = Path::new("full.ptm");
        let simple = encode(&fit, Some(90)).expect("simple");
        let full = encode_with(
            &fit,
            &EncodeOptions {
                jpeg_quality: Some(90),
                references: true,
            },
        )
        .expect("full");
        let lines = jpeg_lines(&full);
        assert_eq!(lines[3], "4 8 3 0 1 7 5 2 6", "{lines:?}");
        assert_eq!(lines[4], "-1 5 -1 -1 -1 0 7 -1 7", "{lines:?}");
        // Blue runs against green: it is coded inverted (255 - reference); red is not.
        assert_eq!(lines[0], "0 0 0 0 0 0 0 0 1", "{lines:?}");
        // The bright patch puts pixels of a5 (against a0) in the side information.
        let side: Vec<usize> = lines[6]
            .split(' ')
            .map(|t| t.parse().expect("size"))
            .collect();
        assert!(side[5] >= 5 * 64, "{side:?}");
        let (h_simple, from_simple) = decode(&simple, p).expect("simple decodes");
        let (h_full, from_full) = decode(&full, p).expect("full decodes");
        assert_eq!(h_full.scales, h_simple.scales);
        let (simple_mean, simple_worst) = byte_errors(&fit, &from_simple, &h_simple.scales);
        let (full_mean, full_worst) = byte_errors(&fit, &from_full, &h_full.scales);
        println!(
            "quality 90, byte errors: simple form mean {simple_mean:.3} worst {simple_worst}, full form mean {full_mean:.3} worst {full_worst}; sizes {} and {} bytes",
            simple.len(),
            full.len()
        );
        assert!(
            full_mean <= simple_mean * 1.5 + 0.25,
            "{full_mean} vs {simple_mean}"
        );
        assert!(
            full_worst <= simple_worst * 2.0 + 2.0,
            "{full_worst} vs {simple_worst}"
        );
        // Inside the patch a5 is exact: the side information, not the JPEG.
        let a5 = |f: &PtmFit, x: usize, y: usize| f.coefficients[(y * 64 + x) * 6 + 5];
        for (x, y) in [(40, 8), (44, 12), (47, 15)] {
            assert_eq!(a5(&from_full, x, y), a5(&fit, x, y).round());
        }
        // The same file with its order line as the sequence itself reads the same.
        let as_sequence = full.replacen_bytes(b"\n4 8 3 0 1 7 5 2 6\n", b"\n3 4 7 2 0 6 8 5 1\n");
        let (_, again) = decode(&as_sequence, p).expect("sequence reading");
        assert_eq!(again.coefficients, from_full.coefficients);
        assert_eq!(again.rgb, from_full.rgb);
        assert!(
            encode_with(
                &fit,
                &EncodeOptions {
                    jpeg_quality: None,
                    references: true
                }
            )
            .is_err(),
            "references without JPEG"
        );
    }

    #[test]
    fn hostile_scales_and_streams_are_one_sentence_before_any_allocation() {
        let p = Path::new("bad.ptm");
        // A finite scale whose coefficients overflow f32 (they would render NaN).
        let mut bytes = header_text(
            FileFormat::Lrgb,
            2,
            1,
            &[3e38, 1.0, 1.0, 1.0, 1.0, 1.0],
            &[-1000, 0, 0, 0, 0, 0],
        )
        .into_bytes();
        bytes.extend([255u8; 18]);
        let e = decode(&bytes, p).expect_err("overflow").to_string();
        assert!(
            e.starts_with("PTM file bad.ptm: coefficient 0 (scale 3") && e.contains("32-bit float"),
            "{e}"
        );
        let full = encode_with(
            &textured(),
            &EncodeOptions {
                jpeg_quality: Some(80),
                references: false,
            },
        )
        .expect("jpeg");
        // Plane 0's stream claims 65535x65535: refused by its header's size.
        let sof = full
            .windows(2)
            .position(|w| w == [0xFF, 0xC0])
            .expect("a baseline frame header");
        let mut huge = full.clone();
        huge[sof + 5..sof + 9].copy_from_slice(&[0xFF, 0xFF, 0xFF, 0xFF]);
        let e = decode(&huge, p).expect_err("huge").to_string();
        assert!(e.contains("plane 0 is 65535x65535, not 64x32"), "{e}");
        // The PTM's header agreeing with every stream's lie: the decoder's
        // memory limit refuses it, nothing near 4 GB is allocated.
        let mut agreed = full.replacen_bytes(b"\n64\n32\n", b"\n65535\n65535\n");
        let mut from = 0;
        while let Some(at) = agreed[from..].windows(2).position(|w| w == [0xFF, 0xC0]) {
            let sof = from + at;
            agreed[sof + 5..sof + 9].copy_from_slice(&[0xFF, 0xFF, 0xFF, 0xFF]);
            from = sof + 9;
        }
        let e = decode(&agreed, p).expect_err("agreed").to_string();
        assert!(e.contains("cannot be decoded"), "{e}");
        // A stream cut short inside its declared size: the decoder's
        // message, on one line.
        let sizes = jpeg_lines(&full)[5].clone();
        let first = sizes.split(' ').next().expect("a size");
        let cut = full.replacen_bytes(
            format!("\n{sizes}\n").as_bytes(),
            format!("\n40{}\n", &sizes[first.len()..]).as_bytes(),
        );
        let e = decode(&cut, p).expect_err("cut").to_string();
        assert!(
            e.contains("plane 0 cannot be decoded") && !e.contains('\n'),
            "{e}"
        );
    }

    #[test]
    fn references_wrong_under_both_readings_are_one_sentence() {
        let full = encode_with(
            &textured(),
            &EncodeOptions {
                jpeg_quality: Some(80),
                references: true,
            },
        )
        .expect("full");
        let bad = full.replacen_bytes(b"\n-1 5 -1 -1 -1 0 7 -1 7\n", b"\n-1 5 -1 -1 -1 1 7 -1 7\n");
        let e = decode(&bad, Path::new("bad.ptm"))
            .expect_err("cycle")
            .to_string();
        assert_eq!(
            e,
            "PTM file bad.ptm: plane 5 refers to plane 1, which is decoded after it whether the decode-order line gives each plane's position or the sequence itself"
        );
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

        #[test]
        fn decode_sequence_never_panics_and_honours_references(
            order in proptest::collection::vec(-2i64..12, 0..12),
            refs in proptest::collection::vec(-2i64..12, 0..12),
        ) {
            if let Ok(sequence) = decode_sequence(&order, &refs) {
                let mut sorted = sequence.clone();
                sorted.sort_unstable();
                proptest::prop_assert_eq!(sorted, (0..order.len()).collect::<Vec<_>>());
                for (at, &i) in sequence.iter().enumerate() {
                    if let Some(r) = refs.get(i).and_then(|&r| usize::try_from(r).ok()) {
                        proptest::prop_assert!(sequence[..at].contains(&r));
                    }
                }
            }
        }

        #[test]
        fn garbled_order_and_reference_lines_never_panic(
            order in proptest::collection::vec(proptest::sample::select(b"0123456789-- x\n".to_vec()), 0..30),
            refs in proptest::collection::vec(proptest::sample::select(b"0123456789-- x\n".to_vec()), 0..30),
            cut in 0usize..4000,
        ) {
            let full = encode_with(
                &textured(),
                &EncodeOptions { jpeg_quality: Some(50), references: true },
            )
            .expect("full");
            let garbled = full
                .replacen_bytes(b"4 8 3 0 1 7 5 2 6", &order)
                .replacen_bytes(b"-1 5 -1 -1 -1 0 7 -1 7", &refs);
            let _ = decode(&garbled, Path::new("f.ptm"));
            let _ = decode(&garbled[..cut.min(garbled.len())], Path::new("f.ptm"));
            let _ = decode(&full[..cut.min(full.len())], Path::new("f.ptm"));
        }
    }
}
