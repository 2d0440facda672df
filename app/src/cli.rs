//! Command-line parsing (clap) and dispatch.

use std::ffi::OsString;
use std::path::PathBuf;

use clap::{Parser, Subcommand};
use wedgelight_processing::stack::SampleDepth;

use crate::commands::{
    batch, bench, capture, db, demo, fatcross, plugins, process, ptm, publish, relight, serve,
};
use crate::CliError;

#[derive(Debug, Parser)]
#[command(
    name = "wedgelight",
    version,
    about = "Relightable virtual cuneiform tablets from a light dome.",
    long_about = "Relightable virtual cuneiform tablets from a light dome: light calibration, photometric stereo, normal and albedo maps."
)]
pub struct Cli {
    #[command(subcommand)]
    pub command: Option<Command>,
}

/// `wedgelight kiosk` options; with none, simulated hardware unless the
/// kiosk remembers other devices.
#[derive(Debug, Clone, Default, clap::Args)]
pub struct KioskArgs {
    /// The kiosk's folder: state, calibrations, captures, results
    /// (default: $WEDGELIGHT_HOME, else ~/wedgelight).
    #[arg(long)]
    pub dir: Option<PathBuf>,
    /// Use this dome (mock, serial:PATH, usb:VID:PID).
    #[arg(long)]
    pub dome: Option<String>,
    /// Use this camera (mock[:WxH], uvc:N).
    #[arg(long)]
    pub camera: Option<String>,
    /// A window rather than full screen.
    #[arg(long)]
    pub windowed: bool,
    /// Walk through every screen on simulated hardware, saving a screenshot of each into DIR.
    #[arg(long, value_name = "DIR")]
    pub tour: Option<PathBuf>,
}

impl KioskArgs {
    #[must_use]
    pub fn options(&self) -> wedgelight_kiosk::KioskOptions {
        wedgelight_kiosk::KioskOptions {
            dir: self
                .dir
                .clone()
                .unwrap_or_else(wedgelight_kiosk::KioskOptions::default_dir),
            dome: self.dome.clone(),
            camera: self.camera.clone(),
            windowed: self.windowed,
            tour: self.tour.clone(),
        }
    }
}

#[derive(Debug, Subcommand)]
pub enum Command {
    /// The touch kiosk (the default): guided calibration, capture and relighting.
    Kiosk(KioskArgs),
    /// The whole workflow headless on a simulated dome and tablet.
    Demo {
        /// Folder for the simulated capture and the results.
        #[arg(long, default_value = "wedgelight-demo")]
        out: PathBuf,
        /// Image size, WIDTHxHEIGHT.
        #[arg(long, default_value = "640x480", value_parser = parse_size)]
        size: (usize, usize),
        /// LEDs of the simulated dome (256: the paper's geodesic dome).
        #[arg(long, default_value_t = 256)]
        lights: usize,
        /// Bit depth of the frames: 8, or 16 (the simulated 12-bit sensor).
        #[arg(long, default_value_t = 16, value_parser = parse_bits)]
        bits: u32,
        /// Seed of the simulated sensor noise.
        #[arg(long, default_value_t = 7)]
        seed: u64,
    },
    /// White-sheet light calibration: captures the sheet under every LED and writes FILE.
    Calibrate(capture::CalibrateArgs),
    /// One frame per LED into a capture folder (PNG frames, .lp, manifest.json).
    Capture(capture::CaptureArgs),
    /// The cameras and domes attached to this machine.
    Devices {
        /// As JSON.
        #[arg(long)]
        json: bool,
    },
    /// The plugins found (solvers, PTM fitters, filters, annotation stores) and any refused.
    Plugins {
        #[command(flatten)]
        plugins: crate::cli::PluginArgs,
        /// As JSON.
        #[arg(long)]
        json: bool,
    },
    /// Images + lights to normal and albedo maps.
    Process(process::ProcessArgs),
    /// An archive processed again: every capture folder and .lp under ROOT, here or on Slurm.
    Batch(batch::BatchArgs),
    /// A relit view of a result folder at full resolution, in any style.
    Relight(relight::RelightArgs),
    /// Every side of a tablet in one picture (the CDLI fatcross), relit under the same lights.
    Fatcross(fatcross::FatcrossArgs),
    /// The tablet's web edition: Deep Zoom pyramids, a WebGL2 relighting viewer, W3C annotations.
    Publish(publish::PublishArgs),
    /// Serves a published site on localhost for a quick look.
    Serve(serve::ServeArgs),
    /// PTM files: `ptm info FILE`, `ptm render FILE --light u,v --out IMAGE`.
    #[command(subcommand)]
    Ptm(ptm::PtmCommand),
    /// The annotation database: `db --db FILE import|export|tablets|list|show`.
    Db(db::DbArgs),
    /// Time `process` on a realistic stack (256 RGB PNGs of 1600x1200 by default).
    Bench {
        /// Folder for the generated data set (reused between runs).
        #[arg(long, default_value = "wedgelight-bench")]
        dir: PathBuf,
        #[arg(long, default_value_t = 256)]
        images: usize,
        #[arg(long, default_value = "1600x1200", value_parser = parse_size)]
        size: (usize, usize),
        #[arg(long, default_value = "ps-robust")]
        solver: String,
        /// Bits per sample of the generated frames: 8 or 16.
        #[arg(long, default_value_t = 8, value_parser = clap::value_parser!(u32).range(8..=16))]
        bits: u32,
        /// Passed to `process --memory-limit` (default: its own default).
        #[arg(long = "memory-limit")]
        memory_limit: Option<String>,
        /// Also fit the PTM (`process --ptm`).
        #[arg(long)]
        ptm: bool,
        /// Save the frames as a camera does, sRGB JPEG at quality Q (default: linear PNG).
        #[arg(long, value_name = "Q", value_parser = clap::value_parser!(u8).range(1..=100))]
        jpeg: Option<u8>,
        /// Near lights: the frames lit by a 50 cm dome's LEDs as point
        /// sources, processed with its `.dome` and, beside it, as distant lights.
        #[arg(long)]
        near: bool,
        /// Generate the data set again even if it exists.
        #[arg(long)]
        regenerate: bool,
        /// Time the solve called directly and through its plugin, N rounds each.
        #[arg(long = "plugin-overhead", value_name = "N")]
        plugin_overhead: Option<usize>,
        /// Time the PTM fit and both normal integrations, N rounds each.
        #[arg(long = "ptm-depth", value_name = "N")]
        ptm_depth: Option<usize>,
        /// Time both normal integrations at SIZE on a simulated tablet's
        /// normals (no capture), with their peak memory.
        #[arg(long = "depth")]
        depth: bool,
        /// Time PNG decoders side by side on the set's first N frames.
        #[arg(long = "decode", value_name = "N")]
        decode: Option<usize>,
        /// Frames per second of the CPU relighting (four lights, wet), over N frames.
        #[arg(long = "relight", value_name = "N")]
        relight: Option<usize>,
        /// Time the kiosk's preview: a simulated capture of IMAGES frames of
        /// SIZE, from its last frame to the first relit picture.
        #[arg(long)]
        preview: bool,
        /// With --preview: print one JSON object on stdout (the times from
        /// the last saved frame, the capture folder), the rest on stderr.
        #[arg(long, requires = "preview")]
        json: bool,
    },
}

fn parse_size(s: &str) -> Result<(usize, usize), String> {
    let (w, h) = s
        .split_once(['x', 'X'])
        .ok_or_else(|| format!("{s:?} is not WIDTHxHEIGHT"))?;
    let p = |v: &str| {
        v.trim()
            .parse::<usize>()
            .map_err(|_| format!("{s:?} is not WIDTHxHEIGHT"))
    };
    let (w, h) = (p(w)?, p(h)?);
    if w == 0 || h == 0 {
        return Err(format!("{s:?} has a zero side"));
    }
    Ok((w, h))
}

fn parse_bits(s: &str) -> Result<u32, String> {
    match s {
        "8" => Ok(8),
        "16" => Ok(16),
        _ => Err(format!("{s:?} is not 8 or 16")),
    }
}

/// Parses `args` (program name first) and runs the command.
pub fn run(args: Vec<OsString>) -> Result<(), CliError> {
    let cli = match Cli::try_parse_from(args) {
        Ok(c) => c,
        Err(e) => {
            use clap::error::ErrorKind;
            if matches!(e.kind(), ErrorKind::DisplayHelp | ErrorKind::DisplayVersion) {
                print!("{e}");
                return Ok(());
            }
            // clap's own message as one sentence: its first line, plus the
            // indented list (e.g. the missing arguments) when it ends in ':'.
            let text = e.to_string();
            let mut lines = text.lines().skip_while(|l| l.trim().is_empty());
            let mut first = lines
                .next()
                .unwrap_or("invalid arguments")
                .trim_start_matches("error: ")
                .to_owned();
            if first.ends_with(':') {
                let items: Vec<&str> = lines
                    .take_while(|l| l.starts_with(' ') && !l.trim().is_empty())
                    .map(str::trim)
                    .collect();
                first = format!("{} {}", first, items.join(", "));
            }
            return Err(CliError::usage(format!("{first} (see wedgelight --help)")));
        }
    };
    // Every command but the kiosk speaks in flags: a message passed along as
    // text (a batch unit's failure, a warning) names them as typed here.
    if !matches!(cli.command, None | Some(Command::Kiosk(_))) {
        wedgelight_core::error::spell_settings_as(crate::error::flag);
    }
    match cli.command {
        None => Ok(wedgelight_kiosk::run(KioskArgs::default().options())?),
        Some(Command::Kiosk(k)) => Ok(wedgelight_kiosk::run(k.options())?),
        Some(Command::Demo {
            out,
            size,
            lights,
            bits,
            seed,
        }) => demo::run(&demo::DemoArgs {
            out,
            width: size.0,
            height: size.1,
            lights,
            depth: if bits == 16 {
                SampleDepth::U16
            } else {
                SampleDepth::U8
            },
            seed,
            quiet: false,
        })
        .map(|_| ()),
        Some(Command::Calibrate(args)) => capture::calibrate(&args).map(|_| ()),
        Some(Command::Capture(args)) => capture::capture(&args).map(|_| ()),
        Some(Command::Devices { json }) => capture::devices(json),
        Some(Command::Plugins { plugins: p, json }) => plugins::run(&p, json),
        Some(Command::Ptm(cmd)) => ptm::run(&cmd),
        Some(Command::Db(args)) => db::run(&args),
        Some(Command::Relight(args)) => {
            let side = relight::run(&args)?;
            println!(
                "Wrote {} ({} style); light setup in {}.",
                args.out.display(),
                args.view.style,
                side.display()
            );
            Ok(())
        }
        Some(Command::Fatcross(args)) => fatcross::run(&args).map(|_| ()),
        Some(Command::Publish(args)) => publish::run(&args).map(|_| ()),
        Some(Command::Batch(args)) => batch::run(&args),
        Some(Command::Serve(args)) => serve::run(&args),
        Some(Command::Process(args)) => {
            let outcome = process::run(&args)?;
            for w in &outcome.report.warnings {
                eprintln!("warning: {w}");
            }
            let s = &outcome.result.stats;
            println!(
                "Solved {} of {} pixels with {} in {:.2} s (total {:.2} s); wrote:",
                s.solved,
                s.pixels,
                outcome.report.solver,
                outcome.report.timings.solve_s,
                outcome.report.timings.total_s
            );
            for f in &outcome.outputs {
                println!("  {}", f.display());
            }
            Ok(())
        }
        Some(Command::Bench {
            dir,
            images,
            size,
            solver,
            bits,
            memory_limit,
            ptm,
            jpeg,
            near,
            regenerate,
            plugin_overhead,
            ptm_depth,
            depth,
            decode,
            relight: relight_frames,
            preview,
            json,
        }) => {
            let args = bench::BenchArgs {
                dir,
                images,
                width: size.0,
                height: size.1,
                solver,
                bits,
                memory_limit,
                ptm,
                jpeg,
                near,
                regenerate,
            };
            if preview {
                return bench::preview_latency(&args, json);
            }
            if depth {
                return bench::depth_at_size(&args);
            }
            if let Some(frames) = decode {
                return bench::decoders(&args, frames);
            }
            match (plugin_overhead, ptm_depth, relight_frames) {
                (Some(rounds), _, _) => bench::plugin_overhead(&args, rounds),
                (None, Some(rounds), _) => bench::ptm_and_depth(&args, rounds),
                (None, None, Some(frames)) => bench::relight_fps(&args, frames),
                (None, None, None) => bench::run(&args).map(|_| ()),
            }
        }
    }
}

/// `--plugins DIR`, shared by every command that loads plugins.
#[derive(
    Debug, Clone, Default, PartialEq, Eq, clap::Args, serde::Serialize, serde::Deserialize,
)]
pub struct PluginArgs {
    /// A folder of plugins, searched before $WEDGELIGHT_PLUGINS and the
    /// executable's folder (repeatable). Every shared library in it is
    /// tried, whatever its name; `wedgelight plugins` lists each refused.
    #[arg(long = "plugins", value_name = "DIR")]
    pub plugin_dirs: Vec<PathBuf>,
}

impl PluginArgs {
    /// The folders, as the core takes them.
    #[must_use]
    pub fn dirs(&self) -> wedgelight_core::plugins::PluginDirs {
        wedgelight_core::plugins::PluginDirs {
            plugin_dirs: self.plugin_dirs.clone(),
        }
    }

    /// This process's plugin host for these folders.
    #[must_use]
    pub fn host(&self) -> std::sync::Arc<wedgelight_plugin_api::PluginHost> {
        self.dirs().host()
    }
}
