//! The image stack: one image per light, held compactly for per-pixel solving.
//!
//! Layout: pixels in raster order are grouped into tiles of [`TILE_PIXELS`];
//! inside a tile, samples are ordered `[pixel][light][channel]`, so all of a
//! pixel's measurements are one contiguous run (768 bytes for 256 RGB 8-bit
//! lights), and samples keep the images' own bit depth (no f64, no f32 for
//! 8-bit input): 256 RGB 8-bit images of 1600x1200 take 1.0x their raw size.

use std::path::{Path, PathBuf};

use image::DynamicImage;
use rayon::prelude::*;

use crate::progress::Progress;
pub use crate::transfer::Decoding;
use crate::transfer::{CodeTable, Transfer};

/// Samples at one value needed before it counts as a clipping plateau.
pub const PLATEAU_MIN_SAMPLES: u64 = 64;

/// Pixels per tile (the unit of parallel work). 64 RGB pixels x 256 lights of 8 bits is 48 KiB.
pub const TILE_PIXELS: usize = 64;

/// How samples are stored.
#[derive(Debug, Clone, Copy, PartialEq, Eq, serde::Serialize, serde::Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum SampleDepth {
    U8,
    U16,
    F32,
}

impl SampleDepth {
    /// The largest value a sample can take: the sensor's full scale.
    #[must_use]
    pub fn full_scale(self) -> f32 {
        match self {
            Self::U8 => 255.0,
            Self::U16 => 65535.0,
            Self::F32 => f32::INFINITY,
        }
    }

    #[must_use]
    pub fn bytes(self) -> usize {
        match self {
            Self::U8 => 1,
            Self::U16 => 2,
            Self::F32 => 4,
        }
    }

    #[must_use]
    pub fn bits(self) -> u32 {
        match self {
            Self::U8 => 8,
            Self::U16 => 16,
            Self::F32 => 32,
        }
    }
}

/// Samples of the stack in tiled layout.
#[derive(Debug, Clone)]
pub enum StackData {
    U8(Vec<u8>),
    U16(Vec<u16>),
    F32(Vec<f32>),
}

/// Borrowed samples in tiled layout.
#[derive(Debug, Clone, Copy)]
pub enum Samples<'a> {
    U8(&'a [u8]),
    U16(&'a [u16]),
    F32(&'a [f32]),
}

impl Samples<'_> {
    #[must_use]
    pub fn len(&self) -> usize {
        match self {
            Self::U8(v) => v.len(),
            Self::U16(v) => v.len(),
            Self::F32(v) => v.len(),
        }
    }

    #[must_use]
    pub fn is_empty(&self) -> bool {
        self.len() == 0
    }

    #[must_use]
    pub fn depth(&self) -> SampleDepth {
        match self {
            Self::U8(_) => SampleDepth::U8,
            Self::U16(_) => SampleDepth::U16,
            Self::F32(_) => SampleDepth::F32,
        }
    }
}

/// A stack seen through borrowed samples: what the solvers work on, so a
/// stack held elsewhere (across the plugin boundary) is solved without a copy.
#[derive(Debug, Clone, Copy)]
pub struct StackView<'a> {
    width: usize,
    height: usize,
    channels: usize,
    count: usize,
    samples: Samples<'a>,
    saturation_level: f32,
    /// 8-bit codes of non-linear frames: their linear values.
    table: Option<&'a CodeTable>,
}

impl<'a> StackView<'a> {
    /// A view of tiled samples ([`TILE_PIXELS`] pixels a tile,
    /// `[pixel][light][channel]` inside). `None` if the sizes do not add up.
    #[must_use]
    pub fn new(
        width: usize,
        height: usize,
        channels: usize,
        count: usize,
        samples: Samples<'a>,
        saturation_level: f32,
    ) -> Option<Self> {
        let tiles = (width.checked_mul(height)?).div_ceil(TILE_PIXELS);
        let expected = tiles
            .checked_mul(TILE_PIXELS)?
            .checked_mul(count)?
            .checked_mul(channels)?;
        (width > 0
            && height > 0
            && matches!(channels, 1 | 3)
            && samples.len() == expected
            && !saturation_level.is_nan())
        .then_some(Self {
            width,
            height,
            channels,
            count,
            samples,
            saturation_level,
            table: None,
        })
    }

    /// The view with its 8-bit codes read through `table` (one entry per
    /// channel); the saturation level is then in linear units. `None` if
    /// the samples are not 8-bit or the table has other channels.
    #[must_use]
    pub fn with_table(self, table: &'a CodeTable) -> Option<Self> {
        (matches!(self.samples, Samples::U8(_)) && table.channels().len() == self.channels)
            .then_some(Self {
                table: Some(table),
                ..self
            })
    }

    /// The linear values of the codes, when the samples are codes of
    /// non-linear frames ([`crate::transfer::Decoding::code_table`]).
    /// Readers that need light look samples up here; the PTM and HSH fits
    /// take the codes as they are.
    #[must_use]
    pub fn table(&self) -> Option<&'a CodeTable> {
        self.table
    }

    /// The full scale of the linear values: 65535 for codes read through a table.
    #[must_use]
    pub fn linear_full_scale(&self) -> f32 {
        if self.table.is_some() {
            SampleDepth::U16.full_scale()
        } else {
            self.depth().full_scale()
        }
    }

    /// Rows `rows` of the view (their first pixel on a tile boundary, as
    /// their last unless it is the view's) linearised into 16 bits, when its
    /// samples are codes read through a table: what a solver plugin takes
    /// (the C ABI carries linear samples). `None` otherwise.
    #[must_use]
    pub fn linearised_rows(&self, rows: std::ops::Range<usize>) -> Option<LinearRows> {
        let (Samples::U8(codes), Some(table)) = (self.samples, self.table) else {
            return None;
        };
        let (w, ch) = (self.width, self.channels);
        let (first, end) = (rows.start * w, rows.end.min(self.height) * w);
        if rows.is_empty()
            || first % TILE_PIXELS != 0
            || (end % TILE_PIXELS != 0 && end != w * self.height)
        {
            return None;
        }
        let tile_len = self.tile_len();
        let span = first / TILE_PIXELS * tile_len..end.div_ceil(TILE_PIXELS) * tile_len;
        let codes = codes.get(span)?;
        let mut samples = vec![0u16; codes.len()];
        // A table value is an integer in 0..=65535 (`Transfer::lut_u16`).
        samples
            .par_chunks_mut(ch * 4096)
            .zip(codes.par_chunks(ch * 4096))
            .for_each(|(o, i)| {
                for (o, px) in o.chunks_exact_mut(ch).zip(i.chunks_exact(ch)) {
                    for (c, (o, &x)) in o.iter_mut().zip(px).enumerate() {
                        *o = table.get(c, x) as u16;
                    }
                }
            });
        Some(LinearRows {
            width: w,
            height: rows.end.min(self.height) - rows.start,
            channels: ch,
            count: self.count,
            samples,
            saturation_level: self.saturation_level,
        })
    }

    #[must_use]
    pub fn width(&self) -> usize {
        self.width
    }
    #[must_use]
    pub fn height(&self) -> usize {
        self.height
    }
    #[must_use]
    pub fn channels(&self) -> usize {
        self.channels
    }
    /// Number of images, one per light.
    #[must_use]
    pub fn len(&self) -> usize {
        self.count
    }
    #[must_use]
    pub fn is_empty(&self) -> bool {
        self.count == 0
    }
    #[must_use]
    pub fn depth(&self) -> SampleDepth {
        self.samples.depth()
    }
    #[must_use]
    pub fn samples(&self) -> Samples<'a> {
        self.samples
    }
    #[must_use]
    pub fn pixel_count(&self) -> usize {
        self.width * self.height
    }
    #[must_use]
    pub fn tile_count(&self) -> usize {
        self.pixel_count().div_ceil(TILE_PIXELS)
    }
    /// Samples per tile.
    #[must_use]
    pub fn tile_len(&self) -> usize {
        TILE_PIXELS * self.count * self.channels
    }
    /// See [`ImageStack::saturation_level`].
    #[must_use]
    pub fn saturation_level(&self) -> f32 {
        self.saturation_level
    }
}

/// Rows of a stack of codes, linearised into 16 bits ([`StackView::linearised_rows`]).
#[derive(Debug)]
pub struct LinearRows {
    width: usize,
    height: usize,
    channels: usize,
    count: usize,
    samples: Vec<u16>,
    saturation_level: f32,
}

impl LinearRows {
    #[must_use]
    pub fn view(&self) -> StackView<'_> {
        StackView {
            width: self.width,
            height: self.height,
            channels: self.channels,
            count: self.count,
            samples: Samples::U16(&self.samples),
            saturation_level: self.saturation_level,
            table: None,
        }
    }
}

/// A stack of equally sized images, one per light.
#[derive(Debug, Clone)]
pub struct ImageStack {
    width: usize,
    height: usize,
    channels: usize,
    count: usize,
    depth: SampleDepth,
    data: StackData,
    /// Largest sample value seen, and how many samples had it: lets the
    /// solver find the clipping level of cameras that clip below full scale.
    max_sample: f32,
    samples_at_max: u64,
    /// A band of a larger stack takes the whole stack's level (see [`crate::bands`]).
    fixed_saturation: Option<f32>,
    /// 8-bit codes of non-linear frames: their linear values.
    table: Option<CodeTable>,
}

/// Why a stack cannot be built. Every variant names the file.
#[derive(Debug, thiserror::Error)]
pub enum StackError {
    #[error("no images were given")]
    Empty,
    #[error("image {0} cannot be opened: {1}")]
    Open(PathBuf, String),
    #[error("image {0} is truncated, corrupt or not an image ({1})")]
    Decode(PathBuf, String),
    #[error("image {0} is cut short or damaged: {1}")]
    Damaged(PathBuf, String),
    #[error("image {path} would take {} to decode ({claim}), more than the memory limit of {}; the file is damaged or lies about its size", crate::bands::format_bytes(*.need_bytes), crate::bands::format_bytes(*.limit_bytes))]
    OverBudget {
        path: PathBuf,
        claim: String,
        need_bytes: u64,
        limit_bytes: u64,
    },
    #[error("image {path} is {found}, but the first image is {expected}; every image of a stack must have the same size")]
    SizeMismatch {
        path: PathBuf,
        found: String,
        expected: String,
    },
    #[error("image {path} is {found}, but the first image is {expected}; every image of a stack must have the same channels and bit depth")]
    FormatMismatch {
        path: PathBuf,
        found: String,
        expected: String,
    },
    #[error("image {0} has a pixel format that is not supported ({1}); use grey or RGB at 8 or 16 bits, or float")]
    Unsupported(PathBuf, String),
    #[error("RAW file {0} is from a camera or mode the RAW decoder does not support ({1}); convert it to DNG (Adobe DNG Converter or dnglab) and process that")]
    RawUnsupported(PathBuf, String),
    #[error("the stack would need {:.1} GiB of memory{}", *.0 as f64 / 1073741824.0, .1.map_or(String::new(), |t| format!(", but this machine has {:.1} GiB", t as f64 / 1073741824.0)))]
    TooLarge(u128, Option<u64>),
    /// Only from a band store's own reads, which name the scratch file.
    #[error("a run of stored samples holds {found} bytes where the band has {expected}")]
    RunLength { found: usize, expected: usize },
    #[error("cancelled")]
    Cancelled,
}

/// The saturation rule of [`ImageStack::saturation_level`], from the
/// largest sample of a whole stack, how many samples had it, and how many
/// samples there are: shared by in-memory stacks and banded ones.
#[must_use]
pub fn saturation_level(
    depth: SampleDepth,
    max_sample: f32,
    samples_at_max: u64,
    total_samples: u64,
) -> f32 {
    let full = depth.full_scale();
    if !full.is_finite() {
        return f32::INFINITY;
    }
    let total = total_samples.max(1) as f64;
    let plateau = samples_at_max >= PLATEAU_MIN_SAMPLES && samples_at_max as f64 / total > 1e-5;
    let top = if plateau && max_sample > 0.0 && max_sample < full {
        max_sample
    } else {
        full
    };
    top - (0.005 * top).max(1.0)
}

/// What one decode may allocate. Every frame, white-sheet image and mask is
/// decoded under these limits, which follow `--memory-limit`, so that a
/// file that lies about its size is refused from its header instead of
/// exhausting memory (an allocation failure aborts the process).
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct DecodeLimits {
    /// The most bytes the decoded pixels of one image may take: no frame
    /// can be processed within a budget that one frame alone exceeds.
    pub max_image_bytes: u64,
}

impl DecodeLimits {
    #[must_use]
    pub fn new(max_image_bytes: u64) -> Self {
        Self { max_image_bytes }
    }

    /// Half of this machine's memory (1 GiB where it is unknown): for
    /// callers without a budget of their own.
    #[must_use]
    pub fn machine() -> Self {
        Self::new(total_memory().map_or(1 << 30, |m| m / 2))
    }

    /// The image crate's limits for one decode.
    #[must_use]
    pub fn image_limits(&self) -> image::Limits {
        let side = u32::try_from(crate::headers::MAX_SIDE_PX).unwrap_or(u32::MAX);
        let mut l = image::Limits::default();
        l.max_alloc = Some(self.max_image_bytes);
        l.max_image_width = Some(side);
        l.max_image_height = Some(side);
        l
    }

    fn check(
        &self,
        path: &Path,
        claim: impl FnOnce() -> String,
        need_bytes: u64,
    ) -> Result<(), StackError> {
        if need_bytes > self.max_image_bytes {
            return Err(StackError::OverBudget {
                path: path.to_path_buf(),
                claim: claim(),
                need_bytes,
                limit_bytes: self.max_image_bytes,
            });
        }
        Ok(())
    }
}

impl DecodeLimits {
    /// A RAW frame's claim: its sides capped, its decode within the limit.
    pub(crate) fn check_raw(
        &self,
        path: &Path,
        width: u64,
        height: u64,
        need_bytes: u64,
    ) -> Result<(), StackError> {
        let side = crate::headers::MAX_SIDE_PX;
        if width > side || height > side {
            return Err(StackError::Damaged(
                path.to_path_buf(),
                format!("it claims {width}x{height} pixels, more than the {side} a side that any camera makes"),
            ));
        }
        self.check(path, || format!("{width}x{height} RAW"), need_bytes)
    }
}

impl Default for DecodeLimits {
    fn default() -> Self {
        Self::machine()
    }
}

/// What an image's header claims, read without decoding a pixel.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct Header {
    /// `PNG`, `JPEG`, `TIFF`, `EXR`, `RAW` or `image`.
    pub format: &'static str,
    /// The size and format the stack gets (for RAW: the sensor's, before cropping).
    pub info: ImageInfo,
    /// What the decoder allocates for the pixels (alpha included).
    pub decode_bytes: u64,
}

/// Reads what an image claims from its container alone (PNG chunks, JPEG
/// markers, TIFF IFDs, or the decoder's header), and refuses a claim its
/// data cannot hold (a file cut short, or one that lies about its size) or
/// one that `limits` cannot decode, naming the file.
pub fn read_header(path: &Path, limits: &DecodeLimits) -> Result<Header, StackError> {
    use std::io::Read as _;
    let open = |e: std::io::Error| StackError::Open(path.to_path_buf(), e.to_string());
    let damaged = |why: String| StackError::Damaged(path.to_path_buf(), why);
    if crate::raw::is_raw(path) {
        return crate::raw::header(path, limits);
    }
    let mut file = std::fs::File::open(path).map_err(open)?;
    let file_bytes = file.metadata().map_err(open)?.len();
    let mut head = [0u8; 8];
    let n = file.read(&mut head).map_err(open)?;
    let format = crate::transfer::sniff(&head[..n]);
    let mut file = std::io::BufReader::new(file);
    let header = match format {
        "PNG" => {
            use std::io::Seek as _;
            file.rewind().map_err(open)?;
            let p = crate::headers::png_layout(file.get_mut()).map_err(damaged)?;
            crate::headers::png_plausible(&p).map_err(damaged)?;
            let channels = if matches!(p.colour_type, 0 | 4) { 1 } else { 3 };
            let depth = if p.bit_depth == 16 {
                SampleDepth::U16
            } else {
                SampleDepth::U8
            };
            // A palette may carry transparency: its pixels decode to RGBA.
            let decoded_channels = match p.colour_type {
                0 => 1,
                4 => 2,
                2 => 3,
                _ => 4,
            };
            Header {
                format,
                info: ImageInfo {
                    width: p.width as usize,
                    height: p.height as usize,
                    channels,
                    depth,
                },
                decode_bytes: u64::from(p.width)
                    * u64::from(p.height)
                    * decoded_channels
                    * depth.bytes() as u64,
            }
        }
        "JPEG" => {
            use std::io::Seek as _;
            file.rewind().map_err(open)?;
            let tags = crate::transfer::jpeg_tags(&mut file).map_err(damaged)?;
            let frame = tags
                .frame
                .ok_or_else(|| damaged("its header has no frame (SOF) segment".to_owned()))?;
            crate::headers::jpeg_plausible(&frame, file_bytes).map_err(damaged)?;
            let channels = if frame.sampling.len() == 1 { 1 } else { 3 };
            let (w, h) = (usize::from(frame.width), usize::from(frame.height));
            Header {
                format,
                info: ImageInfo {
                    width: w,
                    height: h,
                    channels,
                    depth: SampleDepth::U8,
                },
                decode_bytes: (w * h * channels) as u64,
            }
        }
        _ => {
            use image::ImageDecoder;
            if format == "TIFF" {
                use std::io::Seek as _;
                file.rewind().map_err(open)?;
                let images = crate::headers::tiff_images(file.get_mut()).map_err(damaged)?;
                if let Some(first) = images.first() {
                    crate::headers::tiff_plausible(first).map_err(damaged)?;
                }
            }
            let mut reader = image::ImageReader::open(path)
                .map_err(open)?
                .with_guessed_format()
                .map_err(open)?;
            reader.limits(limits.image_limits());
            let decoder = reader
                .into_decoder()
                .map_err(|e| image_error(path, e, limits))?;
            let (w, h) = decoder.dimensions();
            let color = decoder.color_type();
            let (channels, depth) = channels_and_depth(color)
                .ok_or_else(|| StackError::Unsupported(path.to_path_buf(), format!("{color:?}")))?;
            Header {
                format,
                info: ImageInfo {
                    width: w as usize,
                    height: h as usize,
                    channels,
                    depth,
                },
                decode_bytes: decoder.total_bytes(),
            }
        }
    };
    let info = header.info;
    limits.check(
        path,
        || format!("{}x{} {}", info.width, info.height, info.describe()),
        header.decode_bytes,
    )?;
    Ok(header)
}

/// Reads every image's header (in parallel) before any pixel is decoded,
/// and checks each as [`read_header`] does and against the first one's
/// size; the first error names its file. RAW frames are compared once
/// decoded (their size is known only after cropping).
pub fn check_headers(paths: &[PathBuf], limits: &DecodeLimits) -> Result<(), StackError> {
    let headers: Vec<Header> = paths
        .par_iter()
        .map(|p| read_header(p, limits))
        .collect::<Result<_, _>>()?;
    let sized = || {
        paths
            .iter()
            .zip(&headers)
            .filter(|(_, h)| h.format != "RAW")
    };
    if let Some((_, first)) = sized().next() {
        let (w, h) = (first.info.width, first.info.height);
        if let Some((path, found)) = sized().find(|(_, x)| (x.info.width, x.info.height) != (w, h))
        {
            return Err(StackError::SizeMismatch {
                path: path.clone(),
                found: format!("{}x{}", found.info.width, found.info.height),
                expected: format!("{w}x{h}"),
            });
        }
    }
    Ok(())
}

/// An image error as the stack's, naming the file.
fn image_error(path: &Path, e: image::ImageError, limits: &DecodeLimits) -> StackError {
    match e {
        image::ImageError::Unsupported(u) => {
            StackError::Unsupported(path.to_path_buf(), u.to_string())
        }
        image::ImageError::Limits(l) => StackError::OverBudget {
            path: path.to_path_buf(),
            claim: l.to_string(),
            need_bytes: limits.max_image_bytes.saturating_add(1),
            limit_bytes: limits.max_image_bytes,
        },
        image::ImageError::IoError(io) if io.kind() == std::io::ErrorKind::UnexpectedEof => {
            StackError::Damaged(
                path.to_path_buf(),
                "it ends inside its image data: the file is cut short".to_owned(),
            )
        }
        other => StackError::Decode(path.to_path_buf(), other.to_string()),
    }
}

/// Size and sample format of an image, read from its header alone.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct ImageInfo {
    pub width: usize,
    pub height: usize,
    /// 1 (grey) or 3 (RGB): alpha is dropped.
    pub channels: usize,
    pub depth: SampleDepth,
}

impl ImageInfo {
    /// Bytes of one decoded image as the stack stores it.
    #[must_use]
    pub fn image_bytes(&self) -> u64 {
        (self.width * self.height * self.channels * self.depth.bytes()) as u64
    }

    pub(crate) fn describe(&self) -> String {
        let ch = if self.channels == 1 { "grey" } else { "RGB" };
        format!("{ch} {}-bit", self.depth.bits())
    }
}

fn channels_and_depth(color: image::ColorType) -> Option<(usize, SampleDepth)> {
    use image::ColorType as C;
    Some(match color {
        C::L8 | C::La8 => (1, SampleDepth::U8),
        C::Rgb8 | C::Rgba8 => (3, SampleDepth::U8),
        C::L16 | C::La16 => (1, SampleDepth::U16),
        C::Rgb16 | C::Rgba16 => (3, SampleDepth::U16),
        C::Rgb32F | C::Rgba32F => (3, SampleDepth::F32),
        _ => return None,
    })
}

/// Reads an image's size and format without decoding its pixels (a camera
/// RAW file is decoded: its size is known only after cropping).
pub fn probe(path: &Path) -> Result<ImageInfo, StackError> {
    probe_limited(path, &DecodeLimits::default())
}

/// [`probe`] under `limits`.
pub fn probe_limited(path: &Path, limits: &DecodeLimits) -> Result<ImageInfo, StackError> {
    if crate::raw::is_raw(path) {
        return Ok(crate::raw::decode(path, false, limits)?.info());
    }
    Ok(read_header(path, limits)?.info)
}

/// One image as f32 samples (row-major, `info.channels` per pixel), with
/// its largest sample and how many samples have it. The image must match
/// `info` (size, channels and depth), or the error names it.
pub fn load_f32(
    path: &Path,
    info: &ImageInfo,
    decoding: &Decoding,
    j: usize,
) -> Result<(Vec<f32>, f32, u64), StackError> {
    let d = decode_file_as(
        path,
        decoding,
        j,
        info.depth,
        Some((info.width, info.height)),
    )?;
    check_shape(path, &d.info(), info)?;
    // 8-bit codes of non-linear frames: looked up here, where they are read.
    let table = decoding.code_table(info.depth, info.channels);
    let (max, count) = d.max_and_count_in(table.as_ref());
    let samples = match (d.pixels, &table) {
        (Planar::U8(v), Some(t)) => {
            let ch = info.channels.max(1);
            v.iter()
                .enumerate()
                .map(|(i, &x)| t.get(i % ch, x))
                .collect()
        }
        (Planar::U8(v), None) => v.into_iter().map(f32::from).collect(),
        (Planar::U16(v), _) => v.into_iter().map(f32::from).collect(),
        (Planar::F32(v), _) => v,
    };
    Ok((samples, max, count))
}

/// That an image has the first image's size, channels and depth; the error names it.
pub(crate) fn check_shape(
    path: &Path,
    found: &ImageInfo,
    info: &ImageInfo,
) -> Result<(), StackError> {
    if found.width != info.width || found.height != info.height {
        return Err(StackError::SizeMismatch {
            path: path.to_path_buf(),
            found: format!("{}x{}", found.width, found.height),
            expected: format!("{}x{}", info.width, info.height),
        });
    }
    if found.channels != info.channels || found.depth != info.depth {
        return Err(StackError::FormatMismatch {
            path: path.to_path_buf(),
            found: found.describe(),
            expected: info.describe(),
        });
    }
    Ok(())
}

/// Physical memory of this machine in bytes (Linux), if known.
#[must_use]
pub fn total_memory() -> Option<u64> {
    let info = std::fs::read_to_string("/proc/meminfo").ok()?;
    let line = info.lines().find(|l| l.starts_with("MemTotal:"))?;
    let kb: u64 = line.split_whitespace().nth(1)?.parse().ok()?;
    Some(kb * 1024)
}

/// One decoded image, reduced to what the stack stores.
#[derive(Debug)]
pub(crate) enum Planar {
    U8(Vec<u8>),
    U16(Vec<u16>),
    F32(Vec<f32>),
}

#[derive(Debug)]
pub(crate) struct Decoded {
    pub(crate) width: usize,
    pub(crate) height: usize,
    pub(crate) channels: usize,
    pub(crate) pixels: Planar,
}

impl Decoded {
    pub(crate) fn info(&self) -> ImageInfo {
        ImageInfo {
            width: self.width,
            height: self.height,
            channels: self.channels,
            depth: self.depth(),
        }
    }

    pub(crate) fn depth(&self) -> SampleDepth {
        match self.pixels {
            Planar::U8(_) => SampleDepth::U8,
            Planar::U16(_) => SampleDepth::U16,
            Planar::F32(_) => SampleDepth::F32,
        }
    }

    /// [`Decoded::max_and_count`] of the linear values, for 8-bit codes
    /// read through `table`: exactly what the 16-bit linearised frame gives.
    pub(crate) fn max_and_count_in(&self, table: Option<&CodeTable>) -> (f32, u64) {
        let (Planar::U8(v), Some(table)) = (&self.pixels, table) else {
            return self.max_and_count();
        };
        // Which codes occur (stores only: no read-modify-write chain on a
        // histogram's bins, which costs several cycles a sample), then how
        // many samples have the largest linear value among them.
        let ch = self.channels.max(1);
        let mut seen = vec![[false; 256]; ch];
        if let [r, g, b] = seen.as_mut_slice() {
            for px in v.chunks_exact(3) {
                r[usize::from(px[0])] = true;
                g[usize::from(px[1])] = true;
                b[usize::from(px[2])] = true;
            }
        } else {
            for (i, &x) in v.iter().enumerate() {
                seen[i % ch][usize::from(x)] = true;
            }
        }
        let value =
            |c: usize, code: usize| table.channels()[c.min(table.channels().len() - 1)][code];
        let mut max = f32::NEG_INFINITY;
        for (c, codes) in seen.iter().enumerate() {
            for (code, _) in codes.iter().enumerate().filter(|(_, &s)| s) {
                max = max.max(value(c, code));
            }
        }
        if max == f32::NEG_INFINITY {
            return (0.0, 0);
        }
        let hit: Vec<[u8; 256]> = (0..ch)
            .map(|c| std::array::from_fn(|code| u8::from(value(c, code) == max)))
            .collect();
        let mut count = 0u64;
        if let [r, g, b] = hit.as_slice() {
            for px in v.chunks_exact(3) {
                count += u64::from(r[usize::from(px[0])])
                    + u64::from(g[usize::from(px[1])])
                    + u64::from(b[usize::from(px[2])]);
            }
        } else {
            for (i, &x) in v.iter().enumerate() {
                count += u64::from(hit[i % ch][usize::from(x)]);
            }
        }
        (max, count)
    }

    pub(crate) fn max_and_count(&self) -> (f32, u64) {
        fn scan<T: Copy + PartialOrd + Into<f64>>(v: &[T]) -> (f32, u64) {
            let mut max = None::<T>;
            let mut count = 0u64;
            for &s in v {
                // NaN compares false both ways: skip it, or it would reset the maximum.
                #[allow(clippy::eq_op)]
                if s != s {
                    continue;
                }
                match max {
                    Some(m) if s < m => {}
                    Some(m) if s == m => count += 1,
                    _ => {
                        max = Some(s);
                        count = 1;
                    }
                }
            }
            (max.map_or(0.0, |m| m.into() as f32), count)
        }
        match &self.pixels {
            Planar::U8(v) => scan(v),
            Planar::U16(v) => scan(v),
            Planar::F32(v) => scan(v),
        }
    }
}

pub(crate) fn from_dynamic(img: DynamicImage, path: &Path) -> Result<Decoded, StackError> {
    let (width, height) = (img.width() as usize, img.height() as usize);
    let (channels, pixels) = match img {
        DynamicImage::ImageLuma8(i) => (1, Planar::U8(i.into_raw())),
        DynamicImage::ImageLumaA8(_) => (1, Planar::U8(img.to_luma8().into_raw())),
        DynamicImage::ImageRgb8(i) => (3, Planar::U8(i.into_raw())),
        DynamicImage::ImageRgba8(_) => (3, Planar::U8(img.to_rgb8().into_raw())),
        DynamicImage::ImageLuma16(i) => (1, Planar::U16(i.into_raw())),
        DynamicImage::ImageLumaA16(_) => (1, Planar::U16(img.to_luma16().into_raw())),
        DynamicImage::ImageRgb16(i) => (3, Planar::U16(i.into_raw())),
        DynamicImage::ImageRgba16(_) => (3, Planar::U16(img.to_rgb16().into_raw())),
        DynamicImage::ImageRgb32F(i) => (3, Planar::F32(i.into_raw())),
        DynamicImage::ImageRgba32F(_) => (3, Planar::F32(img.to_rgb32f().into_raw())),
        other => {
            return Err(StackError::Unsupported(
                path.to_path_buf(),
                format!("{:?}", other.color()),
            ))
        }
    };
    Ok(Decoded {
        width,
        height,
        channels,
        pixels,
    })
}

pub(crate) fn decode_file(path: &Path) -> Result<Decoded, StackError> {
    decode_file_opts(path, &Decoding::as_stored(), None)
}

/// Decodes one image under `decoding`'s limits (camera RAW at half
/// resolution, 2x2 binned, where it says so). Its header is read first:
/// a claim its data cannot hold, one over the limits, or (with `expected`)
/// another size than the first frame's is refused before any pixel is
/// allocated. A file cut short is refused, never filled in.
pub(crate) fn decode_file_opts(
    path: &Path,
    decoding: &Decoding,
    expected: Option<(usize, usize)>,
) -> Result<Decoded, StackError> {
    let limits = decoding.limits();
    if crate::raw::is_raw(path) {
        return crate::raw::decode(path, decoding.raw_half(), limits);
    }
    let header = read_header(path, limits)?;
    if let Some((w, h)) = expected {
        if (header.info.width, header.info.height) != (w, h) {
            return Err(StackError::SizeMismatch {
                path: path.to_path_buf(),
                found: format!("{}x{}", header.info.width, header.info.height),
                expected: format!("{w}x{h}"),
            });
        }
    }
    match header.format {
        "PNG" => decode_png(path, limits),
        "JPEG" => {
            // The whole file in memory: its scans are walked to their
            // end-of-image marker, which the decoder does not need (it
            // fills what is missing).
            let file_bytes = std::fs::metadata(path)
                .map_err(|e| StackError::Open(path.to_path_buf(), e.to_string()))?
                .len();
            limits.check(
                path,
                || format!("a JPEG file of {file_bytes} bytes"),
                file_bytes,
            )?;
            let bytes = std::fs::read(path)
                .map_err(|e| StackError::Open(path.to_path_buf(), e.to_string()))?;
            crate::headers::jpeg_complete(&bytes)
                .map_err(|why| StackError::Damaged(path.to_path_buf(), why))?;
            let mut reader = image::ImageReader::with_format(
                std::io::Cursor::new(bytes),
                image::ImageFormat::Jpeg,
            );
            reader.limits(limits.image_limits());
            from_dynamic(
                reader.decode().map_err(|e| image_error(path, e, limits))?,
                path,
            )
        }
        _ => {
            let mut reader = image::ImageReader::open(path)
                .map_err(|e| StackError::Open(path.to_path_buf(), e.to_string()))?
                .with_guessed_format()
                .map_err(|e| StackError::Open(path.to_path_buf(), e.to_string()))?;
            reader.limits(limits.image_limits());
            from_dynamic(
                reader.decode().map_err(|e| image_error(path, e, limits))?,
                path,
            )
        }
    }
}

/// A PNG through the png crate itself, its iCCP and text chunks skipped
/// (the image crate inflates iCCP up to its allocation limit: 1 GB from a
/// 1 MB bomb), and read to its IEND chunk, so that a file cut short is refused.
fn decode_png(path: &Path, limits: &DecodeLimits) -> Result<Decoded, StackError> {
    let damaged = |why: String| StackError::Damaged(path.to_path_buf(), why);
    let png_error = |e: png::DecodingError| match e {
        png::DecodingError::IoError(io) if io.kind() == std::io::ErrorKind::UnexpectedEof => {
            damaged("it ends inside its image data: the file is cut short".to_owned())
        }
        other => StackError::Decode(path.to_path_buf(), other.to_string()),
    };
    let file = std::fs::File::open(path)
        .map_err(|e| StackError::Open(path.to_path_buf(), e.to_string()))?;
    let cap = usize::try_from(limits.max_image_bytes).unwrap_or(usize::MAX);
    let mut decoder =
        png::Decoder::new_with_limits(std::io::BufReader::new(file), png::Limits { bytes: cap });
    decoder.set_ignore_iccp_chunk(true);
    decoder.set_ignore_text_chunk(true);
    decoder.set_transformations(png::Transformations::EXPAND);
    let mut reader = decoder.read_info().map_err(png_error)?;
    let size = reader.output_buffer_size().unwrap_or(usize::MAX);
    let (w, h) = reader.info().size();
    limits.check(path, || format!("{w}x{h} PNG"), size as u64)?;
    let mut buf = vec![0u8; size];
    let frame = reader.next_frame(&mut buf).map_err(png_error)?;
    reader.finish().map_err(png_error)?;
    buf.truncate(frame.buffer_size());
    let (width, height) = (frame.width as usize, frame.height as usize);
    let wide = |b: &[u8]| -> Vec<u16> {
        b.chunks_exact(2)
            .map(|c| u16::from_be_bytes([c[0], c[1]]))
            .collect()
    };
    // Alpha is dropped, as for every format.
    let keep = |v: Vec<u8>, stride: usize, take: usize| -> Vec<u8> {
        if stride == take {
            v
        } else {
            v.chunks_exact(stride)
                .flat_map(|p| p[..take].iter().copied())
                .collect()
        }
    };
    use png::{BitDepth as B, ColorType as C};
    let (channels, pixels) = match (frame.color_type, frame.bit_depth) {
        (C::Grayscale, B::Eight) => (1, Planar::U8(buf)),
        (C::GrayscaleAlpha, B::Eight) => (1, Planar::U8(keep(buf, 2, 1))),
        (C::Rgb, B::Eight) => (3, Planar::U8(buf)),
        (C::Rgba, B::Eight) => (3, Planar::U8(keep(buf, 4, 3))),
        (C::Grayscale, B::Sixteen) => (1, Planar::U16(wide(&buf))),
        (C::GrayscaleAlpha, B::Sixteen) => (1, Planar::U16(wide(&keep(buf, 4, 2)))),
        (C::Rgb, B::Sixteen) => (3, Planar::U16(wide(&buf))),
        (C::Rgba, B::Sixteen) => (3, Planar::U16(wide(&keep(buf, 8, 6)))),
        (c, d) => {
            return Err(StackError::Unsupported(
                path.to_path_buf(),
                format!("PNG {c:?} at {d:?}"),
            ))
        }
    };
    Ok(Decoded {
        width,
        height,
        channels,
        pixels,
    })
}

/// Decodes frame `j` of a stack at `path` as `decoding` says (its transfer
/// undone, RAW at full or half resolution), storing the samples at
/// `storage` depth (see [`Decoding::storage`]).
pub(crate) fn decode_file_as(
    path: &Path,
    decoding: &Decoding,
    j: usize,
    storage: SampleDepth,
    expected: Option<(usize, usize)>,
) -> Result<Decoded, StackError> {
    let d = decode_file_opts(path, decoding, expected)?;
    Ok(linearise(d, decoding.transfer(j), storage))
}

/// Undoes `transfer` on decoded samples. Integer frames that are linearised,
/// or must match linearised ones, become 16-bit; linear frames at their own
/// depth, and 8-bit frames stored as codes ([`Decoding::code_table`]), are
/// returned untouched (bit for bit what was stored).
pub(crate) fn linearise(mut d: Decoded, transfer: &Transfer, storage: SampleDepth) -> Decoded {
    let ch = d.channels;
    // Each channel's table, applied to interleaved samples of any integer type.
    fn map<T: Copy + Into<usize> + Sync>(v: &[T], luts: &[Vec<u16>], ch: usize) -> Vec<u16> {
        let mut out = vec![0u16; v.len()];
        out.par_chunks_mut(ch * 4096)
            .zip(v.par_chunks(ch * 4096))
            .for_each(|(o, i)| {
                for (k, (o, &s)) in o.iter_mut().zip(i).enumerate() {
                    *o = luts[k % ch][s.into()];
                }
            });
        out
    }
    d.pixels = match d.pixels {
        Planar::U8(v) if storage == SampleDepth::U8 => Planar::U8(v),
        Planar::U8(v) => Planar::U16(map(&v, &transfer.lut_u16(ch, 256), ch)),
        Planar::U16(v) if transfer.is_linear() => Planar::U16(v),
        Planar::U16(v) => Planar::U16(map(&v, &transfer.lut_u16(ch, 65536), ch)),
        Planar::F32(mut v) => {
            transfer.apply_f32(&mut v, ch);
            Planar::F32(v)
        }
    };
    d
}

/// Opens an image as the image crate does, but within `limits`, its header
/// read and checked first ([`read_header`]): for callers that want a
/// `DynamicImage` (the kiosk's quick preview of the frames it saves).
pub fn open_image(path: &Path, limits: &DecodeLimits) -> Result<DynamicImage, StackError> {
    read_header(path, limits)?;
    let mut reader = image::ImageReader::open(path)
        .map_err(|e| StackError::Open(path.to_path_buf(), e.to_string()))?
        .with_guessed_format()
        .map_err(|e| StackError::Open(path.to_path_buf(), e.to_string()))?;
    reader.limits(limits.image_limits());
    reader.decode().map_err(|e| image_error(path, e, limits))
}

/// One image in linear light, 16 bits a sample, channels interleaved.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct LinearImage {
    pub width: usize,
    pub height: usize,
    pub channels: usize,
    pub samples: Vec<u16>,
}

/// Decodes one camera file into linear light as `process --input-transfer
/// auto` would: RAW through the RAW path (levels, demosaic), JPEG, PNG and
/// TIFF by their colour tags. A tethered camera's downloads come this way.
pub fn decode_linear_u16(path: &Path) -> Result<LinearImage, StackError> {
    let paths = [path.to_path_buf()];
    let survey = crate::transfer::survey(
        &paths,
        crate::transfer::TransferRequest::Auto,
        "",
        "the frame",
    )?;
    let mut d = decode_file_as(path, &survey.decoding, 0, SampleDepth::U16, None)?;
    // A linear 8-bit file is kept at its depth by the decode; widen it.
    if let Planar::U8(v) = &d.pixels {
        d.pixels = Planar::U16(v.iter().map(|&s| u16::from(s) * 257).collect());
    }
    match d.pixels {
        Planar::U16(samples) => Ok(LinearImage {
            width: d.width,
            height: d.height,
            channels: d.channels,
            samples,
        }),
        Planar::U8(_) | Planar::F32(_) => Err(StackError::Open(
            path.to_path_buf(),
            "a floating-point image is not a camera file".into(),
        )),
    }
}

/// [`probe`], with the size and depth the stack will store the images at under `decoding`.
pub fn probe_with(path: &Path, decoding: &Decoding) -> Result<ImageInfo, StackError> {
    let mut info = if crate::raw::is_raw(path) {
        decode_file_opts(path, decoding, None)?.info()
    } else {
        read_header(path, decoding.limits())?.info
    };
    info.depth = decoding.storage(info.depth);
    Ok(info)
}

impl ImageStack {
    /// Decodes `paths` in parallel into a stack, in order (image i pairs with
    /// light i), with the samples as stored (see [`ImageStack::load_with`]).
    ///
    /// Every image must match the first one's size, channels and bit depth.
    pub fn load(paths: &[PathBuf], progress: &Progress<'_>) -> Result<Self, StackError> {
        Self::load_with(paths, &Decoding::as_stored(), progress)
    }

    /// [`ImageStack::load`], undoing each frame's transfer function as `decoding` says.
    pub fn load_with(
        paths: &[PathBuf],
        decoding: &Decoding,
        progress: &Progress<'_>,
    ) -> Result<Self, StackError> {
        let first = paths.first().ok_or(StackError::Empty)?;
        // Every header before any pixel: a later frame that lies is refused
        // before the first one's stack is allocated.
        check_headers(paths, decoding.limits())?;
        // The first frame sets the storage depth: decoded once, not probed first.
        let raw_head = decode_file_opts(first, decoding, None)?;
        let storage = decoding.storage(raw_head.depth());
        let table = decoding.code_table(storage, raw_head.channels);
        let head = linearise(raw_head, decoding.transfer(0), storage);
        let expected = (head.width, head.height);
        let mut builder = Builder::new(&head, paths.len())?.with_table(table);
        progress.start("decode", paths.len());
        builder.insert_batch(0, vec![(first.clone(), head)])?;
        progress.advance("decode", 1, paths.len());
        // Decode a few images per thread at a time, then scatter them into
        // tiles in parallel: bounded extra memory, no unsafe shared writes.
        // Large enough that each pixel block is written in few passes.
        let batch = (rayon::current_num_threads() * 2).max(16);
        let mut start = 1;
        while start < paths.len() {
            if progress.is_cancelled() {
                return Err(StackError::Cancelled);
            }
            let end = (start + batch).min(paths.len());
            let decoded: Vec<(PathBuf, Decoded)> = paths[start..end]
                .par_iter()
                .enumerate()
                .map(|(k, p)| {
                    decode_file_as(p, decoding, start + k, storage, Some(expected))
                        .map(|d| (p.clone(), d))
                })
                .collect::<Result<_, _>>()?;
            builder.insert_batch(start, decoded)?;
            progress.advance("decode", end - start, paths.len());
            start = end;
        }
        Ok(builder.finish())
    }

    /// Builds a stack from images already in memory (simulations, the kiosk's
    /// live capture). `names` label the images in error messages.
    pub fn from_images(images: Vec<DynamicImage>, names: &[String]) -> Result<Self, StackError> {
        let name =
            |i: usize| PathBuf::from(names.get(i).cloned().unwrap_or_else(|| format!("#{i}")));
        let count = images.len();
        let mut iter = images.into_iter().enumerate();
        let (_, first) = iter.next().ok_or(StackError::Empty)?;
        let head = from_dynamic(first, &name(0))?;
        let mut builder = Builder::new(&head, count)?;
        builder.insert_batch(0, vec![(name(0), head)])?;
        for (i, img) in iter {
            let d = from_dynamic(img, &name(i))?;
            builder.insert_batch(i, vec![(name(i), d)])?;
        }
        Ok(builder.finish())
    }

    #[must_use]
    pub fn width(&self) -> usize {
        self.width
    }
    #[must_use]
    pub fn height(&self) -> usize {
        self.height
    }
    /// 1 (grey) or 3 (RGB).
    #[must_use]
    pub fn channels(&self) -> usize {
        self.channels
    }
    /// Number of images, one per light.
    #[must_use]
    pub fn len(&self) -> usize {
        self.count
    }
    #[must_use]
    pub fn is_empty(&self) -> bool {
        self.count == 0
    }
    #[must_use]
    pub fn depth(&self) -> SampleDepth {
        self.depth
    }
    #[must_use]
    pub fn data(&self) -> &StackData {
        &self.data
    }

    /// 8-bit codes of non-linear frames: their linear values (see [`StackView::table`]).
    #[must_use]
    pub fn table(&self) -> Option<&CodeTable> {
        self.table.as_ref()
    }

    /// The stack as a borrowed view, for the solvers.
    #[must_use]
    pub fn view(&self) -> StackView<'_> {
        StackView {
            width: self.width,
            height: self.height,
            channels: self.channels,
            count: self.count,
            samples: match &self.data {
                StackData::U8(v) => Samples::U8(v),
                StackData::U16(v) => Samples::U16(v),
                StackData::F32(v) => Samples::F32(v),
            },
            saturation_level: self.saturation_level(),
            table: self.table.as_ref(),
        }
    }
    #[must_use]
    pub fn pixel_count(&self) -> usize {
        self.width * self.height
    }
    #[must_use]
    pub fn tile_count(&self) -> usize {
        self.pixel_count().div_ceil(TILE_PIXELS)
    }
    /// Samples per tile: `TILE_PIXELS * len() * channels()`.
    #[must_use]
    pub fn tile_len(&self) -> usize {
        TILE_PIXELS * self.count * self.channels
    }
    /// Bytes held by the samples.
    #[must_use]
    pub fn size_bytes(&self) -> usize {
        match &self.data {
            StackData::U8(v) => v.len(),
            StackData::U16(v) => v.len() * 2,
            StackData::F32(v) => v.len() * 4,
        }
    }

    /// The level at and above which a sample is treated as saturated.
    ///
    /// Integer data: just under the largest value present if that value is a
    /// clipping plateau (at least [`PLATEAU_MIN_SAMPLES`] samples and 1e-5 of
    /// them: cameras that clip at 12 or 14 bits inside 16-bit files), else
    /// just under full scale. Float data (HDR) has no saturation level; only
    /// non-finite samples are refused.
    #[must_use]
    pub fn saturation_level(&self) -> f32 {
        if let Some(level) = self.fixed_saturation {
            return level;
        }
        // Real samples only, not the zero padding of the last tile.
        let total = (self.pixel_count() * self.count * self.channels) as u64;
        let depth = linear_depth(self.depth, self.table.as_ref());
        saturation_level(depth, self.max_sample, self.samples_at_max, total)
    }

    /// Sample `(pixel, light, channel)` as f32, in linear light (codes read
    /// through the table); for tests and small tools (and the white sheet),
    /// the solvers walk tiles instead.
    #[must_use]
    pub fn sample(&self, pixel: usize, light: usize, channel: usize) -> f32 {
        debug_assert!(pixel < self.pixel_count() && light < self.count && channel < self.channels);
        let i = (pixel / TILE_PIXELS) * self.tile_len()
            + (pixel % TILE_PIXELS) * self.count * self.channels
            + light * self.channels
            + channel;
        match (&self.data, &self.table) {
            (StackData::U8(v), Some(t)) => t.get(channel, v[i]),
            (StackData::U8(v), None) => f32::from(v[i]),
            (StackData::U16(v), _) => f32::from(v[i]),
            (StackData::F32(v), _) => v[i],
        }
    }

    /// One image of the stack as linear f32 RGB or grey, row-major.
    #[must_use]
    pub fn image(&self, light: usize) -> Vec<f32> {
        let n = self.pixel_count();
        let mut out = Vec::with_capacity(n * self.channels);
        for p in 0..n {
            for c in 0..self.channels {
                out.push(self.sample(p, light, c));
            }
        }
        out
    }
}

/// Scatters images `first..first + srcs.len()` into the tiled samples
/// `dst` (`count` images of `pixels` pixels, `ch` channels). Each source
/// holds `B` elements of `S` per sample, which `read` turns into one: typed
/// samples are `B = 1`, a band store's native-endian bytes the sample's size.
fn scatter_tiles<T: Send, S: Sync, const B: usize>(
    dst: &mut [T],
    srcs: &[&[S]],
    first: usize,
    ch: usize,
    count: usize,
    pixels: usize,
    read: impl Fn(&[S]) -> T + Sync,
) {
    let pixel_len = count * ch;
    dst.par_chunks_mut(TILE_PIXELS * pixel_len)
        .enumerate()
        .for_each(|(t, tile)| {
            let p0 = t * TILE_PIXELS;
            let n = (pixels - p0).min(TILE_PIXELS);
            // Light by light: each source is read as one contiguous run of
            // the tile's pixels (one bounds check), written at its place in
            // every pixel's block.
            let span = p0 * ch * B..(p0 + n) * ch * B;
            for (j, src) in srcs.iter().enumerate() {
                let src = &src[span.clone()];
                let off = (first + j) * ch;
                let blocks = tile.chunks_exact_mut(pixel_len);
                // Fixed-size copies: a 3-sample `copy_from_slice` is a memcpy call.
                if ch == 3 {
                    for (block, s) in blocks.zip(src.chunks_exact(3 * B)) {
                        let d = &mut block[off..off + 3];
                        d[0] = read(&s[..B]);
                        d[1] = read(&s[B..2 * B]);
                        d[2] = read(&s[2 * B..]);
                    }
                } else {
                    for (block, s) in blocks.zip(src.chunks_exact(B)) {
                        block[off] = read(s);
                    }
                }
            }
        });
}

/// Fills a tiled stack image by image.
pub(crate) struct Builder {
    width: usize,
    height: usize,
    channels: usize,
    count: usize,
    depth: SampleDepth,
    data: StackData,
    max_sample: f32,
    samples_at_max: u64,
    table: Option<CodeTable>,
    /// Track the largest sample (off where the level is fixed: a band).
    scan_levels: bool,
}

/// The depth whose full scale bounds a stack's linear values: 16 bits for
/// codes read through a table (its values are 16-bit ones).
pub(crate) fn linear_depth(depth: SampleDepth, table: Option<&CodeTable>) -> SampleDepth {
    if table.is_some() {
        SampleDepth::U16
    } else {
        depth
    }
}

impl Builder {
    fn new(head: &Decoded, count: usize) -> Result<Self, StackError> {
        Self::with_shape(&head.info(), count)
    }

    /// An empty stack of `count` images shaped like `info`.
    pub(crate) fn with_shape(info: &ImageInfo, count: usize) -> Result<Self, StackError> {
        let pixels = info.width * info.height;
        let tiles = pixels.div_ceil(TILE_PIXELS);
        let len_u128 = tiles as u128 * TILE_PIXELS as u128 * count as u128 * info.channels as u128;
        let bytes = len_u128 * info.depth.bytes() as u128;
        let len =
            usize::try_from(len_u128).map_err(|_| StackError::TooLarge(bytes, total_memory()))?;
        // Allocation failure aborts the process; refuse what cannot fit first.
        if let Some(total) = total_memory() {
            if bytes > u128::from(total) {
                return Err(StackError::TooLarge(bytes, Some(total)));
            }
        }
        let data = match info.depth {
            SampleDepth::U8 => StackData::U8(vec![0; len]),
            SampleDepth::U16 => StackData::U16(vec![0; len]),
            SampleDepth::F32 => StackData::F32(vec![0.0; len]),
        };
        Ok(Self {
            width: info.width,
            height: info.height,
            channels: info.channels,
            count,
            depth: info.depth,
            data,
            max_sample: f32::NEG_INFINITY,
            samples_at_max: 0,
            table: None,
            scan_levels: true,
        })
    }

    /// [`Builder::with_shape`], filling `spare`'s samples again where it has
    /// exactly that shape: a band store reads band after band of one shape,
    /// and a fresh zeroed allocation for each costs a page fault per 4 KiB.
    /// Every sample inside the image is overwritten; the tiles' padding past
    /// the last pixel is never written, so it stays the zero it started as.
    pub(crate) fn with_shape_reusing(
        info: &ImageInfo,
        count: usize,
        spare: Option<ImageStack>,
    ) -> Result<Self, StackError> {
        match spare {
            Some(s)
                if s.width == info.width
                    && s.height == info.height
                    && s.channels == info.channels
                    && s.depth == info.depth
                    && s.count == count =>
            {
                Ok(Self {
                    width: s.width,
                    height: s.height,
                    channels: s.channels,
                    count,
                    depth: s.depth,
                    data: s.data,
                    max_sample: f32::NEG_INFINITY,
                    samples_at_max: 0,
                    table: None,
                    scan_levels: true,
                })
            }
            _ => Self::with_shape(info, count),
        }
    }

    /// The 8-bit codes are read through `table` (8-bit builders only).
    pub(crate) fn with_table(mut self, table: Option<CodeTable>) -> Self {
        self.table = table.filter(|_| self.depth == SampleDepth::U8);
        self
    }

    fn check(&self, path: &Path, d: &Decoded) -> Result<(), StackError> {
        let expected = ImageInfo {
            width: self.width,
            height: self.height,
            channels: self.channels,
            depth: self.depth,
        };
        check_shape(path, &d.info(), &expected)
    }

    /// Scatters images `first..first + batch.len()` into the tiles.
    pub(crate) fn insert_batch(
        &mut self,
        first: usize,
        batch: Vec<(PathBuf, Decoded)>,
    ) -> Result<(), StackError> {
        for (path, d) in &batch {
            self.check(path, d)?;
            if !self.scan_levels {
                continue;
            }
            let (m, c) = d.max_and_count_in(self.table.as_ref());
            if m > self.max_sample {
                self.max_sample = m;
                self.samples_at_max = c;
            } else if m == self.max_sample {
                self.samples_at_max += c;
            }
        }
        let (ch, count, pixels) = (self.channels, self.count, self.width * self.height);
        macro_rules! scatter {
            ($dst:expr, $variant:ident) => {{
                let srcs: Vec<&[_]> = batch
                    .iter()
                    .map(|(_, d)| match &d.pixels {
                        Planar::$variant(v) => v.as_slice(),
                        _ => &[],
                    })
                    .collect();
                scatter_tiles::<_, _, 1>($dst, &srcs, first, ch, count, pixels, |s| s[0]);
            }};
        }
        match &mut self.data {
            StackData::U8(v) => scatter!(v, U8),
            StackData::U16(v) => scatter!(v, U16),
            StackData::F32(v) => scatter!(v, F32),
        }
        Ok(())
    }

    /// Scatters images `first..first + runs.len()` into the tiles, each given
    /// as its samples' native-endian bytes (a band store's runs): read in
    /// place, without first copying them into typed samples. The levels are
    /// not scanned (a band takes its store's level).
    pub(crate) fn insert_runs(&mut self, first: usize, runs: &[&[u8]]) -> Result<(), StackError> {
        let ch = self.channels;
        let pixels = self.width * self.height;
        let bytes = self.depth.bytes();
        let expected = pixels * ch * bytes;
        if let Some(bad) = runs.iter().find(|r| r.len() != expected) {
            return Err(StackError::RunLength {
                found: bad.len(),
                expected,
            });
        }
        let count = self.count;
        macro_rules! scatter {
            ($dst:expr, $t:ty) => {{
                const B: usize = std::mem::size_of::<$t>();
                let read = |b: &[u8]| <$t>::from_ne_bytes(b.try_into().unwrap_or([0; B]));
                scatter_tiles::<_, _, B>($dst, runs, first, ch, count, pixels, read);
            }};
        }
        match &mut self.data {
            StackData::U8(v) => scatter!(v, u8),
            StackData::U16(v) => scatter!(v, u16),
            StackData::F32(v) => scatter!(v, f32),
        }
        Ok(())
    }

    /// The saturation level will be given ([`Builder::finish_with_saturation`]):
    /// the samples need not be scanned for their largest value.
    pub(crate) fn with_fixed_saturation(mut self) -> Self {
        self.scan_levels = false;
        self
    }

    /// The stack, saturating at `level` (a band of a larger stack).
    pub(crate) fn finish_with_saturation(self, level: f32) -> ImageStack {
        let mut stack = self.finish();
        stack.fixed_saturation = Some(level);
        stack
    }

    pub(crate) fn finish(self) -> ImageStack {
        ImageStack {
            width: self.width,
            height: self.height,
            channels: self.channels,
            count: self.count,
            depth: self.depth,
            data: self.data,
            max_sample: self.max_sample,
            samples_at_max: self.samples_at_max,
            fixed_saturation: None,
            table: self.table,
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use image::{ImageBuffer, Rgb};

    fn rgb8(w: u32, h: u32, seed: u8) -> DynamicImage {
        DynamicImage::ImageRgb8(ImageBuffer::from_fn(w, h, |x, y| {
            Rgb([seed, (x % 256) as u8, (y % 256) as u8])
        }))
    }

    #[test]
    fn samples_land_where_expected() {
        // 70x3 crosses a tile boundary and leaves a partial last tile.
        let imgs: Vec<_> = (0..5).map(|i| rgb8(70, 3, i * 10)).collect();
        let s = ImageStack::from_images(imgs, &[]).unwrap();
        assert_eq!(
            (s.width(), s.height(), s.channels(), s.len()),
            (70, 3, 3, 5)
        );
        for p in [0usize, 63, 64, 69, 70, 209] {
            let (x, y) = (p % 70, p / 70);
            for j in 0..5 {
                assert_eq!(s.sample(p, j, 0), (j * 10) as f32);
                assert_eq!(s.sample(p, j, 1), x as f32);
                assert_eq!(s.sample(p, j, 2), y as f32);
            }
        }
    }

    #[test]
    fn memory_is_one_byte_per_sample_for_8_bit() {
        let imgs: Vec<_> = (0..4).map(|i| rgb8(128, 64, i)).collect();
        let s = ImageStack::from_images(imgs, &[]).unwrap();
        assert_eq!(s.size_bytes(), 128 * 64 * 3 * 4);
    }

    #[test]
    fn mismatched_size_names_the_image() {
        let imgs = vec![rgb8(8, 8, 0), rgb8(8, 9, 0)];
        let e = ImageStack::from_images(imgs, &["a.png".into(), "b.png".into()]).unwrap_err();
        let msg = e.to_string();
        assert!(
            msg.contains("b.png") && msg.contains("8x9") && msg.contains("8x8"),
            "{msg}"
        );
    }

    #[test]
    fn mismatched_channels_name_the_image() {
        let grey = DynamicImage::ImageLuma8(ImageBuffer::from_pixel(8, 8, image::Luma([3u8])));
        let e =
            ImageStack::from_images(vec![rgb8(8, 8, 0), grey], &["a.png".into(), "b.png".into()])
                .unwrap_err();
        assert!(e.to_string().contains("b.png"), "{e}");
    }

    #[test]
    fn clipping_plateau_sets_the_saturation_level() {
        // A 12-bit camera in a 16-bit container: many samples at 4095.
        let img = DynamicImage::ImageLuma16(ImageBuffer::from_fn(32, 32, |x, _| {
            image::Luma([if x < 8 { 4095u16 } else { 100 }])
        }));
        let s = ImageStack::from_images(vec![img], &[]).unwrap();
        let sat = s.saturation_level();
        assert!(sat < 4095.0 && sat > 4000.0, "{sat}");
    }
}

#[cfg(test)]
mod saturation_tests {
    use super::*;
    use image::{ImageBuffer, Luma, Rgb};

    #[test]
    fn small_clean_stacks_have_no_plateau() {
        let imgs = (0..3)
            .map(|i| {
                DynamicImage::ImageLuma16(ImageBuffer::from_pixel(1, 1, Luma([1000 + i as u16])))
            })
            .collect();
        let s = ImageStack::from_images(imgs, &[]).unwrap();
        assert!(s.saturation_level() > 65000.0, "{}", s.saturation_level());
    }

    #[test]
    fn float_stacks_have_no_saturation_level_and_skip_nan() {
        let img = DynamicImage::ImageRgb32F(ImageBuffer::from_fn(16, 16, |x, _| {
            Rgb([if x == 0 { f32::NAN } else { 1.0 }, 0.5, 0.25])
        }));
        let s = ImageStack::from_images(vec![img], &[]).unwrap();
        assert_eq!(s.saturation_level(), f32::INFINITY);
        assert_eq!(s.max_sample, 1.0, "NaN must not reset the running maximum");
    }
}

#[cfg(test)]
mod hostile_tests {
    use super::*;
    use image::{ImageBuffer, Rgb};

    fn write(dir: &Path, name: &str, bytes: &[u8]) -> PathBuf {
        let p = dir.join(name);
        std::fs::write(&p, bytes).unwrap();
        p
    }

    fn png(w: u32, h: u32) -> Vec<u8> {
        let img = DynamicImage::ImageRgb8(ImageBuffer::from_pixel(w, h, Rgb([9u8, 8, 7])));
        crate::transfer::linear_png_bytes(&img, false).unwrap()
    }

    fn jpeg(w: u32, h: u32) -> Vec<u8> {
        let mut bytes = Vec::new();
        let px: Vec<u8> = (0..w * h * 3).map(|i| (i * 7 % 251) as u8).collect();
        image::codecs::jpeg::JpegEncoder::new_with_quality(&mut bytes, 90)
            .encode(&px, w, h, image::ExtendedColorType::Rgb8)
            .unwrap();
        bytes
    }

    fn load_err(paths: &[PathBuf]) -> String {
        ImageStack::load(paths, &Progress::none())
            .unwrap_err()
            .to_string()
    }

    #[test]
    fn a_png_that_lies_about_its_size_is_refused_from_its_header() {
        let dir = tempfile::tempdir().unwrap();
        let good = write(dir.path(), "a.png", &png(8, 8));
        let mut lie = png(8, 8);
        lie[16..20].copy_from_slice(&100_000u32.to_be_bytes());
        lie[20..24].copy_from_slice(&60_000u32.to_be_bytes());
        let lie = write(dir.path(), "lie.png", &lie);
        for paths in [vec![lie.clone()], vec![good.clone(), lie.clone()]] {
            let e = load_err(&paths);
            assert!(e.contains("lie.png") && e.contains("100000x60000"), "{e}");
        }
    }

    #[test]
    fn a_later_frame_of_another_size_is_refused_before_decoding() {
        let dir = tempfile::tempdir().unwrap();
        let a = write(dir.path(), "a.png", &png(8, 8));
        let b = write(dir.path(), "b.png", &png(9, 8));
        let e = load_err(&[a, b]);
        assert!(
            e.contains("b.png") && e.contains("9x8") && e.contains("8x8"),
            "{e}"
        );
    }

    #[test]
    fn cut_files_are_refused_not_filled_in() {
        let dir = tempfile::tempdir().unwrap();
        let j = jpeg(64, 48);
        let half = write(dir.path(), "half.jpg", &j[..j.len() / 2]);
        let e = load_err(&[half]);
        assert!(e.contains("half.jpg") && e.contains("cut short"), "{e}");
        let whole = write(dir.path(), "whole.jpg", &j);
        let p = png(16, 16);
        let cut = write(dir.path(), "cut.png", &p[..p.len() - 12]);
        let e = load_err(&[cut]);
        assert!(e.contains("cut.png") && e.contains("cut short"), "{e}");
        assert!(ImageStack::load(&[whole], &Progress::none()).is_ok());
    }

    #[test]
    fn a_frame_over_the_memory_limit_is_refused_naming_it() {
        let dir = tempfile::tempdir().unwrap();
        let a = write(dir.path(), "big.png", &png(40, 30));
        let limits = DecodeLimits::new(1000);
        let e = read_header(&a, &limits).unwrap_err().to_string();
        assert!(
            e.contains("big.png") && e.contains("memory limit") && e.contains("40x30"),
            "{e}"
        );
        let decoding = Decoding::as_stored().with_limits(limits);
        let e = ImageStack::load_with(std::slice::from_ref(&a), &decoding, &Progress::none())
            .unwrap_err()
            .to_string();
        assert!(e.contains("more than the memory limit of"), "{e}");
        assert!(read_header(&a, &DecodeLimits::new(3600)).is_ok());
    }

    #[test]
    fn a_jpeg_claiming_65535_squared_in_2_kb_is_refused() {
        let dir = tempfile::tempdir().unwrap();
        let mut j = jpeg(16, 16);
        let sof = j.windows(2).position(|w| w == [0xFF, 0xC0]).unwrap();
        j[sof + 5..sof + 9].copy_from_slice(&[0xFF, 0xFF, 0xFF, 0xFF]);
        let p = write(dir.path(), "huge.jpg", &j);
        let e = read_header(&p, &DecodeLimits::new(u64::MAX))
            .unwrap_err()
            .to_string();
        assert!(
            e.contains("huge.jpg") && e.contains("lies about its size"),
            "{e}"
        );
    }
}

#[cfg(test)]
mod format_tests {
    use super::*;
    use image::{ImageBuffer, Luma, Rgb};

    fn load(paths: &[PathBuf]) -> ImageStack {
        ImageStack::load(paths, &Progress::none()).unwrap()
    }

    #[test]
    fn png_tiff_jpeg_and_exr_in_grey_and_rgb() {
        let dir = tempfile::tempdir().unwrap();
        let p = |name: &str| dir.path().join(name);
        let grey16 = ImageBuffer::from_fn(10, 6, |x, y| Luma([(x * 1000 + y) as u16]));
        let rgb8 = ImageBuffer::from_fn(10, 6, |x, y| Rgb([x as u8 * 20, y as u8 * 30, 7u8]));
        let mut paths = Vec::new();
        for (i, ext) in ["png", "tiff"].iter().enumerate() {
            let path = p(&format!("g{i}.{ext}"));
            grey16.save(&path).unwrap();
            paths.push(path);
        }
        let s = load(&paths);
        assert_eq!((s.channels(), s.depth(), s.len()), (1, SampleDepth::U16, 2));
        assert_eq!(s.sample(3 + 2 * 10, 1, 0), 3002.0, "TIFF 16-bit grey");

        let mut paths = Vec::new();
        for (i, ext) in ["png", "tiff", "jpg"].iter().enumerate() {
            let path = p(&format!("c{i}.{ext}"));
            rgb8.save(&path).unwrap();
            paths.push(path);
        }
        let s = load(&paths);
        assert_eq!((s.channels(), s.depth(), s.len()), (3, SampleDepth::U8, 3));
        assert_eq!(s.sample(4, 1, 0), 80.0, "TIFF 8-bit RGB");
        assert!(
            (s.sample(4, 2, 0) - 80.0).abs() < 12.0,
            "JPEG is lossy but close"
        );

        let px: Vec<[f32; 3]> = (0..60).map(|i| [i as f32 * 0.01, 0.5, 0.25]).collect();
        let mut paths = Vec::new();
        for i in 0..2 {
            let path = p(&format!("f{i}.exr"));
            crate::maps::write_exr_rgb(&path, 10, 6, &px).unwrap();
            paths.push(path);
        }
        let s = load(&paths);
        assert_eq!((s.channels(), s.depth()), (3, SampleDepth::F32));
        assert!((s.sample(7, 1, 0) - 0.07).abs() < 1e-6);
    }

    #[test]
    fn a_mismatched_file_on_disk_is_named() {
        let dir = tempfile::tempdir().unwrap();
        let a = dir.path().join("a.png");
        let b = dir.path().join("b.png");
        ImageBuffer::from_pixel(4, 4, Rgb([1u8, 2, 3]))
            .save(&a)
            .unwrap();
        ImageBuffer::from_pixel(4, 4, Luma([1u16]))
            .save(&b)
            .unwrap();
        let e = ImageStack::load(&[a, b], &Progress::none())
            .unwrap_err()
            .to_string();
        assert!(
            e.contains("b.png") && e.contains("grey 16-bit") && e.contains("RGB 8-bit"),
            "{e}"
        );
    }

    /// 8-bit sRGB frames kept as codes and read through the table give the
    /// same samples, saturation level and normals, bit for bit, as the same
    /// frames linearised into 16 bits (the storage before the table), and a
    /// plugin's linearised copy is that 16-bit stack.
    #[test]
    fn codes_through_the_table_solve_as_the_16_bit_linearised_stack() {
        use crate::sim::{CaptureOptions, SimLight, TabletSpec, VirtualTablet};
        let dir = tempfile::tempdir().unwrap();
        let (w, h) = (70usize, 40usize);
        let t = VirtualTablet::generate(&TabletSpec {
            width: w,
            height: h,
            seed: 3,
            lines: 1,
        });
        let dirs = crate::geometry::fibonacci_hemisphere(24, 20.0);
        let opt = CaptureOptions::realistic(SampleDepth::U16);
        let mut paths = Vec::new();
        for (j, l) in SimLight::white(&dirs).iter().enumerate() {
            let codes: Vec<u8> = t
                .render_linear(l, &opt, j as u64)
                .iter()
                .map(|&v| (crate::transfer::linear_to_srgb(v * 1.3) * 255.0).round() as u8)
                .collect();
            let mut bytes = Vec::new();
            image::codecs::jpeg::JpegEncoder::new_with_quality(&mut bytes, 95)
                .encode(&codes, w as u32, h as u32, image::ExtendedColorType::Rgb8)
                .unwrap();
            let path = dir.path().join(format!("f{j}.jpg"));
            std::fs::write(&path, &bytes).unwrap();
            paths.push(path);
        }
        let request = crate::transfer::TransferRequest::Auto;
        let decoding = crate::transfer::survey(&paths, request, "", "the frames")
            .unwrap()
            .decoding;
        let coded = ImageStack::load_with(&paths, &decoding, &Progress::none()).unwrap();
        assert_eq!(coded.depth(), SampleDepth::U8);
        assert!(coded.table().is_some());
        let decoded: Vec<(PathBuf, Decoded)> = paths
            .iter()
            .enumerate()
            .map(|(j, p)| {
                let d = decode_file_as(p, &decoding, j, SampleDepth::U16, None).unwrap();
                (p.clone(), d)
            })
            .collect();
        let mut builder = Builder::new(&decoded[0].1, paths.len()).unwrap();
        builder.insert_batch(0, decoded).unwrap();
        let wide = builder.finish();
        assert_eq!(wide.depth(), SampleDepth::U16);
        assert_eq!(
            coded.saturation_level().to_bits(),
            wide.saturation_level().to_bits()
        );
        for p in 0..w * h {
            for j in 0..dirs.len() {
                for c in 0..3 {
                    assert_eq!(coded.sample(p, j, c), wide.sample(p, j, c));
                }
            }
        }
        let solve = |v: StackView<'_>| {
            let input = crate::ps::PsInput {
                stack: v,
                directions: &dirs,
                calibration: None,
                mask: None,
                near: None,
                cfa: None,
            };
            crate::ps::solve(&input, &crate::ps::PsOptions::default(), &Progress::none()).unwrap()
        };
        let (a, b) = (solve(coded.view()), solve(wide.view()));
        let bits =
            |v: &[[f32; 3]]| -> Vec<[u32; 3]> { v.iter().map(|n| n.map(f32::to_bits)).collect() };
        assert!(b.stats.solved > 2000, "{:?}", b.stats);
        assert_eq!(bits(&a.normals), bits(&b.normals));
        assert_eq!(bits(&a.albedo), bits(&b.albedo));
        assert_eq!(a.inliers, b.inliers);
        assert_eq!(a.stats.saturated_samples, b.stats.saturated_samples);
        // What a solver plugin gets: all rows, or a tile-aligned slice.
        let Samples::U16(all) = wide.view().samples() else {
            panic!("16 bits")
        };
        let copy = coded.view().linearised_rows(0..h).unwrap();
        assert!(matches!(copy.view().samples(), Samples::U16(v) if v == all));
        assert!(
            coded.view().linearised_rows(16..h).is_none(),
            "not on a tile boundary"
        );
        let tail = coded.view().linearised_rows(32..h).unwrap();
        let tail_px = 32 * w;
        let Samples::U16(v) = tail.view().samples() else {
            panic!("16 bits")
        };
        assert_eq!(v, &all[tail_px / TILE_PIXELS * wide.tile_len()..]);
        let (c, d) = (solve(tail.view()), solve(wide.view()));
        assert_eq!(bits(&c.normals), bits(&d.normals[tail_px..]));
    }
}
