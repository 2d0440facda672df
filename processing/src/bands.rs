//! Row bands: stacks larger than memory, processed a band of rows at a time.
//!
//! Every frame is decoded once, on all cores, and its rows are written into a
//! band-major scratch file: band `b` is one contiguous run holding, light
//! after light, that light's rows of the band. A band is then read back with
//! one positioned read per light and scattered into the solver's tiled
//! layout ([`crate::stack`]), so it is an ordinary [`ImageStack`] of
//! `rows × width` pixels that every per-pixel algorithm takes as it is.
//!
//! Why a scratch store rather than streaming rows from all frames at once:
//! the saturation level is a property of the whole stack (the clipping
//! plateau of a camera that clips below full scale), and it must be known
//! before the first pixel is solved for the result to equal the in-memory
//! one. Decoding everything once before solving gives it exactly, works for
//! every format the decoders read (PNG, TIFF, JPEG, EXR), and costs one
//! sequential write and one read of the stack, which the page cache usually
//! absorbs.
//!
//! The file is named `.wedgelight-scratch-PID-N.bands`; it is removed when
//! the store is dropped, and [`remove_stale`] removes those of processes
//! that no longer run (a killed run).

use std::fs::File;
use std::ops::Range;
use std::os::unix::fs::FileExt;
use std::path::{Path, PathBuf};
use std::sync::atomic::{AtomicUsize, Ordering};

use rayon::prelude::*;

use crate::progress::Progress;
use crate::stack::{self, Builder, Decoded, ImageInfo, ImageStack, Planar, StackError};
use crate::transfer::Decoding;

/// The most samples a band holds by default: larger bands are no faster
/// (the solver works on 64-pixel tiles) and only raise the peak.
pub const BAND_TARGET_BYTES: u64 = 96 << 20;

/// Prefix of scratch file names.
pub const SCRATCH_PREFIX: &str = ".wedgelight-scratch-";

/// Why a banded stack cannot be built or read.
#[derive(Debug, thiserror::Error)]
pub enum BandError {
    #[error("a memory limit of {} is too small for these {count} images of {width}x{height}: one row of all of them with the outputs needs {}", format_bytes(*.limit), format_bytes(*.need))]
    BudgetTooSmall {
        limit: u64,
        need: u64,
        count: usize,
        width: usize,
        height: usize,
    },
    #[error("the scratch store {0} cannot be written ({1}); it needs {2} free there")]
    ScratchWrite(PathBuf, String, String),
    #[error("the scratch store {0} cannot be read back ({1})")]
    ScratchRead(PathBuf, String),
    #[error("image {path} would be number {slot} of a band store planned for {count} images")]
    Slot {
        path: PathBuf,
        slot: usize,
        count: usize,
    },
    #[error(transparent)]
    Stack(#[from] StackError),
}

/// `1.5 GiB`, `320 MiB`, `12 KiB`.
#[must_use]
pub fn format_bytes(b: u64) -> String {
    let b = b as f64;
    if b >= (1u64 << 30) as f64 {
        format!("{:.1} GiB", b / (1u64 << 30) as f64)
    } else if b >= (1u64 << 20) as f64 {
        format!("{:.0} MiB", b / (1u64 << 20) as f64)
    } else {
        format!("{:.0} KiB", (b / 1024.0).ceil())
    }
}

/// How a stack is cut into bands of rows.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct BandPlan {
    pub info: ImageInfo,
    /// Images, one per light.
    pub count: usize,
    pub rows_per_band: usize,
}

impl BandPlan {
    /// Bands of at most `rows_per_band` rows (the last may be shorter).
    #[must_use]
    pub fn new(info: ImageInfo, count: usize, rows_per_band: usize) -> Self {
        Self {
            info,
            count,
            rows_per_band: rows_per_band.clamp(1, info.height.max(1)),
        }
    }

    /// Bytes of one row of every image.
    #[must_use]
    pub fn row_bytes(info: &ImageInfo, count: usize) -> u64 {
        info.image_bytes() / info.height.max(1) as u64 * count as u64
    }

    #[must_use]
    pub fn band_count(&self) -> usize {
        self.info.height.div_ceil(self.rows_per_band)
    }

    /// Rows of band `b`.
    #[must_use]
    pub fn rows(&self, b: usize) -> Range<usize> {
        let start = b * self.rows_per_band;
        start..(start + self.rows_per_band).min(self.info.height)
    }

    /// Pixels of band `b`, row-major indices into the whole image.
    #[must_use]
    pub fn pixels(&self, b: usize) -> Range<usize> {
        let r = self.rows(b);
        r.start * self.info.width..r.end * self.info.width
    }

    /// Bytes of band `b` in the scratch store (all lights).
    #[must_use]
    pub fn band_bytes(&self, b: usize) -> u64 {
        self.rows(b).len() as u64 * Self::row_bytes(&self.info, self.count)
    }

    /// Bytes of the whole stack.
    #[must_use]
    pub fn total_bytes(&self) -> u64 {
        self.info.height as u64 * Self::row_bytes(&self.info, self.count)
    }
}

/// Where a stack lives, and how large its bands are.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Layout {
    /// The whole stack in memory.
    InMemory,
    Banded(BandPlan),
}

/// What a run holds besides the stack, to plan within a budget.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct Budget {
    /// The most memory the run should use, in bytes.
    pub limit_bytes: u64,
    /// Bytes per pixel of outputs held for the whole image (maps, fits).
    pub per_pixel_bytes: u64,
    /// Force bands even when the stack would fit (tests, measurements).
    pub force_bands: bool,
}

/// Chooses between an in-memory stack and bands, and the band height.
///
/// In memory when the stack takes at most a quarter of what the budget
/// leaves after the outputs (so decoding and writing have room). Otherwise
/// bands of at most [`BAND_TARGET_BYTES`], two of which are held at once
/// (one solved while the next is read), next to the frames being decoded
/// (one per core) while the scratch store is built.
pub fn plan(
    info: &ImageInfo,
    count: usize,
    budget: &Budget,
    threads: usize,
) -> Result<Layout, BandError> {
    let pixels = (info.width * info.height) as u64;
    let fixed = pixels * budget.per_pixel_bytes;
    let stack_bytes = info.image_bytes() * count as u64;
    let row = BandPlan::row_bytes(info, count);
    let room = budget.limit_bytes.saturating_sub(fixed);
    if !budget.force_bands && stack_bytes <= room / 4 {
        return Ok(Layout::InMemory);
    }
    // Building the store holds one decoded frame per core (twice: the
    // decoder's own buffer and ours), which must fit beside the outputs too.
    let decode = info.image_bytes() * 2 * threads.max(1) as u64;
    let need_one_row = fixed + 3 * row;
    if room < 3 * row || budget.limit_bytes < fixed + decode.min(room) {
        return Err(BandError::BudgetTooSmall {
            limit: budget.limit_bytes,
            need: need_one_row.max(fixed + decode),
            count,
            width: info.width,
            height: info.height,
        });
    }
    // Two bands in memory and a third's worth for the scatter buffers.
    let band = (room / 3).min(BAND_TARGET_BYTES).max(row);
    let rows = (band / row.max(1)).max(1) as usize;
    Ok(Layout::Banded(BandPlan::new(*info, count, rows)))
}

/// A stack held on disk in bands.
#[derive(Debug)]
pub struct BandStore {
    plan: BandPlan,
    file: File,
    path: PathBuf,
    /// The whole stack's saturation level.
    saturation: f32,
    /// Byte offset of each band in the file.
    offsets: Vec<u64>,
    /// The stored images that make up the stack, in light order (all of
    /// them unless [`BandStore::select`] picked some).
    selection: Vec<usize>,
    /// The file each slot was decoded from.
    names: SlotNames,
    /// 8-bit codes of non-linear frames: their linear values.
    table: Option<crate::transfer::CodeTable>,
}

/// A band store being filled image by image, in any order and from any
/// thread (a capture hands it each frame as it is saved).
#[derive(Debug)]
pub struct BandWriter {
    store: BandStore,
    /// Per slot, once put: the file, its largest sample and how many
    /// samples had it (a retaken frame replaces its slot's entry).
    slots: std::sync::Mutex<Vec<Option<PutImage>>>,
}

#[derive(Debug)]
struct PutImage {
    path: PathBuf,
    max_sample: f32,
    samples_at_max: u64,
}

/// What was put in each slot: the file names, to pair a finished store with
/// a light file's images.
type SlotNames = Vec<Option<PathBuf>>;

static SCRATCH_SEQ: AtomicUsize = AtomicUsize::new(0);

/// Removes scratch stores in `dir` left by processes that no longer run.
pub fn remove_stale(dir: &Path) {
    let Ok(entries) = std::fs::read_dir(dir) else {
        return;
    };
    for e in entries.filter_map(Result::ok) {
        let name = e.file_name().to_string_lossy().into_owned();
        let Some(rest) = name.strip_prefix(SCRATCH_PREFIX) else {
            continue;
        };
        let pid = rest.split('-').next().and_then(|p| p.parse::<u32>().ok());
        let alive = pid
            .is_some_and(|p| p == std::process::id() || Path::new(&format!("/proc/{p}")).exists());
        if !alive {
            let _ = std::fs::remove_file(e.path());
        }
    }
}

fn to_bytes(p: &Planar, range: Range<usize>, out: &mut Vec<u8>) {
    out.clear();
    match p {
        Planar::U8(v) => out.extend_from_slice(&v[range]),
        Planar::U16(v) => {
            out.reserve(range.len() * 2);
            for x in &v[range] {
                out.extend_from_slice(&x.to_ne_bytes());
            }
        }
        Planar::F32(v) => {
            out.reserve(range.len() * 4);
            for x in &v[range] {
                out.extend_from_slice(&x.to_ne_bytes());
            }
        }
    }
}

/// Lights read back per scatter pass: each pass writes every tile of the
/// band, so fewer passes move less memory; the planar buffers are then a
/// quarter of a band at 256 lights.
const READ_LIGHTS: usize = 64;

impl BandStore {
    /// Decodes every image of `paths` once (in parallel) into a scratch file
    /// in `scratch_dir`. Every image must match the plan's size and format.
    /// `decoding` undoes each frame's transfer function; the plan's depth is
    /// the storage depth it gives ([`stack::probe_with`]).
    pub fn build(
        paths: &[PathBuf],
        plan: BandPlan,
        scratch_dir: &Path,
        decoding: &Decoding,
        progress: &Progress<'_>,
    ) -> Result<Self, BandError> {
        if paths.len() != plan.count {
            return Err(BandError::Slot {
                path: paths
                    .get(plan.count)
                    .or(paths.last())
                    .cloned()
                    .unwrap_or_default(),
                slot: paths.len(),
                count: plan.count,
            });
        }
        // Every header before the scratch store is made or a pixel decoded.
        stack::check_headers(paths, decoding.limits())?;
        let mut writer = BandWriter::create(plan, scratch_dir)?;
        writer.store.table = decoding.code_table(plan.info.depth, plan.info.channels);
        progress.start("decode", paths.len());
        paths
            .par_iter()
            .enumerate()
            .try_for_each(|(j, p)| -> Result<(), BandError> {
                if progress.is_cancelled() {
                    return Err(StackError::Cancelled.into());
                }
                let expected = Some((plan.info.width, plan.info.height));
                let d = stack::decode_file_as(p, decoding, j, plan.info.depth, expected)?;
                writer.put_decoded(j, p, &d)?;
                progress.advance("decode", 1, paths.len());
                Ok(())
            })?;
        writer.finish()
    }

    /// Only the stored images `slots`, in that order, make up the stack
    /// from now on (a capture's usable frames). `None` if a slot is out of range.
    #[must_use]
    pub fn select(mut self, slots: &[usize]) -> Option<Self> {
        if slots.iter().any(|&s| s >= self.plan.count) {
            return None;
        }
        self.selection = slots.to_vec();
        Some(self)
    }

    /// For each of `paths`, the slot that was decoded from it; `None` if
    /// any of them is not in the store.
    #[must_use]
    pub fn slots_of(&self, paths: &[PathBuf]) -> Option<Vec<usize>> {
        paths
            .iter()
            .map(|p| {
                self.names
                    .iter()
                    .position(|n| n.as_deref() == Some(p.as_path()))
            })
            .collect()
    }

    /// Images, one per light, of the stack as selected.
    #[must_use]
    pub fn len(&self) -> usize {
        self.selection.len()
    }

    #[must_use]
    pub fn is_empty(&self) -> bool {
        self.selection.is_empty()
    }

    #[must_use]
    pub fn plan(&self) -> &BandPlan {
        &self.plan
    }

    /// The whole stack's saturation level, which every band uses.
    #[must_use]
    pub fn saturation_level(&self) -> f32 {
        self.saturation
    }

    /// Bytes of the scratch file.
    #[must_use]
    pub fn scratch_bytes(&self) -> u64 {
        self.plan.total_bytes()
    }

    #[must_use]
    pub fn scratch_path(&self) -> &Path {
        &self.path
    }

    /// Band `b` as a stack of its rows, in the solvers' tiled layout.
    pub fn band(&self, b: usize) -> Result<ImageStack, BandError> {
        self.band_rows(b, None)
    }

    /// Band `b` as a stack of some of its rows (`keep`: whole-image rows
    /// of the band, ascending; `None`: all), in the solvers' tiled layout:
    /// only those rows are read, which is what makes a sparse look at the
    /// stack (the near-light grid) cheap.
    pub fn band_rows(&self, b: usize, keep: Option<&[usize]>) -> Result<ImageStack, BandError> {
        self.band_rows_into(b, keep, None)
    }

    /// [`BandStore::band_rows`], into `spare`'s memory where it is a band of
    /// the same shape (the one solved two bands ago): no fresh allocation
    /// to fault in, and each light's run is scattered straight from the
    /// bytes read, without a typed copy of it first.
    fn band_rows_into(
        &self,
        b: usize,
        keep: Option<&[usize]>,
        spare: Option<ImageStack>,
    ) -> Result<ImageStack, BandError> {
        let plan = &self.plan;
        let rows = plan.rows(b);
        let band_info = ImageInfo {
            height: rows.len(),
            ..plan.info
        };
        let info = ImageInfo {
            height: keep.map_or(rows.len(), <[usize]>::len),
            ..plan.info
        };
        let chunk = band_info.image_bytes();
        let row_bytes = (chunk / rows.len().max(1) as u64) as usize;
        let run_bytes = row_bytes * info.height;
        let count = self.selection.len();
        let mut builder = Builder::with_shape_reusing(&info, count, spare)?.with_fixed_saturation();
        let read_err = |e: std::io::Error| BandError::ScratchRead(self.path.clone(), e.to_string());
        // One batch of runs, reused for every batch of this band.
        let mut runs: Vec<Vec<u8>> = Vec::new();
        let mut first = 0;
        while first < count {
            let end = (first + READ_LIGHTS).min(count);
            runs.resize_with(end - first, Vec::new);
            runs.par_iter_mut()
                .zip(&self.selection[first..end])
                .try_for_each(|(run, &j)| -> Result<(), BandError> {
                    run.resize(run_bytes, 0);
                    let at = self.offsets[b] + j as u64 * chunk;
                    match keep {
                        None => self.file.read_exact_at(run, at).map_err(read_err),
                        Some(keep) => {
                            for (dst, &y) in run.chunks_exact_mut(row_bytes).zip(keep) {
                                let y = y.checked_sub(rows.start).filter(|y| *y < rows.len());
                                let Some(y) = y else {
                                    return Err(BandError::ScratchRead(
                                        self.path.clone(),
                                        format!("row outside band {b}"),
                                    ));
                                };
                                self.file
                                    .read_exact_at(dst, at + (y * row_bytes) as u64)
                                    .map_err(read_err)?;
                            }
                            Ok(())
                        }
                    }
                })?;
            let views: Vec<&[u8]> = runs.iter().map(Vec::as_slice).collect();
            builder
                .insert_runs(first, &views)
                .map_err(|e| BandError::ScratchRead(self.path.clone(), e.to_string()))?;
            first = end;
        }
        Ok(builder
            .with_table(self.table.clone())
            .finish_with_saturation(self.saturation))
    }

    /// Runs `f` on `read(b)` for every band in order, reading the next band
    /// while `f` works on this one, into the memory of the band before (two
    /// bands are held at once: the one solved and the one read).
    fn prefetched<E: From<BandError> + Send, T: Send + Sync>(
        &self,
        read: impl Fn(usize, Option<ImageStack>) -> Result<Option<(T, ImageStack)>, BandError> + Sync,
        mut f: impl FnMut(usize, &T, &ImageStack) -> Result<(), E> + Send,
    ) -> Result<(), E> {
        let n = self.plan.band_count();
        let mut current = read(0, None).map_err(E::from)?;
        let mut spare = None;
        for b in 0..n {
            let (done, next) = rayon::join(
                || match &current {
                    Some((held, band)) => f(b, held, band),
                    None => Ok(()),
                },
                || (b + 1 < n).then(|| read(b + 1, spare.take())),
            );
            done?;
            match next {
                Some(next) => {
                    let next = next.map_err(E::from)?;
                    spare = std::mem::replace(&mut current, next).map(|(_, band)| band);
                }
                None => break,
            }
        }
        Ok(())
    }
}

impl BandWriter {
    /// An empty store for `plan` in `scratch_dir` (which must exist).
    pub fn create(plan: BandPlan, scratch_dir: &Path) -> Result<Self, BandError> {
        remove_stale(scratch_dir);
        let path = scratch_dir.join(format!(
            "{SCRATCH_PREFIX}{}-{}.bands",
            std::process::id(),
            SCRATCH_SEQ.fetch_add(1, Ordering::Relaxed)
        ));
        let total = plan.total_bytes();
        let file = std::fs::OpenOptions::new()
            .read(true)
            .write(true)
            .create_new(true)
            .open(&path)
            .map_err(|e| {
                BandError::ScratchWrite(path.clone(), e.to_string(), format_bytes(total))
            })?;
        let mut offsets = Vec::with_capacity(plan.band_count());
        let mut at = 0u64;
        for b in 0..plan.band_count() {
            offsets.push(at);
            at += plan.band_bytes(b);
        }
        // From here on the store owns the file and removes it on any error.
        let store = BandStore {
            plan,
            file,
            path,
            saturation: f32::INFINITY,
            offsets,
            selection: (0..plan.count).collect(),
            names: vec![None; plan.count],
            table: None,
        };
        store
            .file
            .set_len(total)
            .map_err(|e| store.write_error(&e))?;
        Ok(Self {
            store,
            slots: std::sync::Mutex::new((0..plan.count).map(|_| None).collect()),
        })
    }

    #[must_use]
    pub fn plan(&self) -> &BandPlan {
        &self.store.plan
    }

    /// Stores image `slot`, decoded from `path` (which names it in errors).
    pub fn put_file(&self, slot: usize, path: &Path) -> Result<(), BandError> {
        self.put_decoded(slot, path, &stack::decode_file(path)?)
    }

    /// Stores an image already in memory as image `slot`.
    pub fn put_image(
        &self,
        slot: usize,
        name: &Path,
        img: image::DynamicImage,
    ) -> Result<(), BandError> {
        self.put_decoded(slot, name, &stack::from_dynamic(img, name)?)
    }

    fn put_decoded(&self, slot: usize, path: &Path, d: &Decoded) -> Result<(), BandError> {
        let store = &self.store;
        let info = store.plan.info;
        if slot >= store.plan.count {
            return Err(BandError::Slot {
                path: path.to_path_buf(),
                slot,
                count: store.plan.count,
            });
        }
        stack::check_shape(path, &d.info(), &info)?;
        let row_samples = info.width * info.channels;
        let mut buf = Vec::new();
        for b in 0..store.plan.band_count() {
            let rows = store.plan.rows(b);
            let chunk = rows.len() as u64 * row_samples as u64 * info.depth.bytes() as u64;
            to_bytes(
                &d.pixels,
                rows.start * row_samples..rows.end * row_samples,
                &mut buf,
            );
            store
                .file
                .write_all_at(&buf, store.offsets[b] + slot as u64 * chunk)
                .map_err(|e| store.write_error(&e))?;
        }
        let (max_sample, samples_at_max) = d.max_and_count_in(store.table.as_ref());
        self.lock_slots()[slot] = Some(PutImage {
            path: path.to_path_buf(),
            max_sample,
            samples_at_max,
        });
        Ok(())
    }

    fn lock_slots(&self) -> std::sync::MutexGuard<'_, Vec<Option<PutImage>>> {
        self.slots
            .lock()
            .unwrap_or_else(std::sync::PoisonError::into_inner)
    }

    /// Whether image `slot` is in.
    #[must_use]
    pub fn has(&self, slot: usize) -> bool {
        self.lock_slots().get(slot).is_some_and(Option::is_some)
    }

    /// The finished store; its saturation level is the images' put so far.
    /// Slots never put read as zeros: [`BandStore::select`] leaves them out.
    pub fn finish(self) -> Result<BandStore, BandError> {
        let slots = self
            .slots
            .into_inner()
            .unwrap_or_else(std::sync::PoisonError::into_inner);
        let (mut max, mut at_max) = (f32::NEG_INFINITY, 0u64);
        for p in slots.iter().flatten() {
            if p.max_sample > max {
                (max, at_max) = (p.max_sample, p.samples_at_max);
            } else if p.max_sample == max {
                at_max += p.samples_at_max;
            }
        }
        let images = slots.iter().flatten().count();
        let mut store = self.store;
        store.names = slots.into_iter().map(|p| p.map(|p| p.path)).collect();
        let info = store.plan.info;
        let samples = (info.width * info.height * info.channels * images) as u64;
        let depth = stack::linear_depth(info.depth, store.table.as_ref());
        store.saturation = stack::saturation_level(depth, max, at_max, samples);
        Ok(store)
    }
}

impl BandStore {
    fn write_error(&self, e: &dyn std::fmt::Display) -> BandError {
        BandError::ScratchWrite(
            self.path.clone(),
            e.to_string(),
            format_bytes(self.plan.total_bytes()),
        )
    }
}

impl Drop for BandStore {
    fn drop(&mut self) {
        let _ = std::fs::remove_file(&self.path);
    }
}

/// A decoded stack, whole or in bands.
#[derive(Debug)]
pub enum Source {
    Memory(ImageStack),
    Banded(BandStore),
    /// Read straight from the frames, a band at a time ([`crate::rows`]).
    Streamed(crate::rows::Streams),
}

impl Source {
    #[must_use]
    pub fn info(&self) -> ImageInfo {
        match self {
            Self::Memory(s) => ImageInfo {
                width: s.width(),
                height: s.height(),
                channels: s.channels(),
                depth: s.depth(),
            },
            Self::Banded(b) => b.plan.info,
            Self::Streamed(s) => s.plan().info,
        }
    }

    /// Images, one per light.
    #[must_use]
    pub fn len(&self) -> usize {
        match self {
            Self::Memory(s) => s.len(),
            Self::Banded(b) => b.len(),
            Self::Streamed(s) => s.len(),
        }
    }

    #[must_use]
    pub fn is_empty(&self) -> bool {
        self.len() == 0
    }

    /// Bytes of all samples.
    #[must_use]
    pub fn stack_bytes(&self) -> u64 {
        match self {
            Self::Memory(s) => s.size_bytes() as u64,
            Self::Banded(b) => b.plan.total_bytes() / b.plan.count.max(1) as u64 * b.len() as u64,
            Self::Streamed(s) => s.plan().total_bytes(),
        }
    }

    /// Number of bands (1 in memory).
    #[must_use]
    pub fn band_count(&self) -> usize {
        match self {
            Self::Memory(_) => 1,
            Self::Banded(b) => b.plan.band_count(),
            Self::Streamed(s) => s.plan().band_count(),
        }
    }

    /// Runs `f(rows_held, stack_of_those_rows)` over every band in order,
    /// as [`Source::for_each_band`], where only the whole-image rows
    /// `wanted` (ascending) are needed: a band store reads only those, the
    /// other sources hand over whole bands. `rows_held` lists the rows of
    /// the stack `f` gets, in its row order.
    pub fn for_each_band_rows<E: From<BandError> + Send>(
        &self,
        wanted: &[usize],
        mut f: impl FnMut(&[usize], &ImageStack) -> Result<(), E> + Send,
    ) -> Result<(), E> {
        let Self::Banded(store) = self else {
            return self.for_each_band(|_, rows, band| {
                let held: Vec<usize> = rows.collect();
                f(&held, band)
            });
        };
        let keep = |b: usize| -> Vec<usize> {
            let rows = store.plan.rows(b);
            wanted
                .iter()
                .copied()
                .filter(|y| rows.contains(y))
                .collect()
        };
        // A band without a wanted row is not read at all.
        let read = |b: usize, spare| {
            let k = keep(b);
            if k.is_empty() {
                return Ok(None);
            }
            store
                .band_rows_into(b, Some(&k), spare)
                .map(|s| Some((k, s)))
        };
        store.prefetched(read, |_, held: &Vec<usize>, band| f(held, band))
    }

    /// Runs `f(band_index, rows, stack_of_those_rows)` over every band in
    /// order, reading the next band while `f` works on this one. A streamed
    /// source may then call `f` again on some bands ([`crate::rows::Streams::for_each_band`]).
    pub fn for_each_band<E: From<BandError> + Send>(
        &self,
        mut f: impl FnMut(usize, Range<usize>, &ImageStack) -> Result<(), E> + Send,
    ) -> Result<(), E> {
        match self {
            Self::Memory(s) => f(0, 0..s.height(), s),
            Self::Streamed(s) => s.for_each_band(f),
            Self::Banded(store) => store.prefetched(
                |b, spare| store.band_rows_into(b, None, spare).map(|s| Some(((), s))),
                |b, (), band| f(b, store.plan.rows(b), band),
            ),
        }
    }
}

/// Decodes `paths` in memory or into a band store, as `layout` says.
pub fn load(
    paths: &[PathBuf],
    layout: Layout,
    scratch_dir: &Path,
    decoding: &Decoding,
    progress: &Progress<'_>,
) -> Result<Source, BandError> {
    match layout {
        Layout::InMemory => Ok(Source::Memory(ImageStack::load_with(
            paths, decoding, progress,
        )?)),
        Layout::Banded(plan) => Ok(Source::Banded(BandStore::build(
            paths,
            plan,
            scratch_dir,
            decoding,
            progress,
        )?)),
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::stack::SampleDepth;
    use image::{ImageBuffer, Rgb};

    fn frames(dir: &Path, n: usize, w: u32, h: u32) -> Vec<PathBuf> {
        (0..n)
            .map(|j| {
                let img = ImageBuffer::from_fn(w, h, |x, y| {
                    Rgb([
                        (x * 7 + j as u32) as u16,
                        (y * 13) as u16,
                        (x * y + j as u32 * 100) as u16,
                    ])
                });
                let p = dir.join(format!("f{j}.png"));
                img.save(&p).unwrap();
                p
            })
            .collect()
    }

    #[test]
    fn bands_hold_the_same_samples_as_the_whole_stack() {
        let dir = tempfile::tempdir().unwrap();
        let paths = frames(dir.path(), 5, 37, 11);
        let whole = ImageStack::load(&paths, &Progress::none()).unwrap();
        let info = stack::probe(&paths[0]).unwrap();
        let plan = BandPlan::new(info, 5, 3);
        assert_eq!(plan.band_count(), 4);
        let source = load(
            &paths,
            Layout::Banded(plan),
            dir.path(),
            &Decoding::as_stored(),
            &Progress::none(),
        )
        .unwrap();
        let mut seen_rows = 0;
        source
            .for_each_band(|_, rows, band| -> Result<(), BandError> {
                assert_eq!(band.saturation_level(), whole.saturation_level());
                for (k, y) in rows.clone().enumerate() {
                    for x in 0..37 {
                        for j in 0..5 {
                            for c in 0..3 {
                                assert_eq!(
                                    band.sample(k * 37 + x, j, c),
                                    whole.sample(y * 37 + x, j, c)
                                );
                            }
                        }
                    }
                }
                seen_rows += rows.len();
                Ok(())
            })
            .unwrap();
        assert_eq!(seen_rows, 11);
        let scratch = match &source {
            Source::Banded(s) => s.scratch_path().to_path_buf(),
            Source::Memory(_) | Source::Streamed(_) => unreachable!(),
        };
        assert!(scratch.exists());
        drop(source);
        assert!(
            !scratch.exists(),
            "the scratch store is removed with the store"
        );
    }

    #[test]
    fn a_sparse_read_holds_exactly_the_wanted_rows_of_every_band() {
        let dir = tempfile::tempdir().unwrap();
        let paths = frames(dir.path(), 5, 37, 11);
        let whole = ImageStack::load(&paths, &Progress::none()).unwrap();
        let info = stack::probe(&paths[0]).unwrap();
        let banded = load(
            &paths,
            Layout::Banded(BandPlan::new(info, 5, 3)),
            dir.path(),
            &Decoding::as_stored(),
            &Progress::none(),
        )
        .unwrap();
        // Bands of 3 rows: band 0 holds 1 and 2, band 1 (rows 3..6) 3 and
        // 5, band 2 none (not read at all), band 3 the next-to-last row.
        let wanted = [1usize, 2, 3, 5, 10];
        for source in [banded, Source::Memory(whole.clone())] {
            let mut seen = Vec::new();
            source
                .for_each_band_rows(&wanted, |held, band| -> Result<(), BandError> {
                    assert_eq!(band.height(), held.len());
                    for (k, &y) in held.iter().enumerate() {
                        for x in 0..37 {
                            for j in 0..5 {
                                for c in 0..3 {
                                    assert_eq!(
                                        band.sample(k * 37 + x, j, c),
                                        whole.sample(y * 37 + x, j, c)
                                    );
                                }
                            }
                        }
                    }
                    seen.extend_from_slice(held);
                    Ok(())
                })
                .unwrap();
            match source {
                // Only the wanted rows were read.
                Source::Banded(_) => assert_eq!(seen, wanted),
                // Other sources hand over every row, in order.
                _ => assert_eq!(seen, (0..11).collect::<Vec<_>>()),
            }
        }
    }

    #[test]
    fn a_store_filled_frame_by_frame_selects_the_frames_of_a_light_file() {
        let dir = tempfile::tempdir().unwrap();
        let paths = frames(dir.path(), 6, 20, 9);
        let info = stack::probe(&paths[0]).unwrap();
        // Slots are LED numbers; frames arrive out of order, LED 2 never does.
        let writer = BandWriter::create(BandPlan::new(info, 8, 4), dir.path()).unwrap();
        for (led, p) in [
            (5, &paths[5]),
            (0, &paths[0]),
            (3, &paths[3]),
            (1, &paths[1]),
        ] {
            writer.put_file(led, p).unwrap();
        }
        assert!(writer.has(3) && !writer.has(2));
        let store = writer.finish().unwrap();
        let wanted = vec![
            paths[0].clone(),
            paths[1].clone(),
            paths[3].clone(),
            paths[5].clone(),
        ];
        assert_eq!(store.slots_of(&[paths[2].clone()]), None, "never put");
        let slots = store.slots_of(&wanted).unwrap();
        assert_eq!(slots, vec![0, 1, 3, 5]);
        let store = store.select(&slots).unwrap();
        let whole = ImageStack::load(&wanted, &Progress::none()).unwrap();
        let source = Source::Banded(store);
        assert_eq!(source.len(), 4);
        source
            .for_each_band(|_, rows, band| -> Result<(), BandError> {
                assert_eq!(band.saturation_level(), whole.saturation_level());
                for (k, y) in rows.enumerate() {
                    for x in 0..20 {
                        for j in 0..4 {
                            assert_eq!(
                                band.sample(k * 20 + x, j, 1),
                                whole.sample(y * 20 + x, j, 1)
                            );
                        }
                    }
                }
                Ok(())
            })
            .unwrap();
    }

    #[test]
    fn a_mismatched_frame_is_named_and_no_scratch_is_left() {
        let dir = tempfile::tempdir().unwrap();
        let mut paths = frames(dir.path(), 3, 8, 8);
        let odd = dir.path().join("odd.png");
        ImageBuffer::from_pixel(8, 9, Rgb([1u16, 2, 3]))
            .save(&odd)
            .unwrap();
        paths.push(odd);
        let info = stack::probe(&paths[0]).unwrap();
        let e = load(
            &paths,
            Layout::Banded(BandPlan::new(info, 4, 2)),
            dir.path(),
            &Decoding::as_stored(),
            &Progress::none(),
        )
        .unwrap_err()
        .to_string();
        assert!(e.contains("odd.png") && e.contains("8x9"), "{e}");
        let left: Vec<_> = std::fs::read_dir(dir.path())
            .unwrap()
            .filter_map(Result::ok)
            .filter(|e| e.file_name().to_string_lossy().starts_with(SCRATCH_PREFIX))
            .collect();
        assert!(left.is_empty(), "{left:?}");
    }

    #[test]
    fn stale_scratch_of_a_dead_process_is_removed() {
        let dir = tempfile::tempdir().unwrap();
        // PIDs wrap far below this.
        let stale = dir
            .path()
            .join(format!("{SCRATCH_PREFIX}4000000000-0.bands"));
        std::fs::write(&stale, b"x").unwrap();
        let mine = dir
            .path()
            .join(format!("{SCRATCH_PREFIX}{}-99.bands", std::process::id()));
        std::fs::write(&mine, b"x").unwrap();
        remove_stale(dir.path());
        assert!(!stale.exists() && mine.exists());
    }

    #[test]
    fn the_plan_keeps_small_stacks_in_memory_and_refuses_tiny_budgets() {
        let info = ImageInfo {
            width: 1600,
            height: 1200,
            channels: 3,
            depth: SampleDepth::U8,
        };
        let big = Budget {
            limit_bytes: 64 << 30,
            per_pixel_bytes: 48,
            force_bands: false,
        };
        assert_eq!(plan(&info, 256, &big, 2).unwrap(), Layout::InMemory);
        let small = Budget {
            limit_bytes: 600 << 20,
            ..big
        };
        let Layout::Banded(p) = plan(&info, 256, &small, 2).unwrap() else {
            panic!("a 1.4 GiB stack in 600 MiB must be banded");
        };
        assert!(p.band_bytes(0) <= BAND_TARGET_BYTES, "{p:?}");
        let tiny = Budget {
            limit_bytes: 1 << 20,
            ..big
        };
        let e = plan(&info, 256, &tiny, 2).unwrap_err().to_string();
        assert!(e.contains("is too small for these 256 images"), "{e}");
    }
}
