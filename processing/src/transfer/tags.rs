//! The colour tags of a file (PNG sRGB/gAMA/iCCP, JPEG ICC and EXIF, TIFF)
//! read before any pixel, and the transfer they decide.

use super::*;

/// The colour tags of one image, read from its header alone.
#[derive(Debug, Clone, Default, PartialEq)]
pub struct ColourTags {
    /// `PNG`, `JPEG`, `TIFF`, `EXR` or `image`.
    pub format: &'static str,
    /// Bits per sample as stored (32 for float).
    pub bits: u32,
    pub float: bool,
    pub icc: Option<Vec<u8>>,
    /// A PNG `sRGB` chunk.
    pub srgb_chunk: bool,
    /// A PNG `gAMA` chunk: the encoding exponent (0.45455 for a 2.2 display gamma).
    pub file_gamma: Option<f32>,
    /// EXIF ColorSpace (0xA001): 1 sRGB, 0xFFFF uncalibrated.
    pub exif_color_space: Option<u16>,
    /// EXIF InteroperabilityIndex: `R98` (sRGB) or `R03` (Adobe RGB).
    pub exif_interop: Option<String>,
    /// An embedded ICC profile that could not be taken out of the file
    /// (too large, or its compressed data corrupt), and why.
    pub icc_unreadable: Option<String>,
}

/// The largest ICC profile read: real profiles, LUT-based ones included,
/// are well under 1 MiB; a larger one is a decompression bomb or damage.
pub const MAX_ICC_BYTES: usize = 4 << 20;

/// The display gammas a PNG `gAMA` chunk may give: every real transfer
/// lies between 1.0 (linear) and 2.8 (PAL), and at 5 a mid-grey code is
/// already 3 % of white; beyond, the tag is a writer's bug (a gamma of
/// 100000 from `gAMA 1`, a unit mistaken), and is ignored, as libpng and
/// browsers ignore an invalid one.
pub const GAMMA_RANGE: std::ops::RangeInclusive<f32> = 0.2..=5.0;

/// The transfer chosen for one image, and why.
#[derive(Debug, Clone, PartialEq)]
pub struct Choice {
    pub transfer: Transfer,
    pub reason: String,
    /// 16-bit or float data tagged with a non-linear curve: worth a warning,
    /// as many tools tag linear data so by default.
    pub deep_with_gamma_tag: bool,
    /// A colour tag the file carries that makes no sense (or cannot be
    /// read) and was ignored, and why: worth a warning naming the file.
    pub ignored_tag: Option<String>,
}

/// Decides one image's transfer from its tags and the user's request.
#[must_use]
pub fn decide(tags: &ColourTags, request: TransferRequest, forced_by: &str) -> Choice {
    let forced = |transfer| Choice {
        transfer,
        reason: forced_by.to_owned(),
        deep_with_gamma_tag: false,
        ignored_tag: None,
    };
    match request {
        TransferRequest::Linear => return forced(Transfer::Linear),
        TransferRequest::Srgb => return forced(Transfer::Srgb),
        TransferRequest::Gamma(g) => return forced(Transfer::Gamma(g)),
        TransferRequest::Auto => {}
    }
    if tags.format == "RAW" {
        return Choice {
            transfer: Transfer::Linear,
            reason: "camera RAW: linear sensor data".to_owned(),
            deep_with_gamma_tag: false,
            ignored_tag: None,
        };
    }
    let deep = tags.bits > 8;
    let mut ignored: Option<String> = tags
        .icc_unreadable
        .as_ref()
        .map(|why| format!("its ICC profile was not used: {why}"));
    let tagged = |transfer: Transfer, reason: String, ignored: &Option<String>| Choice {
        deep_with_gamma_tag: deep && !transfer.is_linear(),
        transfer,
        reason: match ignored {
            Some(why) => format!("{reason} ({why})"),
            None => reason,
        },
        ignored_tag: ignored.clone(),
    };
    if let Some(icc) = &tags.icc {
        match icc_transfer(icc) {
            Ok((t, name)) => {
                return tagged(t, format!("embedded ICC profile {name:?}"), &None);
            }
            Err(why) => ignored = Some(format!("its ICC profile was not used: {why}")),
        }
    }
    if tags.srgb_chunk {
        return tagged(Transfer::Srgb, "PNG sRGB chunk".to_owned(), &ignored);
    }
    if let Some(g) = tags.file_gamma {
        let decode = 1.0 / g;
        if !(g.is_finite() && GAMMA_RANGE.contains(&decode)) {
            let gamma = format!(
                "its PNG gAMA chunk of {g} (display gamma {decode:.5}) is outside {} to {} and was not used",
                GAMMA_RANGE.start(),
                GAMMA_RANGE.end()
            );
            ignored = Some(match ignored {
                Some(icc) => format!("{icc}; {gamma}"),
                None => gamma,
            });
        } else if (decode - 1.0).abs() < 0.01 {
            return tagged(
                Transfer::Linear,
                "PNG gAMA chunk of 1.0".to_owned(),
                &ignored,
            );
        } else {
            return tagged(
                Transfer::Gamma(decode),
                format!("PNG gAMA chunk of {g:.5} (display gamma {decode:.2})"),
                &ignored,
            );
        }
    }
    let unreadable = ignored
        .as_ref()
        .map_or_else(String::new, |why| format!(" ({why})"));
    match (tags.exif_color_space, tags.exif_interop.as_deref()) {
        (Some(1), _) => return tagged(Transfer::Srgb, "EXIF ColorSpace sRGB".to_owned(), &ignored),
        (Some(_), Some("R03")) => {
            return tagged(
                Transfer::Gamma(ADOBE_RGB_GAMMA),
                "EXIF ColorSpace uncalibrated with the Adobe RGB (R03) index".to_owned(),
                &ignored,
            )
        }
        _ => {}
    }
    if tags.float || deep {
        Choice {
            transfer: Transfer::Linear,
            reason: format!(
                "{}-bit {} with no colour tag: linear assumed{unreadable}",
                tags.bits, tags.format
            ),
            deep_with_gamma_tag: false,
            ignored_tag: ignored,
        }
    } else {
        Choice {
            transfer: Transfer::Srgb,
            reason: format!(
                "8-bit {} with no colour tag: sRGB assumed, as cameras write{unreadable}",
                tags.format
            ),
            deep_with_gamma_tag: false,
            ignored_tag: ignored,
        }
    }
}

/// What the png crate may allocate while reading a PNG's header: the chunks
/// before the pixels (EXIF, iCCP) and the inflated profile.
pub(super) const PNG_HEADER_BYTES: usize = MAX_ICC_BYTES + (4 << 20);

/// Reads an image's colour tags from its header, without decoding pixels.
pub fn read_tags(path: &Path) -> Result<ColourTags, StackError> {
    let open = |e: std::io::Error| StackError::Open(path.to_path_buf(), e.to_string());
    let corrupt = |e: String| StackError::Decode(path.to_path_buf(), e);
    if crate::raw::is_raw(path) {
        // Sensor data: linear, whatever its container's tags say.
        std::fs::metadata(path).map_err(open)?;
        return Ok(ColourTags {
            format: "RAW",
            bits: 16,
            ..ColourTags::default()
        });
    }
    let mut head = [0u8; 8];
    {
        let mut f = std::fs::File::open(path).map_err(open)?;
        let mut n = 0;
        while n < head.len() {
            match f.read(&mut head[n..]).map_err(open)? {
                0 => break,
                k => n += k,
            }
        }
    }
    let format = sniff(&head);
    let file = || std::fs::File::open(path).map(BufReader::new).map_err(open);
    match format {
        "PNG" => {
            // The chunks' own walk says whether there is an iCCP chunk; the
            // png crate inflates it within a bound (a zlib bomb of 1 MB
            // inflates to 1 GB) and drops it silently beyond.
            let layout = crate::headers::png_layout(&mut std::fs::File::open(path).map_err(open)?)
                .map_err(corrupt)?;
            let mut decoder = png::Decoder::new_with_limits(
                file()?,
                png::Limits {
                    bytes: PNG_HEADER_BYTES,
                },
            );
            decoder.set_ignore_text_chunk(true);
            let reader = decoder.read_info().map_err(|e| corrupt(e.to_string()))?;
            let info = reader.info();
            let icc = info
                .icc_profile
                .as_ref()
                .map(|c| c.to_vec())
                .filter(|c| c.len() <= MAX_ICC_BYTES);
            let icc_unreadable = (layout.iccp_bytes.is_some() && icc.is_none()).then(|| {
                format!(
                    "its iCCP chunk does not inflate to a profile of at most {} MiB",
                    MAX_ICC_BYTES >> 20
                )
            });
            let bits = match info.bit_depth {
                png::BitDepth::Sixteen => 16,
                _ => 8,
            };
            let (exif_color_space, exif_interop) = info
                .exif_metadata
                .as_deref()
                .map_or((None, None), exif_color_space);
            Ok(ColourTags {
                format,
                bits,
                float: false,
                icc,
                srgb_chunk: info.srgb.is_some(),
                file_gamma: info.gama_chunk.map(|g| g.into_value()),
                exif_color_space,
                exif_interop,
                icc_unreadable,
            })
        }
        "JPEG" => {
            let j = jpeg_tags(&mut file()?).map_err(corrupt)?;
            let (cs, interop) = j.exif.as_deref().map_or((None, None), exif_color_space);
            let too_large = j.icc.as_ref().is_some_and(|c| c.len() > MAX_ICC_BYTES);
            Ok(ColourTags {
                format,
                bits: j.bits,
                float: false,
                icc: j.icc.filter(|_| !too_large),
                exif_color_space: cs,
                exif_interop: interop,
                icc_unreadable: too_large
                    .then(|| format!("its ICC profile is larger than {} MiB", MAX_ICC_BYTES >> 20)),
                ..ColourTags::default()
            })
        }
        _ => {
            use image::ImageDecoder;
            let reader = image::ImageReader::open(path)
                .map_err(open)?
                .with_guessed_format()
                .map_err(open)?;
            let mut decoder = reader.into_decoder().map_err(|e| corrupt(e.to_string()))?;
            let color = decoder.color_type();
            let float = matches!(color, image::ColorType::Rgb32F | image::ColorType::Rgba32F);
            let bits = (color.bytes_per_pixel() as u32 * 8) / u32::from(color.channel_count());
            Ok(ColourTags {
                format,
                bits,
                float,
                icc: decoder.icc_profile().ok().flatten(),
                ..ColourTags::default()
            })
        }
    }
}

/// What a JPEG's header says about colour (and its frame: size and sampling).
#[derive(Debug, Clone, Default, PartialEq)]
pub struct JpegTags {
    pub bits: u32,
    /// The first start-of-frame segment.
    pub frame: Option<crate::headers::JpegFrame>,
    /// The ICC profile, its APP2 chunks joined in order.
    pub icc: Option<Vec<u8>>,
    /// The EXIF block (a TIFF structure), from APP1.
    pub exif: Option<Vec<u8>>,
}

/// Walks a JPEG's markers up to the first scan: precision, ICC and EXIF.
/// Reads only the header (tens of kilobytes), never the entropy-coded data.
pub fn jpeg_tags(r: &mut impl Read) -> Result<JpegTags, String> {
    // A header beyond this is not a camera file's: refuse rather than read on.
    const MAX_HEADER_BYTES: usize = 32 << 20;
    let byte = |r: &mut dyn Read| -> Result<u8, String> {
        let mut b = [0u8; 1];
        r.read_exact(&mut b)
            .map_err(|_| "the JPEG header ends early".to_owned())?;
        Ok(b[0])
    };
    if byte(r)? != 0xFF || byte(r)? != 0xD8 {
        return Err("not a JPEG (no start-of-image marker)".to_owned());
    }
    let mut out = JpegTags {
        bits: 8,
        ..JpegTags::default()
    };
    let mut icc_chunks: BTreeMap<u8, Vec<u8>> = BTreeMap::new();
    let mut read = 2usize;
    loop {
        let mut m = byte(r)?;
        // Bytes before a marker are skipped, as libjpeg does (with a
        // warning); 0xFF fill bytes before it are legal.
        while m != 0xFF {
            read += 1;
            if read > MAX_HEADER_BYTES {
                return Err("the JPEG header is larger than 32 MiB".to_owned());
            }
            m = byte(r)?;
        }
        while m == 0xFF {
            read += 1;
            if read > MAX_HEADER_BYTES {
                return Err("the JPEG header is larger than 32 MiB".to_owned());
            }
            m = byte(r)?;
        }
        match m {
            0x00 | 0xD8 | 0x01 | 0xD0..=0xD7 => continue,
            0xDA | 0xD9 => break,
            _ => {}
        }
        let len = usize::from(u16::from_be_bytes([byte(r)?, byte(r)?]));
        if len < 2 {
            return Err(format!("marker 0x{m:02X} has a length of {len}"));
        }
        read += len + 2;
        if read > MAX_HEADER_BYTES {
            return Err("the JPEG header is larger than 32 MiB".to_owned());
        }
        let mut payload = vec![0u8; len - 2];
        r.read_exact(&mut payload)
            .map_err(|_| "the JPEG header ends early".to_owned())?;
        match m {
            0xE1 if payload.starts_with(b"Exif\0\0") && out.exif.is_none() => {
                out.exif = Some(payload[6..].to_vec());
            }
            0xE2 if payload.starts_with(b"ICC_PROFILE\0") && payload.len() >= 14 => {
                icc_chunks.insert(payload[12], payload[14..].to_vec());
            }
            // Start of frame (not DHT 0xC4, JPG 0xC8, DAC 0xCC): its precision.
            0xC0..=0xCF if !matches!(m, 0xC4 | 0xC8 | 0xCC) && out.frame.is_none() => {
                if let Some(&p) = payload.first() {
                    out.bits = u32::from(p);
                }
                out.frame = crate::headers::JpegFrame::parse(m, &payload);
            }
            _ => {}
        }
    }
    if !icc_chunks.is_empty() {
        out.icc = Some(icc_chunks.into_values().flatten().collect());
    }
    Ok(out)
}

/// EXIF ColorSpace (0xA001) and InteroperabilityIndex, from a TIFF-structured
/// EXIF block. Every offset is checked: garbage gives `None`, never a panic.
#[must_use]
pub fn exif_color_space(tiff: &[u8]) -> (Option<u16>, Option<String>) {
    let le = match tiff.get(0..4) {
        Some(b"II*\0") => true,
        Some(b"MM\0*") => false,
        _ => return (None, None),
    };
    let u16_at = |o: usize| -> Option<u16> {
        let b = tiff.get(o..o + 2)?;
        Some(if le {
            u16::from_le_bytes([b[0], b[1]])
        } else {
            u16::from_be_bytes([b[0], b[1]])
        })
    };
    let u32_at = |o: usize| -> Option<u32> {
        let b = tiff.get(o..o + 4)?;
        let a = [b[0], b[1], b[2], b[3]];
        Some(if le {
            u32::from_le_bytes(a)
        } else {
            u32::from_be_bytes(a)
        })
    };
    // The entry of `tag` in the IFD at `ifd`: the offset of its value field.
    let find = |ifd: usize, tag: u16| -> Option<usize> {
        let n = usize::from(u16_at(ifd)?);
        (0..n.min(1000))
            .map(|i| ifd + 2 + 12 * i)
            .find(|&e| u16_at(e) == Some(tag))
            .map(|e| e + 8)
    };
    let Some(ifd0) = u32_at(4).map(|o| o as usize) else {
        return (None, None);
    };
    let Some(exif_ifd) = find(ifd0, 0x8769).and_then(&u32_at).map(|o| o as usize) else {
        return (None, None);
    };
    let space = find(exif_ifd, 0xA001).and_then(&u16_at);
    let interop = find(exif_ifd, 0xA005)
        .and_then(&u32_at)
        .and_then(|o| find(o as usize, 0x0001))
        .and_then(|v| tiff.get(v..v + 3))
        .map(|b| String::from_utf8_lossy(b).into_owned());
    (space, interop)
}
