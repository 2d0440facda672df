//! The kiosk's latency after the last frame: quick preview, first and final
//! full-resolution maps and the first relit picture, against `process`.

use std::path::Path;
use std::time::Instant;

use super::relight::four_lights;
use super::{cpu_model, BenchArgs};
use crate::CliError;

/// The kiosk after the last frame, timed on the real capture job
/// (simulated dome and camera): the quick preview (frames shrunk as they
/// are saved), the first full-resolution maps (the solve done during the
/// capture) and the final ones (`process` from the band store, started on
/// the first maps as the kiosk does), each from the last saved frame; then
/// `process` on the same capture folder, the yardstick. With `json`, one
/// JSON object on stdout and the text on stderr.
pub fn preview_latency(args: &BenchArgs, json: bool) -> Result<(), CliError> {
    use wedgelight_kiosk::jobs::{self, Hardware, JobEvent};
    let say = |line: String| {
        if json {
            eprintln!("{line}");
        } else {
            println!("{line}");
        }
    };
    let out = args.dir.join("preview-capture");
    // Only a simulated capture of ours is cleared, never a folder of the user's.
    crate::commands::demo::clear_previous(&out)?;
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
    let mut first: Option<(wedgelight_kiosk::live::SharedMaps, f64)> = None;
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
    let yard = wedgelight_core::pipeline::run(&wedgelight_core::pipeline::Options {
        input: capture_dir.clone(),
        out: yard_out,
        ..Default::default()
    })?;
    let process_s = t.elapsed().as_secs_f64();
    // The kiosk's final maps start from the capture's work (its heights
    // under near lights): how far that leaves them from `process`'s own.
    let final_vs_process_deg =
        wedgelight_core::pipeline::near::mean_change_deg(&final_maps.normals, &yard.result.normals);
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
fn first_relit_s(maps: &wedgelight_kiosk::live::SharedMaps) -> Result<f64, CliError> {
    use wedgelight_kiosk::render::{render_view, ViewRequest};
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
