//! `wedgelight bench`: the speed and memory bars on a realistic stack.
//!
//! Generates (once, then reuses) a simulated capture of 256 RGB 8-bit PNGs
//! of 1600x1200, then times `wedgelight process` on it in a child process, so
//! that the wall time and peak memory are those a user sees.

use std::path::{Path, PathBuf};
use std::process::Command;
use std::time::Instant;

use serde::{Deserialize, Serialize};
use wedgelight_processing::geometry::fibonacci_hemisphere;
use wedgelight_processing::sim::{CaptureOptions, NearLights, SimLight, TabletSpec, VirtualTablet};
use wedgelight_processing::stack::SampleDepth;

use super::demo::{write_capture_folder, FrameFormat};
use crate::CliError;

#[derive(Debug, Clone)]
pub struct BenchArgs {
    pub dir: PathBuf,
    pub images: usize,
    pub width: usize,
    pub height: usize,
    pub solver: String,
    /// 8 or 16 bits per sample.
    pub bits: u32,
    /// `process --memory-limit`, passed through.
    pub memory_limit: Option<String>,
    /// `process --ptm`.
    pub ptm: bool,
    /// Save the frames as a camera does (sRGB JPEG at this quality) instead of linear PNG.
    pub jpeg: Option<u8>,
    /// Near lights (a 50 cm dome over a 100 mm field), processed with the
    /// dome's `.dome` and, on the same frames, as distant lights.
    pub near: bool,
    pub regenerate: bool,
}

/// What the generated data set is, to decide whether it can be reused.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
struct DataSet {
    images: usize,
    width: usize,
    height: usize,
    #[serde(default = "eight")]
    bits: u32,
    /// JPEG quality of camera-style frames; `None`: linear PNG.
    #[serde(default)]
    jpeg: Option<u8>,
    /// Lit by near point sources (the bench dome), not distant lights.
    #[serde(default)]
    near: bool,
    generator: u32,
}

fn eight() -> u32 {
    8
}

/// The dome of `bench --near`: the tests' near-light dome (50 cm over a 100 mm field).
const BENCH_DOME: NearLights = NearLights {
    dome_radius_mm: 500.0,
    field_width_mm: 100.0,
    vertical_offset_mm: 0.0,
};
const BENCH_DOME_FILE: &str = "bench.dome";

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

fn cpu_model() -> String {
    std::fs::read_to_string("/proc/cpuinfo")
        .ok()
        .and_then(|s| {
            s.lines()
                .find(|l| l.starts_with("model name"))
                .and_then(|l| l.split(':').nth(1))
                .map(|m| m.trim().to_owned())
        })
        .unwrap_or_else(|| "unknown CPU".to_owned())
}

fn generate(dir: &Path, set: &DataSet) -> Result<(), CliError> {
    let kind = match set.jpeg {
        Some(q) => format!("sRGB JPEGs (quality {q})"),
        None => format!("{}-bit PNGs", set.bits),
    };
    eprintln!(
        "Generating {} simulated {}x{} RGB {kind} in {} (once; later runs reuse them)...",
        set.images,
        set.width,
        set.height,
        dir.display()
    );
    let t = Instant::now();
    let tablet = VirtualTablet::generate(&TabletSpec {
        width: set.width,
        height: set.height,
        seed: 3,
        lines: 8,
    });
    // The near-light tablet of the tests: matte clay, 6 mm of relief.
    let tablet = if set.near {
        tablet.with_relief(6.0 / (BENCH_DOME.field_width_mm / set.width as f32))
    } else {
        tablet
    };
    let directions = fibonacci_hemisphere(set.images, 10.0);
    let lights = SimLight::uneven(&directions, 3, 0.25, 0.1);
    let mut options = CaptureOptions::realistic(if set.bits > 8 {
        SampleDepth::U16
    } else {
        SampleDepth::U8
    });
    // The cast-shadow sweep walks the height field column by column, which
    // at 24 MP would make generating the set take hours on two cores:
    // larger sets have no cast shadows (sheen, noise and the rest stay).
    let large = set.width * set.height > 4_000_000;
    options.shadows &= !large;
    // Distant lights, unless the near-light model is what is measured: then
    // the bench dome's LEDs as point sources, and its `.dome` beside the set.
    options.near_lights = set.near.then_some(BENCH_DOME);
    if set.near {
        options.specular = None;
    }
    if set.near {
        let dome = dir.join(BENCH_DOME_FILE);
        let text = BENCH_DOME.geometry(&directions).to_dome_json("bench dome");
        std::fs::write(&dome, text)
            .map_err(|e| CliError::new(format!("{} cannot be written: {e}", dome.display())))?;
    }
    // Default PNG compression, as cameras and RTIBuilder write them; fast
    // compression above 4 MP, where the default would take most of an hour.
    let format = match set.jpeg {
        Some(quality) => FrameFormat::CameraJpeg { quality },
        None => FrameFormat::Png { fast: large },
    };
    write_capture_folder(
        &dir.join("capture"),
        "capture",
        &tablet,
        &lights,
        &options,
        false,
        format,
    )?;
    let normals: Vec<[f32; 3]> = tablet.normals.iter().map(|n| n.to_array()).collect();
    wedgelight_processing::maps::write_exr_rgb(
        &dir.join("truth_normals.exr"),
        set.width,
        set.height,
        &normals,
    )?;
    wedgelight_processing::maps::save_image(
        &dir.join("truth_mask.png"),
        &wedgelight_processing::maps::mask_png(set.width, set.height, &tablet.tablet_mask),
    )?;
    let rgb: Vec<[f32; 3]> = lights.iter().map(|l| l.rgb).collect();
    let text = wedgelight_processing::calibration::intensities_text(&rgb);
    let li = dir.join("light_intensities.txt");
    std::fs::write(&li, text)
        .map_err(|e| CliError::new(format!("{} cannot be written: {e}", li.display())))?;
    let meta = dir.join("dataset.json");
    std::fs::write(&meta, serde_json::to_string(set).unwrap_or_default())
        .map_err(|e| CliError::new(format!("{} cannot be written: {e}", meta.display())))?;
    eprintln!("  generated in {:.1} s", t.elapsed().as_secs_f64());
    Ok(())
}

/// Generates the data set unless a matching one is there.
fn ensure_dataset(args: &BenchArgs) -> Result<(), CliError> {
    let set = DataSet {
        images: args.images,
        width: args.width,
        height: args.height,
        bits: args.bits,
        jpeg: args.jpeg,
        near: args.near,
        // 3: PNG frames carry a gAMA chunk of 1.0; 4: distant lights; 5:
        // near lights on the matte tablet with relief.
        generator: if args.near { 5 } else { 4 },
    };
    std::fs::create_dir_all(&args.dir).map_err(|e| {
        CliError::new(format!(
            "bench folder {} cannot be created: {e}",
            args.dir.display()
        ))
    })?;
    let existing: Option<DataSet> = std::fs::read_to_string(args.dir.join("dataset.json"))
        .ok()
        .and_then(|s| serde_json::from_str(&s).ok());
    if args.regenerate || existing.as_ref() != Some(&set) {
        generate(&args.dir, &set)?;
    }
    Ok(())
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

/// NaN for no rounds (none are run with fewer than one).
fn median(v: &mut [f64]) -> f64 {
    wedgelight_processing::stats::median_in_place(v).unwrap_or(f64::NAN)
}

/// Times the solve on the benchmark stack called directly and through its
/// plugin, alternating which goes first, and reports the medians.
pub fn plugin_overhead(args: &BenchArgs, rounds: usize) -> Result<(), CliError> {
    ensure_dataset(args)?;
    let rounds = rounds.max(1);
    use wedgelight_plugin_api::Kind;
    use wedgelight_processing::ps::{self, PsInput, PsOptions, SolverId};
    use wedgelight_processing::Progress;

    let lp =
        wedgelight_processing::lp::LightFile::read(&args.dir.join("capture").join("capture.lp"))?;
    let directions = lp.directions();
    eprintln!("Decoding {} images...", lp.entries.len());
    let stack = wedgelight_processing::stack::ImageStack::load(&lp.images(), &Progress::none())?;
    let rgb = wedgelight_processing::calibration::read_intensities(
        &args.dir.join("light_intensities.txt"),
        directions.len(),
    )?;
    let calibration = wedgelight_processing::calibration::LightCalibration::from_intensities(
        &rgb,
        &directions,
        wedgelight_processing::calibration::DomeIdentity {
            model: "bench".into(),
            firmware: String::new(),
            led_count: directions.len(),
        },
        "bench",
    );
    let solver = SolverId::from_id(&args.solver).ok_or_else(|| {
        CliError::usage(format!(
            "--solver {} is not ps-robust or ps-l2",
            args.solver
        ))
    })?;
    let host = crate::plugins::PluginArgs::default().host();
    let plugin = host.find(Kind::Solver, &args.solver).ok_or_else(|| {
        CliError::new(format!(
            "the solver plugin {} was not found beside the executable",
            args.solver
        ))
    })?;
    let options = PsOptions {
        solver,
        ..PsOptions::default()
    };
    let input = PsInput {
        stack: stack.view(),
        directions: &directions,
        calibration: Some(&calibration),
        mask: None,
        near: None,
        cfa: None,
    };
    let (mut direct, mut via) = (Vec::new(), Vec::new());
    for round in 0..rounds {
        let time_direct = || -> Result<f64, CliError> {
            let t = Instant::now();
            let r = ps::solve(&input, &options, &Progress::none())?;
            std::hint::black_box(&r);
            Ok(t.elapsed().as_secs_f64())
        };
        let time_plugin = || -> Result<f64, CliError> {
            let t = Instant::now();
            let r = crate::plugins::solve_with(
                plugin,
                &crate::plugins::SolveCall {
                    solver,
                    view: stack.view(),
                    directions: &directions,
                    calibration: Some(&calibration),
                    mask: None,
                    robust: &options.robust,
                },
                &Progress::none(),
            )?;
            std::hint::black_box(&r);
            Ok(t.elapsed().as_secs_f64())
        };
        if round % 2 == 0 {
            direct.push(time_direct()?);
            via.push(time_plugin()?);
        } else {
            via.push(time_plugin()?);
            direct.push(time_direct()?);
        }
        eprintln!(
            "  round {}: direct {:.3} s, plugin {:.3} s",
            round + 1,
            direct[round],
            via[round]
        );
    }
    let (d, p) = (median(&mut direct), median(&mut via));
    let overhead = 100.0 * (p - d) / d;
    println!(
        "Solve ({}) on {} RGB images of {}x{}, {rounds} rounds each, alternating:",
        args.solver,
        stack.len(),
        stack.width(),
        stack.height()
    );
    println!(
        "  machine: {} ({} cores)",
        cpu_model(),
        std::thread::available_parallelism().map_or(1, usize::from)
    );
    println!("  direct call:        median {d:.3} s");
    println!(
        "  through the plugin: median {p:.3} s ({})",
        plugin.path.display()
    );
    println!("  overhead:           {overhead:+.2} %   (bar: under 2 %)");
    let doc = serde_json::json!({
        "machine": cpu_model(), "solver": args.solver, "rounds": rounds,
        "direct_s": direct, "plugin_s": via, "direct_median_s": d, "plugin_median_s": p, "overhead_percent": overhead,
    });
    let path = args.dir.join("bench-plugin.json");
    let _ = std::fs::write(
        &path,
        serde_json::to_string_pretty(&doc).unwrap_or_default(),
    );
    println!("  written to {}", path.display());
    Ok(())
}

/// Times the PTM fit (through its plugin) and both normal integrations on
/// the benchmark stack: the bars are 3 s and 2 s at 1600x1200.
/// Decoders side by side on the bench set's first `frames` PNGs, one
/// thread, each frame decoded once per decoder: the `image` crate (what
/// `process` uses) and the `png` crate called directly into a reused
/// buffer (no per-frame allocation or zeroing).
pub fn decoders(args: &BenchArgs, frames: usize) -> Result<(), CliError> {
    ensure_dataset(args)?;
    let lp =
        wedgelight_processing::lp::LightFile::read(&args.dir.join("capture").join("capture.lp"))?;
    let paths: Vec<PathBuf> = lp.images().into_iter().take(frames.max(1)).collect();
    let bytes: Vec<Vec<u8>> = paths
        .iter()
        .map(|p| std::fs::read(p).map_err(|e| CliError::new(format!("{}: {e}", p.display()))))
        .collect::<Result<_, _>>()?;
    let t = Instant::now();
    for b in &bytes {
        let img = image::load_from_memory_with_format(b, image::ImageFormat::Png)
            .map_err(|e| CliError::new(e.to_string()))?;
        std::hint::black_box(&img);
    }
    let image_s = t.elapsed().as_secs_f64() / bytes.len() as f64;
    let mut buf = Vec::new();
    let t = Instant::now();
    for b in &bytes {
        let mut decoder = png::Decoder::new(std::io::Cursor::new(b.as_slice()));
        decoder.set_transformations(png::Transformations::EXPAND);
        let mut reader = decoder
            .read_info()
            .map_err(|e| CliError::new(e.to_string()))?;
        buf.resize(reader.output_buffer_size().unwrap_or(0), 0);
        reader
            .next_frame(&mut buf)
            .map_err(|e| CliError::new(e.to_string()))?;
        std::hint::black_box(&buf);
    }
    let png_s = t.elapsed().as_secs_f64() / bytes.len() as f64;
    let mb = bytes.iter().map(Vec::len).sum::<usize>() as f64 / bytes.len() as f64 / 1e6;
    println!(
        "PNG decoding, {} frames of {}x{} ({mb:.1} MB each on disk), one thread ({}):",
        bytes.len(),
        args.width,
        args.height,
        cpu_model()
    );
    println!(
        "  image crate (process's path):      {:.1} ms a frame",
        image_s * 1000.0
    );
    println!(
        "  png crate, reused output buffer:   {:.1} ms a frame",
        png_s * 1000.0
    );
    Ok(())
}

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
    let base = crate::pipeline::peak_memory_bytes();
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
        gib(crate::pipeline::peak_memory_bytes())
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
        gib(crate::pipeline::peak_memory_bytes())
    );
    Ok(())
}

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
    let host = crate::plugins::PluginArgs::default().host();
    let fitter = host
        .find(Kind::PtmFitter, "ptm")
        .ok_or_else(|| CliError::new("the ptm plugin was not found beside the executable"))?;
    let mut fit_s = Vec::new();
    for _ in 0..rounds {
        let t = Instant::now();
        let fit = crate::plugins::fit_ptm(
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

/// The benchmarks' light setup: four tinted lights, one per quadrant, 38°
/// up, and a little ambient.
fn four_lights() -> wedgelight_processing::relight::LightSetup {
    use wedgelight_processing::relight::{Light, LightSetup};
    let light = |d: [f32; 3], c: [f32; 3]| Light {
        direction: d,
        colour: c,
        intensity: 0.6,
    };
    LightSetup {
        lights: vec![
            light([-0.6, 0.5, 0.62], [1.0, 0.95, 0.85]),
            light([0.6, 0.5, 0.62], [0.8, 0.9, 1.0]),
            light([0.6, -0.5, 0.62], [1.0, 0.8, 0.7]),
            light([-0.6, -0.5, 0.62], [0.9, 1.0, 0.9]),
        ],
        ambient: [0.05; 3],
    }
}

/// Frames per second of the CPU relighting path at the benchmark size:
/// four lights, `wet` (the heaviest photorealistic style), 8-bit sRGB out.
pub fn relight_fps(args: &BenchArgs, frames: usize) -> Result<(), CliError> {
    use wedgelight_processing::relight::{self, Style, StyleOptions};
    let frames = frames.max(1);
    let tablet = wedgelight_processing::sim::VirtualTablet::generate(
        &wedgelight_processing::sim::TabletSpec {
            width: args.width,
            height: args.height,
            seed: 3,
            lines: 8,
        },
    );
    let normals: Vec<[f32; 3]> = tablet.normals.iter().map(|n| n.to_array()).collect();
    let albedo = tablet.albedo.clone();
    let setup = four_lights();
    let style = Style::parse("wet").map_err(|e| CliError::new(e.to_string()))?;
    let options = StyleOptions::default();
    let mut rgba = vec![0u8; 4 * args.width * args.height];
    // One warm-up frame, then the timed ones; each frame moves the first light.
    let mut times = Vec::new();
    for f in 0..=frames {
        let mut s = setup.clone();
        let a = f as f32 * 0.05;
        s.lights[0].direction = [-0.6 * a.cos(), 0.5 + 0.1 * a.sin(), 0.62];
        let t = Instant::now();
        relight::render_rgba8_into(
            wedgelight_processing::maps::MapsRef::new(&normals, &albedo, args.width, args.height),
            &s,
            &style,
            &options,
            &mut rgba,
        )
        .map_err(|e| CliError::new(e.to_string()))?;
        if f > 0 {
            times.push(t.elapsed().as_secs_f64());
        }
    }
    std::hint::black_box(&rgba);
    // The GPU path, where an adapter exists (a software one counts, and says so).
    let gpu_line = match crate::gpu::GpuRelighter::new() {
        Ok(gpu) => {
            let mut gt = Vec::new();
            for f in 0..=frames.min(10) {
                let t = Instant::now();
                let r = gpu
                    .render(
                        wedgelight_processing::maps::MapsRef::new(
                            &normals,
                            &albedo,
                            args.width,
                            args.height,
                        ),
                        &setup,
                        &style,
                        &options,
                    )
                    .map_err(CliError::new)?;
                std::hint::black_box(&r);
                if f > 0 {
                    gt.push(t.elapsed().as_secs_f64());
                }
            }
            let g = median(&mut gt);
            format!(
                "  GPU ({}): median frame {:.1} ms = {:.1} fps, upload and readback included",
                gpu.adapter,
                g * 1000.0,
                1.0 / g
            )
        }
        Err(e) => format!("  GPU: not measured ({e})"),
    };
    let med = median(&mut times);
    println!(
        "CPU relighting, {}x{}, four lights, wet, to 8-bit sRGB ({} cores, {}):",
        args.width,
        args.height,
        std::thread::available_parallelism().map_or(1, usize::from),
        cpu_model()
    );
    println!(
        "  CPU: median frame {:.1} ms = {:.1} fps over {frames} frames   (bar: 30 fps)",
        med * 1000.0,
        1.0 / med
    );
    println!("{gpu_line}");
    Ok(())
}

/// The kiosk after the last frame, timed on the real capture job
/// (simulated dome and camera): the quick preview (frames shrunk as they
/// are saved), the first full-resolution maps (the solve done during the
/// capture) and the final ones (`process` from the band store, started on
/// the first maps as the kiosk does), each from the last saved frame; then
/// `process` on the same capture folder, the yardstick. With `json`, one
/// JSON object on stdout and the text on stderr.
pub fn preview_latency(args: &BenchArgs, json: bool) -> Result<(), CliError> {
    use crate::kiosk::jobs::{self, Hardware, JobEvent};
    let say = |line: String| {
        if json {
            eprintln!("{line}");
        } else {
            println!("{line}");
        }
    };
    let out = args.dir.join("preview-capture");
    // Only a simulated capture of ours is cleared, never a folder of the user's.
    super::demo::clear_previous(&out)?;
    std::fs::create_dir_all(&args.dir)
        .map_err(|e| CliError::new(format!("{} cannot be made: {e}", args.dir.display())))?;
    let hw = Hardware {
        dome: format!("mock,leds={}", args.images),
        camera: format!("mock:{}x{}", args.width, args.height),
        exposure_ms: 0.0,
    };
    say(format!(
        "Simulated capture of {} frames of {}x{} into {} ...",
        args.images,
        args.width,
        args.height,
        out.display()
    ));
    let t0 = Instant::now();
    let handoff = jobs::StackHandoff::default();
    let job_handoff = handoff.clone();
    let capture_dir = out.clone();
    let results = jobs::results_folder(&capture_dir);
    let mut job = jobs::Job::spawn("capture", move |tx, control| {
        let capture = jobs::CaptureJob {
            hardware: hw,
            folder: out,
            calibration: None,
            metadata: std::collections::BTreeMap::new(),
            resume: false,
        };
        jobs::capture(capture, &job_handoff, tx, control);
    })
    .map_err(CliError::new)?;
    let mut capture_s = None;
    let mut first: Option<(crate::kiosk::live::SharedMaps, f64)> = None;
    let mut final_job = None;
    let start_final = || {
        let (dir, res, stack) = (
            capture_dir.clone(),
            results.clone(),
            handoff.take(&capture_dir),
        );
        let preloaded = stack.stack.is_some();
        std::thread::spawn(move || {
            let (tx, rx) = std::sync::mpsc::channel();
            jobs::process(&dir, &res, stack, &tx);
            let done = Instant::now();
            (rx.try_iter().collect::<Vec<_>>(), done, preloaded)
        })
    };
    let ((maps, after, tail, solve), t_preview) = loop {
        let mut got = None;
        for e in job.drain() {
            match e {
                JobEvent::Captured(_) => capture_s = Some(t0.elapsed().as_secs_f64()),
                JobEvent::FirstMaps {
                    maps,
                    after_last_frame_s,
                } => {
                    // As the kiosk does: the final maps start on the first ones.
                    final_job = Some(start_final());
                    first = Some((maps, after_last_frame_s));
                }
                JobEvent::Preview {
                    maps,
                    after_last_frame_s,
                    decode_tail_s,
                    solve_s,
                } => got = Some((maps, after_last_frame_s, decode_tail_s, solve_s)),
                JobEvent::Failed { message, .. } => return Err(CliError::new(message)),
                _ => {}
            }
        }
        if let Some(g) = got {
            break (g, Instant::now());
        }
        if job.is_finished() {
            return Err(CliError::new("the capture ended without a preview"));
        }
        std::thread::sleep(std::time::Duration::from_millis(2));
    };
    let last_frame = t_preview
        .checked_sub(std::time::Duration::from_secs_f64(after))
        .unwrap_or(t_preview);
    let shown = first.as_ref().map_or(&maps, |(m, _)| m);
    let render_s = first_relit_s(shown)?;
    let final_job = final_job.unwrap_or_else(start_final);
    let Ok((events, t_final, preloaded)) = final_job.join() else {
        return Err(CliError::new(
            "the full-resolution job stopped unexpectedly",
        ));
    };
    let mut done = None;
    for e in events {
        match e {
            JobEvent::Processed { maps, .. } => done = Some(maps),
            JobEvent::Failed { message, .. } => return Err(CliError::new(message)),
            _ => {}
        }
    }
    let Some(final_maps) = done else {
        return Err(CliError::new("the full-resolution job ended without maps"));
    };
    let final_s = t_final.duration_since(last_frame).as_secs_f64();
    // The yardstick: `process` on the same capture folder, from its files.
    let yard_out = args.dir.join("preview-yardstick");
    if yard_out.join("report.json").is_file() {
        // An earlier run's result folder (the bench's own name in --dir).
        std::fs::remove_dir_all(&yard_out)
            .map_err(|e| CliError::new(format!("{} cannot be cleared: {e}", yard_out.display())))?;
    }
    let t = Instant::now();
    let yard = crate::pipeline::run(&crate::pipeline::Options {
        input: capture_dir.clone(),
        out: yard_out,
        quiet: true,
        ..Default::default()
    })?;
    let process_s = t.elapsed().as_secs_f64();
    // The kiosk's final maps start from the capture's work (its heights
    // under near lights): how far that leaves them from `process`'s own.
    let final_vs_process_deg =
        crate::pipeline::near::mean_change_deg(&final_maps.normals, &yard.result.normals);
    let times = PreviewTimes {
        capture_s,
        quick: (maps.width, maps.height, after),
        quick_tail_s: tail,
        quick_solve_s: solve,
        first: first.as_ref().map(|(m, s)| (m.width, m.height, *s)),
        final_s,
        preloaded,
        final_vs_process_deg,
        render_s,
        process_s,
    };
    print_preview(&times, args, &capture_dir, json);
    Ok(())
}

/// What `bench --preview` measured, in seconds from the last saved frame.
struct PreviewTimes {
    capture_s: Option<f64>,
    /// The quick preview's size and time.
    quick: (usize, usize, f64),
    quick_tail_s: f64,
    quick_solve_s: f64,
    /// The first full-resolution maps' size and time, where there were any.
    first: Option<(usize, usize, f64)>,
    final_s: f64,
    /// Whether the final maps were solved from the capture's band store.
    preloaded: bool,
    final_vs_process_deg: f64,
    render_s: f64,
    process_s: f64,
}

/// Prints the times with their bars; with `json` the lines go to stderr
/// and one JSON object to stdout.
fn print_preview(t: &PreviewTimes, args: &BenchArgs, capture_dir: &Path, json: bool) {
    let say = |line: String| {
        if json {
            eprintln!("{line}");
        } else {
            println!("{line}");
        }
    };
    let PreviewTimes {
        capture_s,
        quick: (quick_w, quick_h, after),
        quick_tail_s: tail,
        quick_solve_s: solve,
        first,
        final_s,
        preloaded,
        final_vs_process_deg,
        render_s,
        process_s,
    } = *t;
    let cores = std::thread::available_parallelism().map_or(1, usize::from);
    say(format!(
        "Kiosk after the last frame, {} frames of {}x{} ({cores} cores, {}):",
        args.images,
        args.width,
        args.height,
        cpu_model()
    ));
    if let Some(c) = capture_s {
        say(format!(
            "  capture (simulated, frames decoded and solved meanwhile): {c:.1} s"
        ));
    }
    say(format!(
        "  quick preview ({quick_w}x{quick_h}): {after:.2} s   (bar: {:.2} s = 0.05x process)",
        0.05 * process_s
    ));
    say(format!(
        "    of which: the decoder's last frames and the capture's tail {tail:.2} s, the solve {solve:.2} s"
    ));
    match first {
        Some((w, h, s)) => say(format!(
            "  first full-resolution maps ({w}x{h}): {s:.2} s   (bar: {:.2} s = 0.05x process)",
            0.05 * process_s
        )),
        None => {
            say("  first full-resolution maps: none (the frames could not be solved online)".into())
        }
    }
    say(format!(
        "  final full-resolution maps (`process` from {}): {final_s:.2} s   (bar: {:.2} s = 0.25x process)",
        if preloaded { "the band store" } else { "the files" },
        0.25 * process_s
    ));
    say(format!(
        "    their normals against `process`'s: {final_vs_process_deg:.4} degrees on average"
    ));
    say(format!(
        "  first relit picture (four lights, wet): {:.1} ms",
        render_s * 1000.0
    ));
    say(format!(
        "  yardstick: `process` on the capture folder: {process_s:.2} s"
    ));
    if json {
        let obj = serde_json::json!({
            "quick_preview_s": after,
            "full_resolution_first_s": first.map(|(_, _, s)| s),
            "full_resolution_final_s": final_s,
            "final_vs_process_deg": final_vs_process_deg,
            "capture_dir": capture_dir.display().to_string(),
            "process_s": process_s,
            "capture_s": capture_s,
            "first_relit_ms": render_s * 1000.0,
            "images": args.images,
            "width": args.width,
            "height": args.height,
            "cores": cores,
            "machine": cpu_model(),
        });
        println!("{obj}");
    }
}

/// Seconds to the first relit picture of `maps` (four lights, wet), as the kiosk renders it.
fn first_relit_s(maps: &crate::kiosk::live::SharedMaps) -> Result<f64, CliError> {
    use crate::kiosk::render::{render_view, ViewRequest};
    use wedgelight_processing::relight::StyleOptions;
    let request = ViewRequest {
        maps: maps.clone(),
        setup: four_lights(),
        style: "wet".into(),
        options: StyleOptions::default(),
    };
    let t = Instant::now();
    let picture = render_view(&request).map_err(CliError::new)?;
    std::hint::black_box(&picture);
    Ok(t.elapsed().as_secs_f64())
}
