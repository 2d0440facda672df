//! The decoding plan: each frame's transfer, the code tables that linearise
//! 8-bit samples where they are read, and the survey of a set of frames.

use super::*;

/// How each frame of a stack is decoded: one transfer per frame.
#[derive(Debug, Clone, Default)]
pub struct Decoding {
    pub(super) frames: Vec<Transfer>,
    pub(super) raw_half: bool,
    pub(super) limits: DecodeLimits,
}

impl Decoding {
    /// Samples as stored, nothing undone.
    #[must_use]
    pub fn as_stored() -> Self {
        Self::default()
    }

    #[must_use]
    pub fn new(frames: Vec<Transfer>) -> Self {
        Self {
            frames,
            raw_half: false,
            limits: DecodeLimits::default(),
        }
    }

    /// Each frame decoded within `limits` (from `--memory-limit`).
    #[must_use]
    pub fn with_limits(mut self, limits: DecodeLimits) -> Self {
        self.limits = limits;
        self
    }

    #[must_use]
    pub fn limits(&self) -> &DecodeLimits {
        &self.limits
    }

    /// Camera RAW frames binned 2x2 to half resolution instead of demosaiced.
    #[must_use]
    pub fn with_raw_half(mut self, half: bool) -> Self {
        self.raw_half = half;
        self
    }

    #[must_use]
    pub fn raw_half(&self) -> bool {
        self.raw_half
    }

    /// Frame `j`'s transfer (linear where none was given).
    #[must_use]
    pub fn transfer(&self, j: usize) -> &Transfer {
        self.frames.get(j).unwrap_or(&Transfer::Linear)
    }

    /// Whether any frame is linearised.
    #[must_use]
    pub fn linearises(&self) -> bool {
        self.frames.iter().any(|t| !t.is_linear())
    }

    /// The depth the stack stores frames of `source` depth at: 8-bit frames
    /// that all share one transfer keep their codes, read through
    /// [`Decoding::code_table`]; other linearised integer frames go to 16
    /// bits (an 8-bit sRGB code's dark steps are finer than 8 linear bits);
    /// linear ones stay as they are.
    #[must_use]
    pub fn storage(&self, source: SampleDepth) -> SampleDepth {
        match source {
            SampleDepth::F32 => SampleDepth::F32,
            SampleDepth::U8 if self.shared_transfer().is_some() => SampleDepth::U8,
            _ if self.linearises() => SampleDepth::U16,
            other => other,
        }
    }

    /// The one non-linear transfer every frame shares, if they do.
    fn shared_transfer(&self) -> Option<&Transfer> {
        let first = self.frames.first().filter(|t| !t.is_linear())?;
        self.frames.iter().all(|t| t == first).then_some(first)
    }

    /// For 8-bit frames kept as codes ([`Decoding::storage`]): per channel,
    /// each code's linear value, exactly the 16-bit value a linearised
    /// stack would store (so solving through it gives the same normals).
    /// `None` when the frames are not kept as codes.
    #[must_use]
    pub fn code_table(&self, source: SampleDepth, channels: usize) -> Option<CodeTable> {
        if source != SampleDepth::U8 {
            return None;
        }
        self.shared_transfer().map(|t| CodeTable::new(t, channels))
    }
}

/// Per channel, the linear value (0..=65535) of each of the 256 codes of an
/// 8-bit frame: the stack keeps the codes (half the bytes of 16-bit
/// samples) and the readers that need light look them up.
#[derive(Debug, Clone, PartialEq)]
pub struct CodeTable {
    pub(super) values: Vec<[f32; 256]>,
}

impl CodeTable {
    /// `transfer`'s table for `channels` channels (1 or 3).
    #[must_use]
    pub fn new(transfer: &Transfer, channels: usize) -> Self {
        let values = transfer
            .lut_u16(channels, 256)
            .iter()
            .map(|lut| std::array::from_fn(|k| f32::from(lut[k])))
            .collect();
        Self { values }
    }

    /// Per channel, 256 linear values.
    #[must_use]
    pub fn channels(&self) -> &[[f32; 256]] {
        &self.values
    }

    /// The linear value of `code` in channel `c`.
    #[inline(always)]
    #[must_use]
    pub fn get(&self, c: usize, code: u8) -> f32 {
        self.values[c][usize::from(code)]
    }
}

impl Decoding {
    /// When frames were linearised: the encoder back to their own codes, for
    /// the PTM and HSH fits (PTMfitter and RTIViewer fit and show the codes
    /// the camera wrote). `source` is the frames' depth as stored on disk.
    #[must_use]
    pub fn display_encoder(&self, source: SampleDepth, channels: usize) -> Option<DisplayEncoder> {
        if !self.linearises() || source == SampleDepth::F32 {
            return None;
        }
        let codes = if source == SampleDepth::U8 {
            256
        } else {
            65536
        };
        let mut distinct: Vec<&Transfer> = Vec::new();
        let mut which = Vec::with_capacity(self.frames.len());
        for t in &self.frames {
            let k = distinct.iter().position(|d| *d == t).unwrap_or_else(|| {
                distinct.push(t);
                distinct.len() - 1
            });
            which.push(k);
        }
        let tables = distinct
            .iter()
            .map(|t| {
                t.lut_u16(channels, codes)
                    .iter()
                    .map(|fwd| invert_monotone(fwd))
                    .collect()
            })
            .collect();
        Some(DisplayEncoder {
            tables,
            which,
            source,
            channels,
        })
    }
}

/// For each linear value 0..=65535, the code whose forward value is nearest.
pub(super) fn invert_monotone(fwd: &[u16]) -> Vec<u16> {
    let mut inv = Vec::with_capacity(65536);
    let mut k = 0usize;
    for x in 0..=65535u32 {
        while k + 1 < fwd.len() && u32::from(fwd[k + 1]) <= x {
            k += 1;
        }
        let below = x.abs_diff(u32::from(fwd[k]));
        let pick = if k + 1 < fwd.len() && u32::from(fwd[k + 1]).abs_diff(x) < below {
            k + 1
        } else {
            k
        };
        inv.push(pick as u16);
    }
    inv
}

/// What `report.json` says about the transfers of a set of images.
#[derive(Debug, Clone, Default, PartialEq, serde::Serialize, serde::Deserialize)]
pub struct TransferSummary {
    /// `--input-transfer` as given (`auto` by default).
    pub request: String,
    /// How many images each transfer was used for.
    pub used: BTreeMap<String, usize>,
    /// Why, once per distinct reason, with how many images.
    pub reasons: BTreeMap<String, usize>,
    /// Whether the samples were linearised (stored at 16 bits).
    pub linearised: bool,
    /// Every image's transfer and why, as runs of consecutive images (in
    /// the light file's order) that share both.
    #[serde(default)]
    pub runs: Vec<TransferRun>,
}

/// Consecutive images with the same transfer, for the same reason.
#[derive(Debug, Clone, PartialEq, Eq, serde::Serialize, serde::Deserialize)]
pub struct TransferRun {
    /// The run's first image: its index (0-based) and file.
    pub first: usize,
    pub count: usize,
    pub first_file: String,
    pub last_file: String,
    pub transfer: String,
    pub source: String,
}

/// How many files a warning names before it gives the count of the rest.
pub(super) const NAMED_IN_WARNINGS: usize = 3;

/// `a.png, b.png, c.png and 4 more`: the first files of `paths` by name.
pub(super) fn name_some<'a>(paths: impl ExactSizeIterator<Item = &'a PathBuf>) -> String {
    let n = paths.len();
    let names: Vec<String> = paths
        .take(NAMED_IN_WARNINGS)
        .map(|p| {
            p.file_name().map_or_else(
                || p.display().to_string(),
                |f| f.to_string_lossy().into_owned(),
            )
        })
        .collect();
    if n > NAMED_IN_WARNINGS {
        format!("{} and {} more", names.join(", "), n - NAMED_IN_WARNINGS)
    } else {
        names.join(", ")
    }
}

/// The transfers of a set of images, with a report and warnings.
#[derive(Debug, Clone)]
pub struct Survey {
    pub decoding: Decoding,
    pub summary: TransferSummary,
    pub warnings: Vec<String>,
}

/// Reads every image's tags (in parallel) and decides its transfer.
/// `what` names the set in warnings ("the frames", "the white sheet");
/// `forced_by` says why, when `request` is not `auto`.
pub fn survey(
    paths: &[PathBuf],
    request: TransferRequest,
    forced_by: &str,
    what: &str,
) -> Result<Survey, StackError> {
    let choices: Vec<Choice> = if request == TransferRequest::Auto {
        paths
            .par_iter()
            .map(|p| read_tags(p).map(|t| decide(&t, request, forced_by)))
            .collect::<Result<_, _>>()?
    } else {
        let c = decide(&ColourTags::default(), request, forced_by);
        vec![c; paths.len()]
    };
    let mut summary = TransferSummary {
        request: request.to_string(),
        ..TransferSummary::default()
    };
    for (j, (c, p)) in choices.iter().zip(paths).enumerate() {
        let id = c.transfer.id();
        *summary.used.entry(id.clone()).or_default() += 1;
        *summary.reasons.entry(c.reason.clone()).or_default() += 1;
        let file = p.display().to_string();
        match summary.runs.last_mut() {
            Some(run) if run.transfer == id && run.source == c.reason => {
                run.count += 1;
                run.last_file = file;
            }
            _ => summary.runs.push(TransferRun {
                first: j,
                count: 1,
                first_file: file.clone(),
                last_file: file,
                transfer: id,
                source: c.reason.clone(),
            }),
        }
    }
    let mut warnings = Vec::new();
    if summary.used.len() > 1 {
        // The most common transfer by count; the others name their files.
        let common = summary
            .used
            .iter()
            .max_by_key(|(_, n)| **n)
            .map(|(t, _)| t.clone())
            .unwrap_or_default();
        let list: Vec<String> = summary
            .used
            .iter()
            .map(|(t, n)| {
                if *t == common {
                    format!("{n} {t}")
                } else {
                    let files: Vec<&PathBuf> = choices
                        .iter()
                        .zip(paths)
                        .filter(|(c, _)| c.transfer.id() == *t)
                        .map(|(_, p)| p)
                        .collect();
                    format!("{n} {t}: {}", name_some(files.into_iter()))
                }
            })
            .collect();
        warnings.push(format!(
            "{what} mix transfer functions ({}); each image is linearised by its own, but a mixed set usually means files from different sources: check them, or force one with --input-transfer",
            list.join("; ")
        ));
    }
    let ignored: Vec<(&PathBuf, &String)> = choices
        .iter()
        .zip(paths)
        .filter_map(|(c, p)| c.ignored_tag.as_ref().map(|why| (p, why)))
        .collect();
    if let Some((first, why)) = ignored.first() {
        let first_name = name_some(std::iter::once(*first));
        let others = if ignored.len() > 1 {
            format!(
                " ({} of {what} in all: {})",
                ignored.len(),
                name_some(ignored.iter().map(|(p, _)| *p))
            )
        } else {
            String::new()
        };
        warnings.push(format!(
            "{first_name} carries a colour tag that cannot be right: {why}{others}; the file's other tags, or with none its bit depth, decided its transfer instead (report.json input_transfer has each image's): check the files, or force the transfer with --input-transfer"
        ));
    }
    let deep = choices.iter().filter(|c| c.deep_with_gamma_tag).count();
    if deep > 0 {
        warnings.push(format!(
            "{deep} of {what} are 16-bit or float yet carry a non-linear colour tag, and were linearised by it; if the data are linear (as most 16-bit captures are), pass --input-transfer linear"
        ));
    }
    let decoding = Decoding::new(choices.into_iter().map(|c| c.transfer).collect());
    summary.linearised = decoding.linearises();
    Ok(Survey {
        decoding,
        summary,
        warnings,
    })
}
