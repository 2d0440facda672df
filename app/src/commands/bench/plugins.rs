//! The plugin overhead: the solve called directly against the same solve
//! through its solver plugin.

use std::time::Instant;

use super::dataset::ensure_dataset;
use super::{cpu_model, median, BenchArgs};
use crate::CliError;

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
    let host = crate::cli::PluginArgs::default().host();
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
            let r = wedgelight_core::plugins::solve_with(
                plugin,
                &wedgelight_core::plugins::SolveCall {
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
