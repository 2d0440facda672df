//! Linear light from camera files.
//!
//! Photometric stereo needs samples proportional to radiance. Camera JPEGs,
//! and most 8-bit PNG and TIFF files, store a tone-mapped signal instead
//! (sRGB, Adobe RGB's gamma 2.2, ProPhoto's 1.8). Each image's transfer
//! function is decided from its own tags ([`read_tags`], [`decide`]), in the
//! order the PNG specification gives them precedence:
//!
//! 1. an embedded ICC profile's tone curves (through moxcms);
//! 2. a PNG `sRGB` chunk;
//! 3. a PNG `gAMA` chunk;
//! 4. EXIF ColorSpace (1: sRGB; "uncalibrated" with the DCF `R03` index: Adobe RGB);
//! 5. otherwise sRGB for 8-bit data and linear for 16-bit and float data.
//!
//! The decoders then undo it with a look-up table per channel ([`Transfer::lut_u16`]),
//! into 16-bit storage, so that the shadows of an 8-bit frame keep their steps.

use std::collections::BTreeMap;
use std::io::{BufReader, Read};
use std::path::{Path, PathBuf};

use moxcms::{ColorProfile, DataColorSpace, ProfileText, ToneReprCurve};
use rayon::prelude::*;

use crate::stack::{DecodeLimits, SampleDepth, StackError};

mod curves;
mod display;
mod plan;
mod tags;

pub use curves::*;
pub use display::*;
pub use plan::*;
pub use tags::*;

/// Adobe RGB (1998)'s exponent, 563/256, as its specification writes it.
pub const ADOBE_RGB_GAMMA: f32 = 2.199_218_8;

/// What the user asked for with `--input-transfer`.
#[derive(Debug, Clone, Copy, PartialEq, Default)]
pub enum TransferRequest {
    /// Decide each image from its tags.
    #[default]
    Auto,
    Linear,
    Srgb,
    /// A pure power law: linear = code^G.
    Gamma(f32),
}

/// Why a `--input-transfer` value is not understood.
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
#[error("unknown input transfer {0:?}; use auto, linear, srgb or gamma:G with G between 0.1 and 10 (for example gamma:2.2)")]
pub struct TransferError(pub String);

impl std::str::FromStr for TransferRequest {
    type Err = TransferError;

    fn from_str(s: &str) -> Result<Self, Self::Err> {
        let t = s.trim().to_ascii_lowercase();
        match t.as_str() {
            "auto" => Ok(Self::Auto),
            "linear" => Ok(Self::Linear),
            "srgb" => Ok(Self::Srgb),
            _ => {
                let g = t
                    .strip_prefix("gamma:")
                    .and_then(|g| g.parse::<f32>().ok())
                    .filter(|g| g.is_finite() && (0.1..=10.0).contains(g))
                    .ok_or_else(|| TransferError(s.to_owned()))?;
                Ok(if (g - 1.0).abs() < 1e-6 {
                    Self::Linear
                } else {
                    Self::Gamma(g)
                })
            }
        }
    }
}

impl std::fmt::Display for TransferRequest {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        match self {
            Self::Auto => f.write_str("auto"),
            Self::Linear => f.write_str("linear"),
            Self::Srgb => f.write_str("srgb"),
            Self::Gamma(g) => write!(f, "gamma:{g}"),
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use proptest::prelude::*;

    #[test]
    fn requests_parse_and_print() {
        assert_eq!("auto".parse(), Ok(TransferRequest::Auto));
        assert_eq!("sRGB".parse(), Ok(TransferRequest::Srgb));
        assert_eq!("linear".parse(), Ok(TransferRequest::Linear));
        assert_eq!("gamma:2.2".parse(), Ok(TransferRequest::Gamma(2.2)));
        assert_eq!("gamma:1".parse(), Ok(TransferRequest::Linear));
        for bad in [
            "",
            "rec709",
            "gamma:",
            "gamma:0",
            "gamma:-2",
            "gamma:nan",
            "gamma:20",
        ] {
            let e = bad.parse::<TransferRequest>().unwrap_err();
            assert!(e.to_string().contains("unknown input transfer"), "{e}");
        }
        assert_eq!(TransferRequest::Gamma(1.8).to_string(), "gamma:1.8");
    }

    #[test]
    fn srgb_round_trips_and_matches_the_standard() {
        for k in 0..=255 {
            let v = k as f32 / 255.0;
            assert!((linear_to_srgb(srgb_to_linear(v)) - v).abs() < 1e-5);
        }
        // IEC 61966-2-1 reference points.
        assert!((srgb_to_linear(0.5) - 0.214_041).abs() < 1e-5);
        assert!((srgb_to_linear(0.04045) - 0.003_130_8).abs() < 1e-6);
        let lut = Transfer::Srgb.lut_u16(3, 256);
        assert_eq!(lut.len(), 3);
        assert_eq!((lut[0][0], lut[0][255]), (0, 65535));
        assert!(lut[0].windows(2).all(|w| w[0] <= w[1]));
    }

    fn tags(bits: u32) -> ColourTags {
        ColourTags {
            format: "PNG",
            bits,
            ..ColourTags::default()
        }
    }

    #[test]
    fn defaults_follow_the_bit_depth_and_tags_win() {
        let a = TransferRequest::Auto;
        assert_eq!(decide(&tags(8), a, "").transfer, Transfer::Srgb);
        assert_eq!(decide(&tags(16), a, "").transfer, Transfer::Linear);
        let gamma1 = ColourTags {
            file_gamma: Some(1.0),
            ..tags(8)
        };
        assert_eq!(decide(&gamma1, a, "").transfer, Transfer::Linear);
        let g22 = ColourTags {
            file_gamma: Some(0.454_55),
            ..tags(16)
        };
        let c = decide(&g22, a, "");
        assert!(matches!(c.transfer, Transfer::Gamma(g) if (g - 2.2).abs() < 1e-3));
        assert!(c.deep_with_gamma_tag);
        let both = ColourTags {
            srgb_chunk: true,
            ..g22
        };
        assert_eq!(decide(&both, a, "").transfer, Transfer::Srgb);
        let adobe = ColourTags {
            exif_color_space: Some(0xFFFF),
            exif_interop: Some("R03".into()),
            ..tags(8)
        };
        assert_eq!(
            decide(&adobe, a, "").transfer,
            Transfer::Gamma(ADOBE_RGB_GAMMA)
        );
        let forced = decide(&gamma1, TransferRequest::Srgb, "--input-transfer srgb");
        assert_eq!(forced.transfer, Transfer::Srgb);
        assert_eq!(forced.reason, "--input-transfer srgb");
    }

    #[test]
    fn icc_profiles_give_their_tone_curves() {
        let adobe = ColorProfile::new_adobe_rgb().encode().unwrap();
        let c = decide(
            &ColourTags {
                icc: Some(adobe),
                ..tags(8)
            },
            TransferRequest::Auto,
            "",
        );
        let Transfer::Icc(_) = &c.transfer else {
            panic!("{c:?}")
        };
        // Adobe RGB is a pure 2.2 power law.
        let lut = c.transfer.lut_u16(3, 256);
        let expect = (0.5f32.powf(ADOBE_RGB_GAMMA) * 65535.0).round();
        assert!((f32::from(lut[1][128]) - expect * (128.0f32 / 127.5).powf(2.2)).abs() < 80.0);
        let mut linear = ColorProfile::new_srgb();
        linear.red_trc = Some(ToneReprCurve::Lut(vec![]));
        linear.green_trc = Some(ToneReprCurve::Lut(vec![]));
        linear.blue_trc = Some(ToneReprCurve::Lut(vec![]));
        let c = decide(
            &ColourTags {
                icc: Some(linear.encode().unwrap()),
                ..tags(8)
            },
            TransferRequest::Auto,
            "",
        );
        assert_eq!(c.transfer, Transfer::Linear);
        // A broken profile falls back to the default, and says so.
        let c = decide(
            &ColourTags {
                icc: Some(vec![1, 2, 3]),
                ..tags(8)
            },
            TransferRequest::Auto,
            "",
        );
        assert_eq!(c.transfer, Transfer::Srgb);
        assert!(
            c.reason.contains("ICC profile was not used"),
            "{}",
            c.reason
        );
    }

    fn exif_block(le: bool, space: u16, interop: Option<&[u8; 3]>) -> Vec<u8> {
        let w16 = |v: u16| if le { v.to_le_bytes() } else { v.to_be_bytes() };
        let w32 = |v: u32| if le { v.to_le_bytes() } else { v.to_be_bytes() };
        let mut b = Vec::new();
        b.extend_from_slice(if le { b"II*\0" } else { b"MM\0*" });
        b.extend_from_slice(&w32(8));
        // IFD0 at 8: one entry, the EXIF IFD pointer, to offset 26.
        b.extend_from_slice(&w16(1));
        b.extend_from_slice(&w16(0x8769));
        b.extend_from_slice(&w16(4));
        b.extend_from_slice(&w32(1));
        b.extend_from_slice(&w32(26));
        b.extend_from_slice(&w32(0));
        // EXIF IFD at 26: ColorSpace, and the interop pointer to 56.
        let n = if interop.is_some() { 2 } else { 1 };
        b.extend_from_slice(&w16(n));
        b.extend_from_slice(&w16(0xA001));
        b.extend_from_slice(&w16(3));
        b.extend_from_slice(&w32(1));
        b.extend_from_slice(&w16(space));
        b.extend_from_slice(&[0, 0]);
        if let Some(idx) = interop {
            b.extend_from_slice(&w16(0xA005));
            b.extend_from_slice(&w16(4));
            b.extend_from_slice(&w32(1));
            b.extend_from_slice(&w32(56));
            b.extend_from_slice(&w32(0));
            assert_eq!(b.len(), 56);
            b.extend_from_slice(&w16(1));
            b.extend_from_slice(&w16(1));
            b.extend_from_slice(&w16(2));
            b.extend_from_slice(&w32(4));
            b.extend_from_slice(idx);
            b.push(0);
            b.extend_from_slice(&w32(0));
        }
        b
    }

    #[test]
    fn exif_color_space_is_read_in_both_byte_orders() {
        assert_eq!(
            exif_color_space(&exif_block(true, 1, None)),
            (Some(1), None)
        );
        assert_eq!(
            exif_color_space(&exif_block(false, 0xFFFF, Some(b"R03"))),
            (Some(0xFFFF), Some("R03".to_owned()))
        );
        assert_eq!(exif_color_space(b"not exif"), (None, None));
    }

    fn jpeg_with(segments: &[(u8, Vec<u8>)]) -> Vec<u8> {
        let mut j = vec![0xFF, 0xD8];
        for (m, p) in segments {
            j.extend_from_slice(&[0xFF, *m]);
            j.extend_from_slice(&((p.len() + 2) as u16).to_be_bytes());
            j.extend_from_slice(p);
        }
        j.extend_from_slice(&[0xFF, 0xDA, 0, 2, 0xAB, 0xCD]);
        j
    }

    #[test]
    fn jpeg_headers_give_icc_chunks_in_order_and_exif() {
        let icc = |seq: u8, data: &[u8]| {
            let mut p = b"ICC_PROFILE\0".to_vec();
            p.extend_from_slice(&[seq, 2]);
            p.extend_from_slice(data);
            (0xE2, p)
        };
        let mut exif = b"Exif\0\0".to_vec();
        exif.extend_from_slice(&exif_block(true, 1, None));
        let bytes = jpeg_with(&[
            (0xE1, exif),
            icc(2, b"world"),
            icc(1, b"hello "),
            (0xC0, vec![12, 0, 16, 0, 16, 1, 1, 0x11, 0]),
        ]);
        let t = jpeg_tags(&mut bytes.as_slice()).unwrap();
        assert_eq!(t.bits, 12);
        assert_eq!(t.icc.as_deref(), Some(&b"hello world"[..]));
        assert_eq!(exif_color_space(t.exif.as_deref().unwrap()).0, Some(1));
        assert!(jpeg_tags(&mut &bytes[..bytes.len() / 2]).is_err());
        assert!(jpeg_tags(&mut &b"GIF89a"[..]).is_err());
    }

    #[test]
    fn linear_pngs_carry_gamma_one_and_read_back_as_linear() {
        let dir = tempfile::tempdir().unwrap();
        for (name, img) in [
            ("a.png", image::DynamicImage::new_rgb8(5, 3)),
            ("b.png", image::DynamicImage::new_luma16(4, 4)),
        ] {
            let p = dir.path().join(name);
            std::fs::write(&p, linear_png_bytes(&img, true).unwrap()).unwrap();
            let t = read_tags(&p).unwrap();
            assert_eq!(t.file_gamma, Some(1.0));
            let c = decide(&t, TransferRequest::Auto, "");
            assert_eq!(c.transfer, Transfer::Linear, "{}", c.reason);
            assert_eq!(image::open(&p).unwrap(), img);
        }
    }

    #[test]
    fn webcam_pngs_carry_the_srgb_chunk_and_read_back_as_srgb() {
        let dir = tempfile::tempdir().unwrap();
        let p = dir.path().join("w.png");
        let img = image::DynamicImage::new_rgb8(5, 3);
        std::fs::write(&p, png_bytes(&img, true, FrameTransfer::Srgb).unwrap()).unwrap();
        let t = read_tags(&p).unwrap();
        assert_eq!(t.file_gamma, None);
        let c = decide(&t, TransferRequest::Auto, "");
        assert_eq!(c.transfer, Transfer::Srgb, "{}", c.reason);
        assert!(c.reason.contains("sRGB"), "{}", c.reason);
        // Even at 16 bits, where an untagged file would be taken as linear.
        let p16 = dir.path().join("w16.png");
        let deep = image::DynamicImage::new_rgb16(2, 2);
        std::fs::write(&p16, png_bytes(&deep, false, FrameTransfer::Srgb).unwrap()).unwrap();
        let c = decide(&read_tags(&p16).unwrap(), TransferRequest::Auto, "");
        assert_eq!(c.transfer, Transfer::Srgb, "{}", c.reason);
    }

    #[test]
    fn display_codes_come_back_exactly() {
        for t in [Transfer::Srgb, Transfer::Gamma(ADOBE_RGB_GAMMA)] {
            let fwd = &t.lut_u16(1, 256)[0];
            let inv = invert_monotone(fwd);
            // Every code whose linear value is its own (not the darkest few
            // of a pure power law, which share 0) comes back exactly.
            for (code, &lin) in fwd.iter().enumerate() {
                if fwd.iter().filter(|&&v| v == lin).count() == 1 {
                    assert_eq!(usize::from(inv[usize::from(lin)]), code, "{t:?}");
                }
            }
        }
    }

    #[test]
    fn a_jpeg_with_an_adobe_rgb_profile_is_linearised_by_it() {
        use image::ImageEncoder;
        let dir = tempfile::tempdir().unwrap();
        let p = dir.path().join("adobe.jpg");
        let mut bytes = Vec::new();
        let mut enc = image::codecs::jpeg::JpegEncoder::new_with_quality(&mut bytes, 95);
        enc.set_icc_profile(ColorProfile::new_adobe_rgb().encode().unwrap())
            .unwrap();
        enc.write_image(&[128u8; 16 * 8 * 3], 16, 8, image::ExtendedColorType::Rgb8)
            .unwrap();
        std::fs::write(&p, bytes).unwrap();
        let tags = read_tags(&p).unwrap();
        assert_eq!((tags.format, tags.bits), ("JPEG", 8));
        let c = decide(&tags, TransferRequest::Auto, "");
        assert!(matches!(c.transfer, Transfer::Icc(_)), "{c:?}");
        assert!(c.reason.contains("embedded ICC profile"), "{}", c.reason);
        // A dark code through Adobe RGB's 2.2 curve, not sRGB's (which is
        // half as steep there: 0.0037 against 0.0070).
        let code = 20.0f32 / 255.0;
        let lin = f32::from(c.transfer.lut_u16(3, 256)[0][20]) / 65535.0;
        let adobe = code.powf(ADOBE_RGB_GAMMA);
        assert!((lin - adobe).abs() < 0.05 * adobe, "{lin} vs {adobe}");
        assert!((lin / srgb_to_linear(code) - 1.0).abs() > 0.3, "{lin}");
    }

    #[test]
    fn an_absurd_gamma_is_ignored_and_says_so() {
        let a = TransferRequest::Auto;
        for g in [0.000_01f32, 0.0, 7.0, f32::NAN] {
            let c = decide(
                &ColourTags {
                    file_gamma: Some(g),
                    ..tags(8)
                },
                a,
                "",
            );
            assert_eq!(c.transfer, Transfer::Srgb, "gAMA {g}: {c:?}");
            let why = c.ignored_tag.unwrap_or_default();
            assert!(why.contains("gAMA") && why.contains("not used"), "{why}");
            assert!(c.reason.contains("gAMA"), "{}", c.reason);
        }
        // Deep data fall back to linear; the range's ends are still used.
        let deep = decide(
            &ColourTags {
                file_gamma: Some(0.000_01),
                ..tags(16)
            },
            a,
            "",
        );
        assert_eq!(deep.transfer, Transfer::Linear);
        for g in [0.2f32, 1.0 / 2.8, 5.0] {
            let c = decide(
                &ColourTags {
                    file_gamma: Some(g),
                    ..tags(8)
                },
                a,
                "",
            );
            assert!(c.ignored_tag.is_none(), "gAMA {g}: {c:?}");
        }
    }

    fn rgb_profile_with(curve: ToneReprCurve) -> Vec<u8> {
        let mut p = ColorProfile::new_srgb();
        p.red_trc = Some(curve.clone());
        p.green_trc = Some(curve.clone());
        p.blue_trc = Some(curve);
        p.encode().unwrap()
    }

    #[test]
    fn constant_inverted_and_non_monotonic_icc_curves_are_not_used() {
        let cases: [(Vec<u16>, &str); 3] = [
            (vec![30_000; 16], "constant"),
            ((0..16).rev().map(|k| k * 4369).collect(), "inverted"),
            (vec![0, 40_000, 20_000, 65_535], "not monotonic"),
        ];
        for (lut, what) in cases {
            let icc = rgb_profile_with(ToneReprCurve::Lut(lut));
            let c = decide(
                &ColourTags {
                    icc: Some(icc.clone()),
                    ..tags(8)
                },
                TransferRequest::Auto,
                "",
            );
            assert_eq!(c.transfer, Transfer::Srgb, "{what}: {c:?}");
            let why = c.ignored_tag.unwrap_or_default();
            assert!(why.contains(what), "{what}: {why}");
            let (values, _) = icc_curve_values(&icc).unwrap();
            assert!(curve_fault(&values[0]).is_some());
        }
        // A real curve has no fault.
        let (values, _) =
            icc_curve_values(&ColorProfile::new_adobe_rgb().encode().unwrap()).unwrap();
        assert!(values.iter().all(|v| curve_fault(v).is_none()));
    }

    #[test]
    fn padding_between_jpeg_segments_is_skipped_as_libjpeg_does() {
        let mut exif = b"Exif\0\0".to_vec();
        exif.extend_from_slice(&exif_block(true, 1, None));
        let plain = jpeg_with(&[(0xE1, exif), (0xC0, vec![8, 0, 16, 0, 16, 1, 1, 0x11, 0])]);
        // Fill bytes (0xFF) and stray zeros before the second marker.
        let at = 2 + 4 + (plain[4] as usize * 256 + plain[5] as usize) - 2;
        let mut padded = plain[..at].to_vec();
        padded.extend_from_slice(&[0, 0, 0xFF, 0xFF, 0xFF]);
        padded.extend_from_slice(&plain[at..]);
        let t = jpeg_tags(&mut padded.as_slice()).unwrap();
        assert_eq!(t, jpeg_tags(&mut plain.as_slice()).unwrap());
        assert_eq!(
            t.frame.as_ref().map(|f| (f.width, f.height)),
            Some((16, 16))
        );
        assert_eq!(exif_color_space(t.exif.as_deref().unwrap()).0, Some(1));
    }

    #[test]
    fn a_survey_names_the_odd_frames_and_records_every_frame() {
        let dir = tempfile::tempdir().unwrap();
        let img = image::DynamicImage::new_rgb8(4, 3);
        let mut paths = Vec::new();
        for k in 0..8 {
            let p = dir.path().join(format!("f{k}.png"));
            let bytes = match k {
                2 | 5 => png_bytes(&img, true, FrameTransfer::Linear).unwrap(),
                6 => {
                    // gAMA 0.00001, as a writer that meant gamma 1 writes it.
                    let mut out = Vec::new();
                    let mut enc = png::Encoder::new(&mut out, 4, 3);
                    enc.set_color(png::ColorType::Rgb);
                    enc.set_source_gamma(png::ScaledFloat::from_scaled(1));
                    let mut w = enc.write_header().unwrap();
                    w.write_image_data(&[0u8; 36]).unwrap();
                    w.finish().unwrap();
                    out
                }
                _ => png_bytes(&img, true, FrameTransfer::Srgb).unwrap(),
            };
            std::fs::write(&p, bytes).unwrap();
            paths.push(p);
        }
        let s = survey(&paths, TransferRequest::Auto, "", "the frames").unwrap();
        let mixed = s.warnings.iter().find(|w| w.contains("mix")).unwrap();
        assert!(mixed.contains("2 linear: f2.png, f5.png"), "{mixed}");
        assert!(!mixed.contains("f0.png"), "{mixed}");
        let absurd = s.warnings.iter().find(|w| w.contains("gAMA")).unwrap();
        assert!(
            absurd.starts_with("f6.png") && absurd.contains("--input-transfer"),
            "{absurd}"
        );
        let runs: Vec<(usize, usize, &str)> = s
            .summary
            .runs
            .iter()
            .map(|r| (r.first, r.count, r.transfer.as_str()))
            .collect();
        assert_eq!(
            runs,
            [
                (0, 2, "srgb"),
                (2, 1, "linear"),
                (3, 2, "srgb"),
                (5, 1, "linear"),
                (6, 1, "srgb"),
                (7, 1, "srgb")
            ]
        );
        assert!(
            s.summary.runs[4].source.contains("gAMA"),
            "{:?}",
            s.summary.runs[4]
        );
        assert!(s.summary.runs[1].first_file.ends_with("f2.png"));
    }

    #[test]
    fn an_iccp_bomb_is_not_inflated_beyond_the_cap() {
        // 200 MB of zeros deflate to about 200 KB.
        let profile = vec![0u8; 200 << 20];
        let mut out = Vec::new();
        let mut info = png::Info::with_size(2, 2);
        info.color_type = png::ColorType::Grayscale;
        info.icc_profile = Some(profile.into());
        let enc = png::Encoder::with_info(&mut out, info).unwrap();
        let mut w = enc.write_header().unwrap();
        w.write_image_data(&[0u8; 4]).unwrap();
        w.finish().unwrap();
        assert!(out.len() < 1 << 20, "{}", out.len());
        let dir = tempfile::tempdir().unwrap();
        let p = dir.path().join("bomb.png");
        std::fs::write(&p, &out).unwrap();
        let t = read_tags(&p).unwrap();
        assert!(t.icc.is_none());
        assert!(
            t.icc_unreadable.as_deref().unwrap_or("").contains("iCCP"),
            "{t:?}"
        );
        let c = decide(&t, TransferRequest::Auto, "");
        assert!(c.ignored_tag.is_some());
        let d = crate::stack::decode_file(&p).unwrap();
        assert_eq!((d.width, d.height), (2, 2));
    }

    proptest! {
        #[test]
        fn header_parsers_never_panic(bytes in proptest::collection::vec(any::<u8>(), 0..400)) {
            let _ = exif_color_space(&bytes);
            let mut j = vec![0xFF, 0xD8];
            j.extend_from_slice(&bytes);
            let _ = jpeg_tags(&mut j.as_slice());
            let mut e = b"II*\0".to_vec();
            e.extend_from_slice(&bytes);
            let _ = exif_color_space(&e);
        }
    }
}
