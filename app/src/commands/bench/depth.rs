//! Normal integration (Poisson and masked) at the bench's size, with peak
//! memory, and the PTM fit with both integrations on the data set.

use std::time::Instant;

use wedgelight_processing::sim::{TabletSpec, VirtualTablet};

use super::dataset::ensure_dataset;
use super::{cpu_model, median, BenchArgs};
use crate::CliError;

/// Both normal integrations at the bench's size (24 MP with `--size
/// 6000x4000`), on the simulated tablet's true normals, with the process's
/// peak memory after each (the tablet itself included).
pub fn depth_at_size(args: &BenchArgs) -> Result<(), CliError> {
    let (w, h) = (args.width, args.height);
    eprintln!("Generating a {w}x{h} tablet...");
    let tablet = VirtualTablet::generate(&TabletSpec {
        width: w,
        height: h,
        seed: 3,
        lines: 8,
    });
    let normals: Vec<[f32; 3]> = tablet.normals.iter().map(|n| n.to_array()).collect();
    let mask = tablet.tablet_mask.clone();
    drop(tablet);
    let gib = |b: Option<u64>| b.map_or(f64::NAN, |b| b as f64 / (1u64 << 30) as f64);
    let base = wedgelight_core::pipeline::peak_memory_bytes();
    println!(
        "Normal integration, {w}x{h} ({} cores, {}); peak before: {:.2} GiB",
        std::thread::available_parallelism().map_or(1, usize::from),
        cpu_model(),
        gib(base)
    );
    let t = Instant::now();
    let z = wedgelight_processing::depth::integrate_poisson(&normals, w, h)
        .map_err(|e| CliError::new(e.to_string()))?;
    std::hint::black_box(&z);
    drop(z);
    println!(
        "  Poisson (DCT), whole rectangle: {:.1} s, peak {:.2} GiB",
        t.elapsed().as_secs_f64(),
        gib(wedgelight_core::pipeline::peak_memory_bytes())
    );
    let t = Instant::now();
    let z =
        wedgelight_processing::depth::integrate_masked(&normals, &mask, w, h, &Default::default())
            .map_err(|e| CliError::new(e.to_string()))?;
    std::hint::black_box(&z);
    println!(
        "  masked (CG, coarse to fine), {} pixels: {:.1} s, peak {:.2} GiB",
        mask.iter().filter(|m| **m).count(),
        t.elapsed().as_secs_f64(),
        gib(wedgelight_core::pipeline::peak_memory_bytes())
    );
    Ok(())
}

/// Times the PTM fit (through its plugin) and both normal integrations on
/// the benchmark stack: the bars are 3 s and 2 s at 1600x1200.
pub fn ptm_and_depth(args: &BenchArgs, rounds: usize) -> Result<(), CliError> {
    use wedgelight_plugin_api::Kind;
    use wedgelight_processing::ps::{self, PsInput, PsOptions};
    use wedgelight_processing::Progress;

    ensure_dataset(args)?;
    let rounds = rounds.max(1);
    let lp =
        wedgelight_processing::lp::LightFile::read(&args.dir.join("capture").join("capture.lp"))?;
    let directions = lp.directions();
    eprintln!("Decoding {} images...", lp.entries.len());
    let stack = wedgelight_processing::stack::ImageStack::load(&lp.images(), &Progress::none())?;
    let host = crate::cli::PluginArgs::default().host();
    let fitter = host
        .find(Kind::PtmFitter, "ptm")
        .ok_or_else(|| CliError::new("the ptm plugin was not found beside the executable"))?;
    let mut fit_s = Vec::new();
    for _ in 0..rounds {
        let t = Instant::now();
        let fit = wedgelight_core::plugins::fit_ptm(
            fitter,
            stack.view(),
            &directions,
            wedgelight_processing::ptm::PtmFormat::Lrgb,
            &Progress::none(),
        )?;
        fit_s.push(t.elapsed().as_secs_f64());
        std::hint::black_box(&fit);
    }
    eprintln!("Solving normals...");
    let normals = ps::solve(
        &PsInput {
            stack: stack.view(),
            directions: &directions,
            calibration: None,
            mask: None,
            near: None,
            cfa: None,
        },
        &PsOptions::default(),
        &Progress::none(),
    )?
    .normals;
    // The tablet's own outline: the generator is deterministic.
    let tablet = wedgelight_processing::sim::VirtualTablet::generate(
        &wedgelight_processing::sim::TabletSpec {
            width: args.width,
            height: args.height,
            seed: 3,
            lines: 8,
        },
    );
    let (w, h) = (stack.width(), stack.height());
    let (mut poisson_s, mut masked_s) = (Vec::new(), Vec::new());
    for _ in 0..rounds {
        let t = Instant::now();
        let z = wedgelight_processing::depth::integrate_poisson(&normals, w, h)
            .map_err(|e| CliError::new(e.to_string()))?;
        poisson_s.push(t.elapsed().as_secs_f64());
        std::hint::black_box(&z);
        let t = Instant::now();
        let z = wedgelight_processing::depth::integrate_masked(
            &normals,
            &tablet.tablet_mask,
            w,
            h,
            &Default::default(),
        )
        .map_err(|e| CliError::new(e.to_string()))?;
        masked_s.push(t.elapsed().as_secs_f64());
        std::hint::black_box(&z);
    }
    let inside = tablet.tablet_mask.iter().filter(|&&m| m).count();
    let (f, p, m) = (
        median(&mut fit_s),
        median(&mut poisson_s),
        median(&mut masked_s),
    );
    println!(
        "On {} RGB images of {w}x{h} ({} cores, {}), median of {rounds}:",
        stack.len(),
        std::thread::available_parallelism().map_or(1, usize::from),
        cpu_model()
    );
    println!("  PTM fit (LRGB, through the plugin): {f:.3} s   (bar: 3 s)");
    println!("  integration, Poisson (DCT, whole rectangle): {p:.3} s   (bar: 2 s)");
    println!("  integration, masked (CG, {inside} tablet pixels): {m:.3} s");
    let doc = serde_json::json!({ "machine": cpu_model(), "ptm_fit_s": fit_s, "poisson_s": poisson_s, "masked_s": masked_s, "masked_pixels": inside });
    let _ = std::fs::write(
        args.dir.join("bench-ptm-depth.json"),
        serde_json::to_string_pretty(&doc).unwrap_or_default(),
    );
    Ok(())
}
