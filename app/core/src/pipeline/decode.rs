//! The decode stage: the frames read into memory, into a band store, or
//! streamed a band of rows at a time from the PNG files.

use super::*;

/// What the decode stage reads.
pub(super) struct DecodeRequest<'a> {
    pub(super) opts: &'a Options,
    pub(super) input: &'a Inputs,
    pub(super) lit: &'a Lit,
    pub(super) scratch_dir: &'a Path,
    /// How the capture folder's frames were checked: unhashed frames (a
    /// preloaded store was offered) are hashed after all if they are decoded.
    pub(super) check: input::FrameCheck,
}

/// The frames decoded: each one's transfer undone, in memory or into bands
/// within the memory budget.
pub(super) struct Decoded {
    pub(super) source: bands::Source,
    pub(super) layout: Layout,
    /// The frames came decoded from the capture (the kiosk).
    pub(super) preloaded: bool,
    pub(super) limit_bytes: u64,
    /// The frames as stored.
    pub(super) source_info: stack::ImageInfo,
    /// The frames as decoded (16 bits where they were linearised).
    pub(super) info: stack::ImageInfo,
    /// For demosaiced RAW frames: the filter pattern.
    pub(super) cfa: Option<CfaPattern>,
    /// Back to the files' codes, for fits of linearised frames.
    pub(super) display: Option<DisplayEncoder>,
    pub(super) transfer: TransferSummary,
}

/// [`Decoded`] once its band store is removed: what the report needs.
pub(super) struct DecodedInfo {
    pub(super) source_info: stack::ImageInfo,
    pub(super) info: stack::ImageInfo,
    pub(super) transfer: TransferSummary,
}

impl DecodeRequest<'_> {
    /// Surveys the frames' transfers, checks the sizes, plans the layout and
    /// decodes (or takes the preloaded store when it holds these frames).
    pub(super) fn run(
        &self,
        preloaded: Option<bands::BandStore>,
        warnings: &mut Vec<String>,
        progress: &Progress<'_>,
    ) -> Result<Decoded, Error> {
        let (opts, lp_path) = (self.opts, &self.input.lp_path);
        let paths = self.input.lights.images();
        let first = paths.first().ok_or(StackError::Empty)?;
        let limit_bytes = opts
            .process
            .memory_limit_bytes
            .unwrap_or_else(default_memory_limit);
        // No single frame may need more than the whole budget to decode;
        // every header is checked (plausible, within it, the first one's
        // size) before a pixel is allocated.
        let limits = stack::DecodeLimits::new(limit_bytes);
        stack::check_headers(&paths, &limits)?;
        let (request, forced_by) = input::frames_transfer(
            opts.process.input_transfer,
            self.input.capture.as_ref(),
            lp_path,
        )?;
        let mut survey = transfer::survey(&paths, request, &forced_by, "the frames")?;
        survey.decoding = survey
            .decoding
            .with_raw_half(opts.process.raw_half)
            .with_limits(limits);
        warnings.extend(survey.warnings.iter().cloned());
        // The frames as stored, and for demosaiced RAW frames the filter
        // pattern, each pixel's normal then coming from its own photosite (one
        // decode of the first RAW frame gives both).
        let (source_info, cfa) = if wedgelight_processing::raw::is_raw(first) {
            wedgelight_processing::raw::probe_limited(first, opts.process.raw_half, &limits)?
        } else {
            (stack::probe_limited(first, &limits)?, None)
        };
        let info = stack::ImageInfo {
            depth: survey.decoding.storage(source_info.depth),
            ..source_info
        };
        // 8-bit frames kept as codes give the fits their codes as they are.
        let display = survey
            .decoding
            .code_table(info.depth, info.channels)
            .is_none()
            .then(|| {
                survey
                    .decoding
                    .display_encoder(source_info.depth, info.channels)
            })
            .flatten();
        let directions = &self.lit.directions;
        if directions.len() < 3 {
            return Err(Error::new(format!(
                "light file {} lists only {} lights, and photometric stereo needs at least 3",
                lp_path.display(),
                directions.len()
            )));
        }
        if opts
            .process
            .ptm
            .and_then(PtmRequest::jpeg_quality)
            .is_some()
            && !info.width.is_multiple_of(8)
        {
            return Err(Error::options(crate::sentence!(
                Setting::PtmJpeg,
                format!(
                    " needs an image width that is a multiple of 8, and these images are {} wide; leave out ",
                    info.width
                ),
                Setting::PtmJpeg,
                " to write LRGB",
            )));
        }
        let preloaded = preloaded
            .filter(|s| s.plan().info == info)
            .and_then(|s| s.slots_of(&paths).and_then(|slots| s.select(&slots)));
        let (layout, source, preloaded) = match preloaded {
            Some(store) => (
                Layout::Banded(*store.plan()),
                bands::Source::Banded(store),
                true,
            ),
            None => {
                // The store could not be used: the files are read after all,
                // so they are hashed first as for any capture folder.
                if self.check == input::FrameCheck::SizesOnly && self.input.capture.is_some() {
                    input::verify_capture_frames(&opts.input)?;
                }
                let budget = self.budget(limit_bytes);
                let layout =
                    bands::plan(&info, paths.len(), &budget, rayon::current_num_threads())?;
                // A band store over the scratch limit, or without room: PNG
                // frames are read a band at a time instead (or refused).
                let scratch_limit = opts
                    .process
                    .scratch_limit_bytes
                    .unwrap_or(stream::DEFAULT_SCRATCH_LIMIT_BYTES);
                let streamed = stream::choose(
                    layout,
                    &paths,
                    &survey.decoding,
                    self.scratch_dir,
                    scratch_limit,
                )?;
                let source = match streamed {
                    Some(streams) => bands::Source::Streamed(streams),
                    None => {
                        bands::load(&paths, layout, self.scratch_dir, &survey.decoding, progress)
                            .map_err(|e| match e {
                                bands::BandError::Stack(StackError::TooLarge(..)) => Error::new(
                                    format!("the images of light file {}: {e}", lp_path.display()),
                                ),
                                other => other.into(),
                            })?
                    }
                };
                (layout, source, false)
            }
        };
        Ok(Decoded {
            source,
            layout,
            preloaded,
            limit_bytes,
            source_info,
            info,
            cfa,
            display,
            transfer: survey.summary,
        })
    }

    /// The memory budget: the limit, and what each pixel needs besides the stack.
    pub(super) fn budget(&self, limit_bytes: u64) -> Budget {
        Budget {
            limit_bytes,
            per_pixel_bytes: per_pixel_bytes(self.opts)
                + if self.lit.near.is_some() {
                    // A pass's whole PsResult beside the last one (30 bytes a
                    // pixel), the heights (4) and the Poisson solver's arrays (32).
                    30 + 4 + 32
                } else {
                    0
                },
            force_bands: false,
        }
    }
}

impl Decoded {
    /// Warns when the calibration was made at another aspect ratio.
    pub(super) fn check_calibration_size(
        &self,
        calibration: Option<&LightCalibration>,
        warnings: &mut Vec<String>,
    ) {
        let (w, h) = (self.info.width, self.info.height);
        if let Some([cw, ch]) = calibration.and_then(|c| c.image_size) {
            if cw * h != ch * w {
                warnings.push(format!(
                    "the calibration was made on {cw}x{ch} images but these are {w}x{h}: its fall-off field is stretched to fit"
                ));
            }
        }
    }

    /// How the stack was held, for the report.
    pub(super) fn memory_summary(&self) -> MemorySummary {
        let source = &self.source;
        MemorySummary {
            limit_bytes: self.limit_bytes,
            layout: match (self.layout, source) {
                (_, bands::Source::Streamed(_)) => "streamed",
                (Layout::InMemory, _) => "in-memory",
                (Layout::Banded(_), _) => "banded",
            }
            .to_owned(),
            bands: source.band_count(),
            rows_per_band: match self.layout {
                Layout::InMemory => self.info.height,
                Layout::Banded(p) => p.rows_per_band,
            },
            band_bytes: match self.layout {
                Layout::InMemory => source.stack_bytes(),
                Layout::Banded(p) => p.band_bytes(0),
            },
            scratch_bytes: match source {
                bands::Source::Banded(s) => s.scratch_bytes(),
                bands::Source::Memory(_) | bands::Source::Streamed(_) => 0,
            },
            scratch_dir: match source {
                bands::Source::Banded(s) => {
                    s.scratch_path().parent().map(|d| d.display().to_string())
                }
                bands::Source::Memory(_) | bands::Source::Streamed(_) => None,
            },
            // Reads of the frames, over every solve pass (near lights: one each).
            passes: match source {
                bands::Source::Streamed(s) => Some(s.stats().passes),
                bands::Source::Memory(_) | bands::Source::Banded(_) => None,
            },
            frames_preloaded: self.preloaded,
        }
    }

    /// Drops the stack (and removes its band store), keeping what the report needs.
    pub(super) fn without_source(self) -> DecodedInfo {
        DecodedInfo {
            source_info: self.source_info,
            info: self.info,
            transfer: self.transfer,
        }
    }
}
