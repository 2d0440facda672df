//! Transfer functions and their curves: sRGB, gamma, ICC tone curves read
//! through moxcms and checked (constant, inverted, non-monotonic).

use super::*;

/// One image's transfer function: how its stored codes map to linear light.
#[derive(Debug, Clone, PartialEq)]
pub enum Transfer {
    Linear,
    /// IEC 61966-2-1.
    Srgb,
    /// linear = code^G.
    Gamma(f32),
    /// An ICC profile's tone curves.
    Icc(IccCurves),
}

/// The tone curves of an ICC profile: one (grey) or three (R, G, B).
#[derive(Debug, Clone, PartialEq)]
pub struct IccCurves {
    pub name: String,
    pub(super) curves: Vec<ToneReprCurve>,
}

impl Transfer {
    #[must_use]
    pub fn is_linear(&self) -> bool {
        matches!(self, Self::Linear)
    }

    /// A short name for reports: `linear`, `srgb`, `gamma:2.2`, `icc:NAME`.
    #[must_use]
    pub fn id(&self) -> String {
        match self {
            Self::Linear => "linear".to_owned(),
            Self::Srgb => "srgb".to_owned(),
            Self::Gamma(g) => format!("gamma:{}", (g * 1e4).round() / 1e4),
            Self::Icc(c) => format!("icc:{}", c.name),
        }
    }

    /// Per channel (`channels` of them), a function from a code in [0, 1] to linear light.
    fn evaluators(&self, channels: usize) -> Vec<Box<dyn Fn(f32) -> f32 + Send + Sync>> {
        (0..channels)
            .map(|c| -> Box<dyn Fn(f32) -> f32 + Send + Sync> {
                match self {
                    Self::Linear => Box::new(|v| v),
                    Self::Srgb => Box::new(srgb_to_linear),
                    Self::Gamma(g) => {
                        let g = *g;
                        Box::new(move |v: f32| v.max(0.0).powf(g))
                    }
                    Self::Icc(icc) => {
                        let curve = &icc.curves[c.min(icc.curves.len() - 1)];
                        match curve.make_linear_evaluator() {
                            Ok(e) => Box::new(move |v: f32| e.evaluate_value(v.clamp(0.0, 1.0))),
                            // Checked when the profile was read; unreachable in practice.
                            Err(_) => Box::new(srgb_to_linear),
                        }
                    }
                }
            })
            .collect()
    }

    /// Per channel, the table from each of `codes` stored codes (256 or
    /// 65536) to linear light scaled to 0..=65535.
    #[must_use]
    pub fn lut_u16(&self, channels: usize, codes: usize) -> Vec<Vec<u16>> {
        let top = (codes.max(2) - 1) as f32;
        self.evaluators(channels)
            .iter()
            .map(|f| {
                (0..codes)
                    .map(|k| (f(k as f32 / top).clamp(0.0, 1.0) * 65535.0).round() as u16)
                    .collect()
            })
            .collect()
    }

    /// Linearises float samples in place (interleaved, `channels` per pixel);
    /// float data are taken as already scaled to 0..1 for a non-linear curve.
    pub fn apply_f32(&self, samples: &mut [f32], channels: usize) {
        if self.is_linear() {
            return;
        }
        let f = self.evaluators(channels);
        samples
            .par_chunks_mut(channels.max(1) * 4096)
            .for_each(|chunk| {
                for (i, s) in chunk.iter_mut().enumerate() {
                    if s.is_finite() {
                        *s = f[i % channels.max(1)](*s);
                    }
                }
            });
    }
}

/// The sRGB decoding function (IEC 61966-2-1), code in [0, 1] to linear.
#[must_use]
pub fn srgb_to_linear(v: f32) -> f32 {
    if v <= 0.040_45 {
        v / 12.92
    } else {
        ((v + 0.055) / 1.055).powf(2.4)
    }
}

/// The sRGB encoding function, linear in [0, 1] to code: what a camera's
/// JPEG engine applies (used by the simulator to save frames as cameras do).
#[must_use]
pub fn linear_to_srgb(v: f32) -> f32 {
    let v = v.clamp(0.0, 1.0);
    if v <= 0.003_130_8 {
        v * 12.92
    } else {
        1.055 * v.powf(1.0 / 2.4) - 0.055
    }
}

pub(super) fn profile_name(p: &ColorProfile) -> String {
    let text = match &p.description {
        Some(ProfileText::PlainString(s)) => s.clone(),
        Some(ProfileText::Localizable(v)) => v.first().map(|l| l.value.clone()).unwrap_or_default(),
        Some(ProfileText::Description(d)) => d.ascii_string.clone(),
        None => String::new(),
    };
    let text = text.trim_matches(char::from(0)).trim().to_owned();
    if text.is_empty() {
        "unnamed".to_owned()
    } else {
        text
    }
}

/// Points at which a tone curve is checked: as fine as an 8-bit code's steps.
pub(super) const CURVE_CHECK_POINTS: usize = 256;

/// Why a tone curve cannot be a camera file's transfer, from its values at
/// [`CURVE_CHECK_POINTS`] codes: `None` when it rises from black to white.
/// Constant, falling (a negative's) or non-monotonic curves make codes
/// mean no light at all, or several lights at once.
#[must_use]
pub fn curve_fault(values: &[f32]) -> Option<String> {
    if values.iter().any(|v| !v.is_finite()) {
        return Some("a tone curve with non-finite values".to_owned());
    }
    let (&first, &last) = (values.first()?, values.last()?);
    let (lo, hi) = values
        .iter()
        .fold((f32::INFINITY, f32::NEG_INFINITY), |(a, b), &v| {
            (a.min(v), b.max(v))
        });
    if hi - lo < 0.01 {
        return Some(format!(
            "a constant tone curve (every code gives {first:.3})"
        ));
    }
    if last < first {
        return Some(
            "an inverted tone curve (white codes give less light than black ones)".to_owned(),
        );
    }
    // A step back of more than a thousandth of the range: not rounding.
    let tolerance = 1e-3 * (hi - lo);
    if let Some(k) = values.windows(2).position(|w| w[1] < w[0] - tolerance) {
        return Some(format!(
            "a tone curve that is not monotonic (it falls after code {:.3})",
            k as f32 / (values.len() - 1).max(1) as f32
        ));
    }
    None
}

/// The values of an ICC profile's tone curves (one for grey, three for RGB)
/// at [`CURVE_CHECK_POINTS`] codes, and the profile's name: what
/// [`icc_transfer`] checks. For the fuzz targets and tools.
pub fn icc_curve_values(bytes: &[u8]) -> Result<(Vec<Vec<f32>>, String), String> {
    let (curves, name) = icc_curves(bytes)?;
    Ok((curve_values(&curves)?, name))
}

pub(super) fn curve_values(curves: &[ToneReprCurve]) -> Result<Vec<Vec<f32>>, String> {
    curves
        .iter()
        .map(|c| {
            let e = c
                .make_linear_evaluator()
                .map_err(|e| format!("a tone curve that cannot be evaluated ({e:?})"))?;
            Ok((0..CURVE_CHECK_POINTS)
                .map(|k| e.evaluate_value(k as f32 / (CURVE_CHECK_POINTS - 1) as f32))
                .collect())
        })
        .collect()
}

/// An ICC profile's tone curves and its name.
pub(super) fn icc_curves(bytes: &[u8]) -> Result<(Vec<ToneReprCurve>, String), String> {
    if bytes.len() > MAX_ICC_BYTES {
        return Err(format!(
            "it is {} bytes, more than the {MAX_ICC_BYTES} an ICC profile may take here",
            bytes.len()
        ));
    }
    let p = ColorProfile::new_from_slice(bytes).map_err(|e| format!("{e:?}"))?;
    let name = profile_name(&p);
    let curves: Vec<ToneReprCurve> = match p.color_space {
        DataColorSpace::Rgb => [&p.red_trc, &p.green_trc, &p.blue_trc]
            .into_iter()
            .map(|c| c.clone().ok_or("an RGB profile without tone curves"))
            .collect::<Result<_, _>>()?,
        DataColorSpace::Gray => vec![p
            .gray_trc
            .clone()
            .ok_or("a grey profile without a tone curve")?],
        other => return Err(format!("a {other:?} profile, not RGB or grey")),
    };
    Ok((curves, name))
}

/// The transfer an ICC profile's tone curves give, and the profile's name;
/// an `Err` says why the profile cannot be used ([`curve_fault`]).
pub(super) fn icc_transfer(bytes: &[u8]) -> Result<(Transfer, String), String> {
    let (curves, name) = icc_curves(bytes)?;
    let values = curve_values(&curves)?;
    let mut linear = true;
    for v in &values {
        if let Some(fault) = curve_fault(v) {
            return Err(fault);
        }
        let top = (v.len() - 1).max(1) as f32;
        linear &= v
            .iter()
            .enumerate()
            .all(|(k, y)| (y - k as f32 / top).abs() < 2e-3);
    }
    let t = if linear {
        Transfer::Linear
    } else {
        Transfer::Icc(IccCurves {
            name: name.clone(),
            curves,
        })
    };
    Ok((t, name))
}

/// The stored format, from the file's first bytes.
pub(crate) fn sniff(head: &[u8]) -> &'static str {
    if head.starts_with(b"\x89PNG\r\n\x1a\n") {
        "PNG"
    } else if head.starts_with(&[0xFF, 0xD8, 0xFF]) {
        "JPEG"
    } else if head.starts_with(b"II*\0") || head.starts_with(b"MM\0*") {
        "TIFF"
    } else if head.starts_with(&[0x76, 0x2F, 0x31, 0x01]) {
        "EXR"
    } else {
        "image"
    }
}
