//! The write stage: every output staged as `NAME.tmp`, renamed into place
//! only when all are complete, `report.json` last (by the caller).

use wedgelight_plugin_api::LoadedPlugin;
use wedgelight_processing::calibration::LightCalibration;
use wedgelight_processing::maps;
use wedgelight_processing::ps::PsResult;
use wedgelight_processing::ptm::PtmFit;

use super::depth::Surface;
use super::report::{compare_normals, PtmSummary};
use super::{Options, PtmRequest};
use crate::outputs::Staged;
use crate::Error;

pub(crate) struct EncodedPtm {
    pub(crate) bytes: Vec<u8>,
    pub(crate) normals: Vec<[f32; 3]>,
    pub(crate) summary: PtmSummary,
}

pub(crate) fn encode_ptm(
    fit: &PtmFit,
    opts: &Options,
    plugin: Option<&LoadedPlugin>,
    result: &PsResult,
    fit_s: f64,
) -> Result<EncodedPtm, Error> {
    let layout = wedgelight_formats::ptm_file::EncodeOptions {
        jpeg_quality: opts.process.ptm.and_then(PtmRequest::jpeg_quality),
        references: opts.process.ptm.is_some_and(PtmRequest::references),
    };
    let bytes = wedgelight_formats::ptm_file::encode_with(fit, &layout)
        .map_err(|m| Error::new(format!("tablet.ptm cannot be written: {m}")))?;
    let normals = fit.normals();
    let (mean, median, n) = compare_normals(&normals, &result.normals);
    let summary = PtmSummary {
        file: "tablet.ptm".into(),
        format: match opts.process.ptm {
            Some(PtmRequest::JpegLrgb { .. }) => "PTM_FORMAT_JPEG_LRGB",
            Some(PtmRequest::Rgb) => "PTM_FORMAT_RGB",
            Some(PtmRequest::Lrgb) | None => "PTM_FORMAT_LRGB",
        }
        .into(),
        fitter_plugin: plugin.map(|p| p.path.display().to_string()),
        fit_s,
        normals_vs_ps_mean_deg: mean,
        normals_vs_ps_median_deg: median,
        pixels_compared: n,
    };
    Ok(EncodedPtm {
        bytes,
        normals,
        summary,
    })
}

pub(crate) struct Written {
    /// Every output's name, `report.json` last.
    pub(crate) names: Vec<String>,
    pub(crate) albedo_png_scale: f32,
}

/// The outputs a run with `opts` writes, known before it starts: what
/// the output folder is checked for (`stage_all` writes no others).
pub(crate) fn planned_names(opts: &Options) -> Vec<String> {
    let mut names = vec![
        "normals.exr",
        "normals.png",
        "albedo.exr",
        "albedo.png",
        "mask.png",
    ];
    let wanted = [
        (opts.process.white().is_some(), "calibration.json"),
        (opts.process.depth, "depth.exr"),
        (opts.process.mesh.is_some(), "mesh.ply"),
        (opts.process.mesh.is_some_and(|m| m.obj), "mesh.obj"),
        (opts.process.rti, "tablet.rti"),
        (opts.process.ptm.is_some(), "tablet.ptm"),
        (opts.process.ptm.is_some(), "normals_ptm.exr"),
    ];
    names.extend(wanted.iter().filter(|(w, _)| *w).map(|(_, n)| *n));
    names.push(crate::outputs::REPORT_NAME);
    names.into_iter().map(str::to_owned).collect()
}

pub(crate) fn stage_all(
    staged: &mut Staged,
    opts: &Options,
    result: &PsResult,
    calibration: Option<&LightCalibration>,
    surface: Option<&Surface>,
    ptm: Option<&EncodedPtm>,
    rti: Option<&[u8]>,
) -> Result<Written, Error> {
    let (w, h) = (result.width, result.height);
    let defined = result.defined_mask();
    let scale = maps::albedo_display_scale(&result.albedo);
    let mut names: Vec<&str> = Vec::new();
    staged.stage("normals.exr", |p| {
        maps::write_exr_rgb(p, w, h, &result.normals)
    })?;
    staged.stage("normals.png", |p| {
        maps::save_image(p, &maps::normals_png16(w, h, &result.normals))
    })?;
    staged.stage("albedo.exr", |p| {
        maps::write_exr_rgb(p, w, h, &result.albedo)
    })?;
    staged.stage("albedo.png", |p| {
        maps::save_image(p, &maps::albedo_png8(w, h, &result.albedo, scale))
    })?;
    staged.stage("mask.png", |p| {
        maps::save_image(p, &maps::mask_png(w, h, &defined))
    })?;
    names.extend([
        "normals.exr",
        "normals.png",
        "albedo.exr",
        "albedo.png",
        "mask.png",
    ]);
    if let (Some(cal), true) = (calibration, opts.process.white().is_some()) {
        staged.stage_text("calibration.json", &cal.to_json())?;
        names.push("calibration.json");
    }
    if let Some(s) = surface {
        if opts.process.depth {
            staged.stage("depth.exr", |p| maps::write_exr_grey(p, w, h, &s.heights))?;
            names.push("depth.exr");
        }
        if let Some(m) = &s.mesh {
            staged.stage("mesh.ply", |p| {
                let mut f = std::io::BufWriter::new(std::fs::File::create(p)?);
                m.write_ply(&mut f)?;
                std::io::Write::flush(&mut f)
            })?;
            names.push("mesh.ply");
            if opts.process.mesh.is_some_and(|m| m.obj) {
                staged.stage("mesh.obj", |p| {
                    let mut f = std::io::BufWriter::new(std::fs::File::create(p)?);
                    m.write_obj(&mut f)?;
                    std::io::Write::flush(&mut f)
                })?;
                names.push("mesh.obj");
            }
        }
    }
    if let Some(bytes) = rti {
        staged.stage("tablet.rti", |p| std::fs::write(p, bytes))?;
    }
    if let Some(p) = ptm {
        staged.stage("tablet.ptm", |path| std::fs::write(path, &p.bytes))?;
        staged.stage("normals_ptm.exr", |path| {
            maps::write_exr_rgb(path, w, h, &p.normals)
        })?;
        names.extend(["tablet.ptm", "normals_ptm.exr"]);
    }
    if rti.is_some() {
        names.push("tablet.rti");
    }
    names.push("report.json");
    Ok(Written {
        names: names.into_iter().map(str::to_owned).collect(),
        albedo_png_scale: scale,
    })
}
