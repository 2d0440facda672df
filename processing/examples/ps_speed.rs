//! Times the robust solve alone on a simulated near-light tablet held in
//! memory, and prints its accuracy and a checksum of the normals' bits, so
//! that a change to the solver's arithmetic can be timed and checked for
//! identity without the pipeline's decode and I/O around it.
//!
//! `cargo run --release -p wedgelight-processing --example ps_speed -- 800x600 256 [rounds] [scratch_dir]`
//!
//! With a scratch folder it also fills a band store there (as a capture
//! does) and times reading its bands alone and solving band by band.

use std::time::Instant;

use wedgelight_processing::bands::{BandPlan, BandWriter, Source, BAND_TARGET_BYTES};
use wedgelight_processing::geometry::fibonacci_hemisphere;
use wedgelight_processing::ps::{angular_error_deg, solve, NearField, PsInput, PsOptions};
use wedgelight_processing::sim::{CaptureOptions, SimLight, TabletSpec, VirtualTablet};
use wedgelight_processing::stack::{ImageInfo, ImageStack, SampleDepth};
use wedgelight_processing::Progress;

fn main() {
    let args: Vec<String> = std::env::args().skip(1).collect();
    let size = args.first().map_or("800x600", String::as_str);
    let (w, h) = size
        .split_once('x')
        .and_then(|(a, b)| Some((a.parse().ok()?, b.parse().ok()?)))
        .unwrap_or((800, 600));
    let n: usize = args.get(1).and_then(|s| s.parse().ok()).unwrap_or(256);
    let rounds: usize = args.get(2).and_then(|s| s.parse().ok()).unwrap_or(3);

    let t = VirtualTablet::generate(&TabletSpec {
        width: w,
        height: h,
        seed: 11,
        lines: 4,
    });
    let dirs = fibonacci_hemisphere(n, 12.0);
    let opt = CaptureOptions::realistic(SampleDepth::U16);
    let near = opt
        .near_lights
        .expect("the realistic capture has near lights");
    let geometry = near.geometry(&dirs);
    let mm_per_px = near.field_width_mm / w as f32;
    let imgs: Vec<_> = SimLight::white(&dirs)
        .iter()
        .enumerate()
        .map(|(j, l)| t.render(l, &opt, j as u64))
        .collect();
    let scratch = args.get(3).map(std::path::PathBuf::from);
    let store = scratch.map(|dir| {
        let info = ImageInfo {
            width: w,
            height: h,
            channels: 3,
            depth: SampleDepth::U16,
        };
        let row = BandPlan::row_bytes(&info, n);
        let plan = BandPlan::new(info, n, (BAND_TARGET_BYTES / row).max(1) as usize);
        let writer = BandWriter::create(plan, &dir).expect("scratch store");
        for (j, img) in imgs.iter().enumerate() {
            let name = std::path::PathBuf::from(format!("led_{j:03}.png"));
            writer.put_image(j, &name, img.clone()).expect("put");
        }
        Source::Banded(writer.finish().expect("store"))
    });
    let stack = ImageStack::from_images(imgs, &[]).expect("same-size frames");
    let heights_mm: Vec<f32> = t.height_px.iter().map(|z| z * mm_per_px).collect();
    let input = PsInput {
        stack: stack.view(),
        directions: &dirs,
        calibration: None,
        mask: None,
        near: Some(NearField {
            geometry: &geometry,
            image_width: w,
            image_height: h,
            row0: 0,
            heights_mm: Some(&heights_mm),
        }),
        cfa: None,
    };
    for round in 0..rounds {
        let t0 = Instant::now();
        let r = solve(&input, &PsOptions::default(), &Progress::none()).expect("solve");
        let s = t0.elapsed().as_secs_f64();
        let (mean, max, _) = angular_error_deg(&r.normals, &t.normals, Some(&t.tablet_mask));
        let sum = r
            .normals
            .iter()
            .chain(&r.albedo)
            .flatten()
            .fold(0u64, |a, v| a.rotate_left(5) ^ u64::from(v.to_bits()));
        if let Some(store) = &store {
            let t0 = Instant::now();
            store
                .for_each_band(
                    |_, _, band| -> Result<(), wedgelight_processing::bands::BandError> {
                        std::hint::black_box(band);
                        Ok(())
                    },
                )
                .expect("read");
            let read_s = t0.elapsed().as_secs_f64();
            let t0 = Instant::now();
            let mut banded = vec![[0f32; 3]; w * h];
            store
                .for_each_band(
                    |_, rows, band| -> Result<(), wedgelight_processing::bands::BandError> {
                        let heights = &heights_mm[rows.start * w..rows.end * w];
                        let input = PsInput {
                            stack: band.view(),
                            near: Some(NearField {
                                row0: rows.start,
                                heights_mm: Some(heights),
                                ..input.near.expect("near")
                            }),
                            ..input
                        };
                        let r =
                            solve(&input, &PsOptions::default(), &Progress::none()).expect("solve");
                        banded[rows.start * w..rows.end * w].copy_from_slice(&r.normals);
                        Ok(())
                    },
                )
                .expect("banded solve");
            let band_s = t0.elapsed().as_secs_f64();
            let same = banded
                .iter()
                .zip(&r.normals)
                .all(|(a, b)| a.map(f32::to_bits) == b.map(f32::to_bits));
            println!("round {round}: band store: read alone {read_s:.3} s, banded solve {band_s:.3} s, same normals {same}");
        }
        println!(
            "round {round}: {w}x{h} x {n} near: solve {s:.3} s, {:.2} us/px, mean {mean:.4} deg, max {max:.2} deg, bits {sum:016x}",
            s * 1e6 / (w * h) as f64
        );
    }
}
