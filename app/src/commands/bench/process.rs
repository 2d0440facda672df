//! The main benchmark: `wedgelight process` on the data set in a child
//! process, its wall time, stage times, peak memory and normals' error.

use std::path::Path;
use std::process::Command;
use std::time::Instant;

use serde::Serialize;

use super::dataset::{ensure_dataset, BENCH_DOME_FILE};
use super::{cpu_model, BenchArgs};
use crate::CliError;

#[derive(Debug, Clone, Serialize)]
pub struct BenchResult {
    pub machine: String,
    pub cores: usize,
    pub images: usize,
    pub width: usize,
    pub height: usize,
    pub solver: String,
    pub bits: u32,
    /// `report.json`'s `lights_model`: directional, or near with its passes.
    pub lights_model: serde_json::Value,
    pub wall_s: f64,
    pub ptm_s: Option<f64>,
    /// `in-memory` or `banded`, with the band count and scratch size.
    pub layout: String,
    pub bands: u64,
    pub scratch_bytes: u64,
    pub memory_limit_bytes: u64,
    /// Mean angular error of the normals over the tablet, against the simulation.
    pub mean_error_deg: f64,
    pub decode_s: f64,
    pub solve_s: f64,
    pub write_s: f64,
    pub stack_bytes: u64,
    pub peak_memory_bytes: u64,
    pub peak_over_stack: f64,
}

pub fn run(args: &BenchArgs) -> Result<BenchResult, CliError> {
    ensure_dataset(args)?;
    if !args.near {
        return measure(args, "out", None);
    }
    // The same frames as distant lights first, then with the dome's geometry.
    let distant = measure(args, "out_distant", None)?;
    let near = measure(args, "out", Some(&args.dir.join(BENCH_DOME_FILE)))?;
    println!(
        "Near lights against distant on the same frames: {:.2} s / {:.2} s = {:.2}x the wall, solve {:.2} s / {:.2} s; mean error {:.3} deg near, {:.3} deg distant",
        near.wall_s,
        distant.wall_s,
        near.wall_s / distant.wall_s,
        near.solve_s,
        distant.solve_s,
        near.mean_error_deg,
        distant.mean_error_deg
    );
    Ok(near)
}

/// Times one `process` run on the set into `dir/out_name`, with `dome` as
/// its `--dome-geometry` if given.
fn measure(args: &BenchArgs, out_name: &str, dome: Option<&Path>) -> Result<BenchResult, CliError> {
    let exe = std::env::current_exe()
        .map_err(|e| CliError::new(format!("the wedgelight executable cannot be found: {e}")))?;
    let out = args.dir.join(out_name);
    eprintln!(
        "Running: wedgelight process {} --out {}",
        args.dir.join("capture").display(),
        out.display()
    );
    let t = Instant::now();
    let mut cmd = Command::new(&exe);
    cmd.arg("process")
        .arg(args.dir.join("capture"))
        .arg("--out")
        .arg(&out)
        .arg("--light-intensities")
        .arg(args.dir.join("light_intensities.txt"))
        .arg("--solver")
        .arg(&args.solver);
    if let Some(limit) = &args.memory_limit {
        cmd.arg("--memory-limit").arg(limit);
    }
    if args.ptm {
        cmd.arg("--ptm");
    }
    if let Some(dome) = dome {
        cmd.arg("--dome-geometry").arg(dome);
    }
    let status = cmd
        .status()
        .map_err(|e| CliError::new(format!("{} cannot be started: {e}", exe.display())))?;
    let wall_s = t.elapsed().as_secs_f64();
    if !status.success() {
        return Err(CliError::new(
            "the benchmarked process run failed; its message is above",
        ));
    }
    let report_path = out.join("report.json");
    let report: serde_json::Value = std::fs::read_to_string(&report_path)
        .ok()
        .and_then(|s| serde_json::from_str(&s).ok())
        .ok_or_else(|| CliError::new(format!("{} cannot be read", report_path.display())))?;
    let num = |k: &str| report["timings"][k].as_f64().unwrap_or(f64::NAN);
    let stack_bytes = report["stack_bytes"].as_u64().unwrap_or(0);
    let peak = report["peak_memory_bytes"].as_u64().unwrap_or(0);
    let mean_error_deg = error_against_truth(&args.dir, &out).unwrap_or(f64::NAN);
    let result = BenchResult {
        machine: cpu_model(),
        cores: std::thread::available_parallelism().map_or(1, usize::from),
        images: args.images,
        width: args.width,
        height: args.height,
        solver: args.solver.clone(),
        bits: args.bits,
        lights_model: report["lights_model"].clone(),
        wall_s,
        ptm_s: report["timings"]["ptm_s"].as_f64(),
        layout: report["memory"]["layout"]
            .as_str()
            .unwrap_or("?")
            .to_owned(),
        bands: report["memory"]["bands"].as_u64().unwrap_or(0),
        scratch_bytes: report["memory"]["scratch_bytes"].as_u64().unwrap_or(0),
        memory_limit_bytes: report["memory"]["limit_bytes"].as_u64().unwrap_or(0),
        mean_error_deg,
        decode_s: num("decode_s"),
        solve_s: num("solve_s"),
        write_s: num("write_s"),
        stack_bytes,
        peak_memory_bytes: peak,
        peak_over_stack: if stack_bytes > 0 {
            peak as f64 / stack_bytes as f64
        } else {
            f64::NAN
        },
    };
    let mib = |b: u64| b as f64 / (1024.0 * 1024.0);
    match args.jpeg {
        Some(q) => println!(
            "Benchmark: process on {} RGB sRGB JPEGs (quality {q}) of {}x{}",
            result.images, result.width, result.height
        ),
        None => println!(
            "Benchmark: process on {} RGB {}-bit PNGs of {}x{}",
            result.images, result.bits, result.width, result.height
        ),
    }
    println!("  machine: {} ({} cores)", result.machine, result.cores);
    println!("  lights:              {}", result.lights_model);
    println!("  wall, whole command: {:.2} s", result.wall_s);
    println!("  decode:              {:.2} s", result.decode_s);
    println!("  solve ({}):   {:.2} s", result.solver, result.solve_s);
    if let Some(p) = result.ptm_s {
        println!("  PTM file:            {p:.2} s");
    }
    println!("  write outputs:       {:.2} s", result.write_s);
    println!(
        "  stack held:          {} ({} band(s), scratch {:.0} MiB, limit {:.0} MiB)",
        result.layout,
        result.bands,
        mib(result.scratch_bytes),
        mib(result.memory_limit_bytes)
    );
    println!(
        "  peak memory:         {:.0} MiB = {:.2} x the stack's {:.0} MiB",
        mib(result.peak_memory_bytes),
        result.peak_over_stack,
        mib(result.stack_bytes)
    );
    println!(
        "  normals' mean error: {:.3} deg over the tablet (against the simulation)",
        result.mean_error_deg
    );
    let path = args.dir.join(if out_name == "out" {
        "bench.json".to_owned()
    } else {
        format!("bench_{out_name}.json")
    });
    let _ = std::fs::write(
        &path,
        serde_json::to_string_pretty(&result).unwrap_or_default(),
    );
    println!("  written to {}", path.display());
    Ok(result)
}

/// Mean angular error of `out/normals.exr` against the generated tablet.
fn error_against_truth(dir: &Path, out: &Path) -> Option<f64> {
    let (_, _, truth) =
        wedgelight_processing::maps::read_exr_rgb(&dir.join("truth_normals.exr")).ok()?;
    let (_, _, found) = wedgelight_processing::maps::read_exr_rgb(&out.join("normals.exr")).ok()?;
    let mask: Vec<bool> = image::open(dir.join("truth_mask.png"))
        .ok()?
        .to_luma8()
        .pixels()
        .map(|p| p.0[0] > 0)
        .collect();
    let truth: Vec<wedgelight_processing::Vec3> = truth
        .iter()
        .map(|n| wedgelight_processing::Vec3::new(n[0], n[1], n[2]))
        .collect();
    Some(wedgelight_processing::ps::angular_error_deg(&found, &truth, Some(&mask)).0)
}
