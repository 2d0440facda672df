//! The preview that is up within seconds of the last frame: frames are
//! decoded and shrunk as the capture saves them, and the moment the last one
//! is in, a low-resolution stack is solved and can be relit. The full
//! resolution follows from `process` on the capture folder.

use std::path::{Path, PathBuf};
use std::sync::Arc;

use image::{DynamicImage, ImageBuffer, Rgb};
use wedgelight_processing::calibration::LightCalibration;
use wedgelight_processing::capture::Manifest;
use wedgelight_processing::dome::NearGeometry;
use wedgelight_processing::online::{
    FrameRows, FrameSamples, OnlineOptions, OnlineSetup, OnlineSolver,
};
use wedgelight_processing::ps::{self, PsInput, PsOptions};
use wedgelight_processing::stack::ImageStack;
use wedgelight_processing::{Progress, Vec3};

/// Normal and albedo maps, what the relit views are made from.
#[derive(Debug, Clone)]
pub struct Maps {
    pub width: usize,
    pub height: usize,
    pub normals: Vec<[f32; 3]>,
    pub albedo: Vec<[f32; 3]>,
    /// Full resolution (first or final), or the quick low-resolution solve.
    pub full_resolution: bool,
    /// Which maps these are; agrees with `full_resolution`.
    pub kind: MapsKind,
}

/// Which maps the kiosk shows, in the order they arrive after the last frame.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum MapsKind {
    /// The quick low-resolution solve of the shrunk frames.
    QuickPreview,
    /// Full resolution from the sums accumulated during the capture
    /// ([`wedgelight_processing::online`]): up about a second after the last frame.
    FirstFullResolution,
    /// The final robust maps of `process`, in the result folder.
    Final,
}

impl MapsKind {
    /// What the screen calls these maps.
    #[must_use]
    pub fn label(self) -> &'static str {
        match self {
            Self::QuickPreview => "quick preview",
            Self::FirstFullResolution => "full resolution, first maps (final maps follow)",
            Self::Final => "full resolution, final maps",
        }
    }
}

impl Maps {
    /// The maps `process` wrote into a result folder.
    pub fn load(results: &Path) -> Result<Self, String> {
        let (w, h, normals) =
            wedgelight_processing::maps::read_exr_rgb(&results.join("normals.exr"))
                .map_err(|e| e.to_string())?;
        let (aw, ah, albedo) =
            wedgelight_processing::maps::read_exr_rgb(&results.join("albedo.exr"))
                .map_err(|e| e.to_string())?;
        if (aw, ah) != (w, h) {
            return Err(format!(
                "{} is {aw}x{ah} but normals.exr is {w}x{h}; they come from different runs",
                results.join("albedo.exr").display()
            ));
        }
        Ok(Self {
            width: w,
            height: h,
            normals,
            albedo,
            full_resolution: true,
            kind: MapsKind::Final,
        })
    }
}

impl Maps {
    /// The final maps of a solve (those `process` writes into its result folder).
    #[must_use]
    pub fn from_result(result: wedgelight_processing::ps::PsResult) -> Self {
        Self {
            width: result.width,
            height: result.height,
            normals: result.normals,
            albedo: result.albedo,
            full_resolution: true,
            kind: MapsKind::Final,
        }
    }

    /// The quick preview of full-resolution maps: box-filtered to within
    /// [`PREVIEW_PIXELS`] (undefined pixels left out, normals renormalised).
    #[must_use]
    pub fn shrunk(&self) -> Self {
        let f = preview_factor(self.width, self.height);
        let (sw, sh) = ((self.width / f).max(1), (self.height / f).max(1));
        let mut normals = vec![[f32::NAN; 3]; sw * sh];
        let mut albedo = vec![[f32::NAN; 3]; sw * sh];
        for y in 0..sh {
            for x in 0..sw {
                let (mut n, mut a, mut k) = ([0.0f32; 3], [0.0f32; 3], 0u32);
                for yy in y * f..((y + 1) * f).min(self.height) {
                    for xx in x * f..((x + 1) * f).min(self.width) {
                        let p = yy * self.width + xx;
                        if self.normals[p][0].is_nan() || self.albedo[p][0].is_nan() {
                            continue;
                        }
                        for c in 0..3 {
                            n[c] += self.normals[p][c];
                            a[c] += self.albedo[p][c];
                        }
                        k += 1;
                    }
                }
                let len = (n[0] * n[0] + n[1] * n[1] + n[2] * n[2]).sqrt();
                if k > 0 && len > 0.0 {
                    normals[y * sw + x] = n.map(|v| v / len);
                    albedo[y * sw + x] = a.map(|v| v / k as f32);
                }
            }
        }
        Self {
            width: sw,
            height: sh,
            normals,
            albedo,
            full_resolution: false,
            kind: MapsKind::QuickPreview,
        }
    }
}

/// Pixels of the quick preview at most (400x300).
pub const PREVIEW_PIXELS: usize = 120_000;

/// The shrink factor that brings `width`x`height` within [`PREVIEW_PIXELS`].
#[must_use]
pub fn preview_factor(width: usize, height: usize) -> usize {
    let mut f = 1;
    while (width / f) * (height / f) > PREVIEW_PIXELS {
        f += 1;
    }
    f
}

/// Frames shrunk by a box filter as they arrive, keyed by LED.
#[derive(Debug, Default)]
pub struct LiveStack {
    factor: usize,
    frames: Vec<(usize, DynamicImage)>,
}

impl LiveStack {
    #[must_use]
    pub fn new() -> Self {
        Self::default()
    }

    #[must_use]
    pub fn len(&self) -> usize {
        self.frames.len()
    }

    #[must_use]
    pub fn is_empty(&self) -> bool {
        self.frames.is_empty()
    }

    /// Whether LED `led`'s frame is in.
    #[must_use]
    pub fn has(&self, led: usize) -> bool {
        self.frames.iter().any(|(l, _)| *l == led)
    }

    /// Decodes a saved frame file and keeps it shrunk. A frame retaken on a
    /// resume replaces the earlier one.
    pub fn add_file(&mut self, led: usize, path: &Path) -> Result<(), String> {
        // Within the machine's limits, its header checked first.
        let limits = wedgelight_processing::stack::DecodeLimits::default();
        let img =
            wedgelight_processing::stack::open_image(path, &limits).map_err(|e| e.to_string())?;
        self.add(led, &img);
        Ok(())
    }

    /// Keeps a frame shrunk (16-bit RGB, whatever it came as).
    pub fn add(&mut self, led: usize, img: &DynamicImage) {
        let (w, h) = (img.width() as usize, img.height() as usize);
        if self.factor == 0 {
            self.factor = preview_factor(w, h);
        }
        let f = self.factor;
        let src = img.to_rgb16();
        let (sw, sh) = ((w / f).max(1), (h / f).max(1));
        let mut out: ImageBuffer<Rgb<u16>, Vec<u16>> = ImageBuffer::new(sw as u32, sh as u32);
        let n = (f * f) as u32;
        for (x, y, px) in out.enumerate_pixels_mut() {
            let mut acc = [0u32; 3];
            for dy in 0..f {
                for dx in 0..f {
                    let sx = (x as usize * f + dx).min(w - 1) as u32;
                    let sy = (y as usize * f + dy).min(h - 1) as u32;
                    let p = src.get_pixel(sx, sy);
                    for k in 0..3 {
                        acc[k] += u32::from(p[k]);
                    }
                }
            }
            *px = Rgb(acc.map(|a| ((a + n / 2) / n) as u16));
        }
        self.frames.retain(|(l, _)| *l != led);
        self.frames.push((led, DynamicImage::ImageRgb16(out)));
    }

    /// Solves the shrunk stack with the robust solver, lights from the
    /// manifest and intensities from its calibration (when it has one).
    /// Consumes the stack: its frames move into the solver's, uncopied.
    pub fn solve(
        self,
        manifest: &Manifest,
        calibration: Option<&LightCalibration>,
        progress: &Progress<'_>,
    ) -> Result<Maps, String> {
        let mut frames = self.frames;
        frames.sort_by_key(|(led, _)| *led);
        let mut directions: Vec<Vec3> = Vec::new();
        let mut images = Vec::new();
        let mut names = Vec::new();
        for (led, img) in frames {
            let Some(d) = manifest
                .frames
                .iter()
                .find(|f| f.led == led)
                .map(|f| f.direction)
            else {
                continue;
            };
            directions.push(Vec3::new(d[0] as f32, d[1] as f32, d[2] as f32));
            images.push(img);
            names.push(format!("LED {led}"));
        }
        // Pair the calibration with the LEDs by direction, as `process` does.
        let mut cal = None;
        if let Some(c) = calibration {
            let matched = c.match_lights(&directions);
            if matched.iter().all(Option::is_some) {
                let picked: Vec<usize> = matched.iter().filter_map(|m| *m).collect();
                cal = c.subset(&picked);
            }
        }
        let stack = ImageStack::from_images(images, &names).map_err(|e| e.to_string())?;
        let input = PsInput {
            stack: stack.view(),
            directions: &directions,
            calibration: cal.as_ref(),
            mask: None,
            near: None,
            cfa: None,
        };
        let result = ps::solve(&input, &PsOptions::default(), progress)
            .map_err(|e| format!("the quick preview cannot be solved: {e}"))?;
        Ok(Maps {
            width: result.width,
            height: result.height,
            normals: result.normals,
            albedo: result.albedo,
            full_resolution: false,
            kind: MapsKind::QuickPreview,
        })
    }
}

/// The full-resolution solve done during the capture: each saved frame is
/// added to an [`OnlineSolver`] (on the decoder thread), so that the first
/// full-resolution maps are one solve of the sums away at the last frame.
#[derive(Debug)]
pub struct OnlineFeed {
    /// One direction per LED of the dome (the solver's lights).
    directions: Vec<Vec3>,
    near: Option<NearGeometry>,
    calibration: Option<LightCalibration>,
    solver: Option<OnlineSolver>,
    /// Each LED's frame file, to feed again what the solver asks for.
    files: Vec<Option<PathBuf>>,
    /// Set once the frames cannot be used (not linear, another size): the
    /// first maps are then left to `process`.
    stopped: bool,
    added: usize,
}

impl OnlineFeed {
    /// A feed for a dome with these LED directions, its near-light geometry
    /// (when it records one) and the capture's light calibration (paired
    /// with the LEDs by direction, as `process` does).
    #[must_use]
    pub fn new(
        directions: &[[f64; 3]],
        near: Option<NearGeometry>,
        calibration: Option<&LightCalibration>,
    ) -> Self {
        let directions: Vec<Vec3> = directions
            .iter()
            .map(|d| Vec3::new(d[0] as f32, d[1] as f32, d[2] as f32))
            .collect();
        let calibration = calibration.and_then(|c| {
            let matched = c.match_lights(&directions);
            let picked: Option<Vec<usize>> = matched.into_iter().collect();
            c.subset(&picked?)
        });
        Self {
            files: vec![None; directions.len()],
            near: near.filter(|g| g.leds_mm.len() >= directions.len()),
            directions,
            calibration,
            solver: None,
            stopped: false,
            added: 0,
        }
    }

    /// Adds LED `led`'s saved frame `img` (read from `path`, linear light).
    /// A retaken frame (a resume) is left out: its first take is in the sums.
    pub fn add(&mut self, led: usize, path: &Path, img: &DynamicImage) {
        if self.stopped || led >= self.directions.len() {
            return;
        }
        if self.files[led].is_some() {
            return;
        }
        self.files[led] = Some(path.to_path_buf());
        if self.solver.is_none() {
            match self.setup(img) {
                Some(s) => self.solver = Some(s),
                None => {
                    self.stopped = true;
                    return;
                }
            }
        }
        if !self.feed(led, img) {
            self.stopped = true;
            return;
        }
        self.added += 1;
        // Frames the solver wants again (its warm-up), from their files.
        let pending = self.solver.as_ref().map(OnlineSolver::pending_lights);
        for j in pending.unwrap_or_default() {
            let again = self.files[j].as_deref().and_then(|p| {
                wedgelight_processing::stack::open_image(p, &Default::default()).ok()
            });
            if !again.is_some_and(|img| self.feed(j, &img)) {
                self.stopped = true;
                return;
            }
        }
        // Near lights: the heights from the running normals, twice during
        // the capture (they change the LEDs' directions smoothly).
        let n = self.directions.len();
        if self.near.is_some() && (self.added == n / 3 || self.added == 2 * n / 3) {
            self.refresh_heights();
        }
    }

    fn setup(&self, img: &DynamicImage) -> Option<OnlineSolver> {
        use wedgelight_processing::stack::SampleDepth;
        let (w, h) = (img.width() as usize, img.height() as usize);
        let depth = match img {
            DynamicImage::ImageLuma8(_) | DynamicImage::ImageRgb8(_) => SampleDepth::U8,
            DynamicImage::ImageLuma16(_) | DynamicImage::ImageRgb16(_) => SampleDepth::U16,
            _ => return None,
        };
        let channels = if img.color().has_color() { 3 } else { 1 };
        let full = depth.full_scale();
        OnlineSolver::new(OnlineSetup {
            width: w,
            height: h,
            rows: 0..h,
            channels,
            directions: self.directions.clone(),
            calibration: self.calibration.clone(),
            near: self.near.clone(),
            heights_mm: None,
            mask: None,
            cfa: None,
            // The rule `process` applies when no plateau shows below full scale.
            saturation_level: wedgelight_processing::stack::saturation_level(depth, full, 0, 1),
            full_scale: full,
            options: OnlineOptions::default(),
        })
        .ok()
    }

    /// Adds one frame; false if it does not fit the solver.
    fn feed(&mut self, led: usize, img: &DynamicImage) -> bool {
        let Some(solver) = &mut self.solver else {
            return false;
        };
        let samples = match img {
            DynamicImage::ImageLuma8(b) => FrameSamples::U8(b.as_raw()),
            DynamicImage::ImageRgb8(b) => FrameSamples::U8(b.as_raw()),
            DynamicImage::ImageLuma16(b) => FrameSamples::U16(b.as_raw()),
            DynamicImage::ImageRgb16(b) => FrameSamples::U16(b.as_raw()),
            _ => return false,
        };
        solver
            .add(&FrameRows {
                light: led,
                row0: 0,
                samples,
                codes: None,
            })
            .is_ok()
    }

    fn refresh_heights(&mut self) {
        let Some(solver) = &self.solver else {
            return;
        };
        let maps = solver.maps();
        if let (Some(h), Some(solver)) = (
            self.heights_of(&maps.normals, maps.width, maps.height),
            &mut self.solver,
        ) {
            let _ = solver.set_heights_mm(Some(h));
        }
    }

    /// Under near lights, the surface's heights in mm integrated from
    /// `normals` (`width` x `height`), on the reduced grid of `process`'s
    /// near passes: smooth, and cheap. `None` under distant lights.
    fn heights_of(&self, normals: &[[f32; 3]], width: usize, height: usize) -> Option<Vec<f32>> {
        let near = self.near.as_ref()?;
        let mm = near.mm_per_px(width);
        let grid = wedgelight_core::pipeline::near::Grid::new(width, height);
        grid.heights_mm(normals, mm).ok()
    }

    /// The heights of the first maps, for the final solve (`process`'s
    /// reduced near passes then need not find them): `None` under distant
    /// lights, or when the frames could not be solved online.
    #[must_use]
    pub fn heights_mm(&self, maps: &Maps) -> Option<Vec<f32>> {
        if self.stopped || self.solver.is_none() {
            return None;
        }
        self.heights_of(&maps.normals, maps.width, maps.height)
    }

    /// Frames in the sums.
    #[must_use]
    pub fn len(&self) -> usize {
        self.added
    }

    #[must_use]
    pub fn is_empty(&self) -> bool {
        self.added == 0
    }

    /// The first full-resolution maps, from the sums so far; `None` when
    /// the frames could not be used or fewer than three are in.
    #[must_use]
    pub fn maps(&self) -> Option<Maps> {
        let solver = self
            .solver
            .as_ref()
            .filter(|_| !self.stopped && self.added >= 3)?;
        let r = solver.maps();
        Some(Maps {
            width: r.width,
            height: r.height,
            normals: r.normals,
            albedo: r.albedo,
            full_resolution: true,
            kind: MapsKind::FirstFullResolution,
        })
    }
}

/// Shared maps of one side.
pub type SharedMaps = Arc<Maps>;

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn frames_are_shrunk_by_averaging_within_the_preview_size() {
        assert_eq!(preview_factor(400, 300), 1);
        assert_eq!(preview_factor(1600, 1200), 4);
        let f = preview_factor(6000, 4000);
        assert!((6000 / f) * (4000 / f) <= PREVIEW_PIXELS);
        let mut live = LiveStack::new();
        // 8-bit grey in, 16-bit RGB out, each output pixel the mean of its block.
        let img = image::GrayImage::from_fn(800, 600, |x, _| {
            image::Luma([if x % 2 == 0 { 0 } else { 255 }])
        });
        live.add(3, &DynamicImage::ImageLuma8(img));
        assert_eq!((live.len(), live.has(3), live.has(4)), (1, true, false));
        let DynamicImage::ImageRgb16(small) = &live.frames[0].1 else {
            panic!("not 16-bit RGB");
        };
        assert_eq!(small.dimensions(), (400, 300));
        // Half 0, half 65535 (255 widened): the mean, rounded.
        assert_eq!(small.get_pixel(10, 10).0, [32768; 3]);
        // A retake replaces the frame of the same LED.
        live.add(
            3,
            &DynamicImage::ImageLuma8(image::GrayImage::new(800, 600)),
        );
        assert_eq!(live.len(), 1);
    }
}
