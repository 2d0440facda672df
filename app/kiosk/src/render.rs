//! The relit views, rendered on the `wedgelight-relight` thread: the UI
//! posts the latest light setup per view and picks up finished pictures, so
//! a finger dragging a light never waits for a frame.

use std::collections::HashMap;
use std::sync::mpsc::{self, Receiver, SyncSender};
use std::sync::{Arc, Condvar, Mutex, PoisonError};

use wedgelight_processing::relight::{self, LightSetup, Style, StyleOptions};

use super::jobs::Waker;
use super::live::Maps;

/// What one view should show.
#[derive(Debug, Clone)]
pub struct ViewRequest {
    pub maps: Arc<Maps>,
    pub setup: LightSetup,
    pub style: String,
    pub options: StyleOptions,
}

/// A finished view.
#[derive(Debug)]
pub struct Rendered {
    pub slot: usize,
    pub generation: u64,
    pub image: Result<egui::ColorImage, String>,
    pub render_ms: f64,
}

#[derive(Debug, Default)]
struct Pending {
    requests: HashMap<usize, (u64, ViewRequest)>,
    shutdown: bool,
}

/// Handle on the render thread.
#[derive(Debug)]
pub struct Renderer {
    shared: Arc<(Mutex<Pending>, Condvar)>,
    rx: Receiver<Rendered>,
    generation: u64,
}

/// Finished pictures held for the ui; the thread waits for room beyond
/// that (a picture is never dropped: the ui waits for each one it asked for).
const RESULT_QUEUE: usize = 4;

impl Renderer {
    /// The render thread, with nothing to wake (the caller polls).
    pub fn new() -> Result<Self, String> {
        Self::with_waker(Waker::default())
    }

    /// The render thread, waking the ui through `waker` after each picture.
    pub fn with_waker(waker: Waker) -> Result<Self, String> {
        let shared = Arc::new((Mutex::new(Pending::default()), Condvar::new()));
        let (tx, rx) = mpsc::sync_channel(RESULT_QUEUE);
        let s = Arc::clone(&shared);
        std::thread::Builder::new()
            .name("wedgelight-relight".into())
            .spawn(move || worker(&s, &tx, &waker))
            .map_err(|e| format!("the relighting thread cannot start: {e}"))?;
        Ok(Self {
            shared,
            rx,
            generation: 0,
        })
    }

    /// Asks for view `slot`; replaces any request for it not yet started.
    pub fn request(&mut self, slot: usize, request: ViewRequest) -> u64 {
        self.generation += 1;
        let (lock, cv) = &*self.shared;
        lock.lock()
            .unwrap_or_else(PoisonError::into_inner)
            .requests
            .insert(slot, (self.generation, request));
        cv.notify_one();
        self.generation
    }

    /// Views finished since the last call; never waits.
    pub fn poll(&self) -> Vec<Rendered> {
        self.rx.try_iter().collect()
    }

    /// Whether requests are queued or being rendered.
    #[must_use]
    pub fn busy(&self) -> bool {
        !self
            .shared
            .0
            .lock()
            .unwrap_or_else(PoisonError::into_inner)
            .requests
            .is_empty()
    }
}

impl Drop for Renderer {
    fn drop(&mut self) {
        let (lock, cv) = &*self.shared;
        lock.lock().unwrap_or_else(PoisonError::into_inner).shutdown = true;
        cv.notify_one();
    }
}

fn worker(shared: &(Mutex<Pending>, Condvar), tx: &SyncSender<Rendered>, waker: &Waker) {
    let (lock, cv) = shared;
    // A real GPU renders the live view; a software adapter (lavapipe) is
    // slower than the CPU renderer, so then the CPU does.
    let gpu = wedgelight_gpu::GpuRelighter::new()
        .ok()
        .filter(|g| !g.software);
    loop {
        let batch: Vec<(usize, (u64, ViewRequest))> = {
            let mut p = lock.lock().unwrap_or_else(PoisonError::into_inner);
            while p.requests.is_empty() && !p.shutdown {
                p = cv.wait(p).unwrap_or_else(PoisonError::into_inner);
            }
            if p.shutdown {
                return;
            }
            p.requests.drain().collect()
        };
        for (slot, (generation, req)) in batch {
            let t = std::time::Instant::now();
            let image = match &gpu {
                Some(g) => render_view_gpu(g, &req),
                None => render_view(&req),
            };
            let sent = tx.send(Rendered {
                slot,
                generation,
                image,
                render_ms: t.elapsed().as_secs_f64() * 1000.0,
            });
            if sent.is_err() {
                return;
            }
            waker.wake();
        }
    }
}

/// Renders one view to an egui picture.
pub fn render_view(req: &ViewRequest) -> Result<egui::ColorImage, String> {
    let style = Style::parse(&req.style).map_err(|e| e.to_string())?;
    let m = &req.maps;
    let mut rgba = vec![0u8; 4 * m.width * m.height];
    relight::render_rgba8_into(
        wedgelight_processing::maps::MapsRef::new(&m.normals, &m.albedo, m.width, m.height),
        &req.setup,
        &style,
        &req.options,
        &mut rgba,
    )
    .map_err(|e| e.to_string())?;
    Ok(egui::ColorImage::from_rgba_unmultiplied(
        [m.width, m.height],
        &rgba,
    ))
}

/// [`render_view`] on the GPU (the same model; `processing`'s encoding).
pub fn render_view_gpu(
    gpu: &wedgelight_gpu::GpuRelighter,
    req: &ViewRequest,
) -> Result<egui::ColorImage, String> {
    let style = Style::parse(&req.style).map_err(|e| e.to_string())?;
    let m = &req.maps;
    let linear = gpu.render(
        wedgelight_processing::maps::MapsRef::new(&m.normals, &m.albedo, m.width, m.height),
        &req.setup,
        &style,
        &req.options,
    )?;
    let rgba: Vec<u8> = linear
        .iter()
        .flat_map(|c| {
            let [r, g, b] = c.map(wedgelight_processing::maps::srgb8);
            [r, g, b, 255]
        })
        .collect();
    Ok(egui::ColorImage::from_rgba_unmultiplied(
        [m.width, m.height],
        &rgba,
    ))
}
