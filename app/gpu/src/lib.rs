//! The GPU relighting renderer (wgpu, WGSL): the model and parameters of
//! `processing::relight`, for the kiosk's live view, with a headless path
//! that renders to a buffer for tests and export.
//!
//! Styles that need a pixel's neighbours use CPU-prepared inputs: the mean
//! curvature is computed on the CPU once per normal map and uploaded;
//! `unsharp` is not on the GPU (the CPU renderer does it).

use std::future::Future;
use std::sync::Arc;
use std::task::{Context, Poll, Wake, Waker};

use wedgelight_processing::maps::MapsRef;
use wedgelight_processing::relight::{curvature_map, LightSetup, Style, StyleOptions, MAX_LIGHTS};
use wgpu::util::DeviceExt;

const SHADER: &str = include_str!("relight.wgsl");

/// Runs a future to completion on this thread (wgpu's requests resolve
/// promptly on native backends): poll, park until woken, poll again.
fn block_on<F: Future>(fut: F) -> F::Output {
    struct Unpark(std::thread::Thread);
    impl Wake for Unpark {
        fn wake(self: Arc<Self>) {
            self.0.unpark();
        }
    }
    let waker = Waker::from(Arc::new(Unpark(std::thread::current())));
    let mut cx = Context::from_waker(&waker);
    let mut fut = std::pin::pin!(fut);
    loop {
        if let Poll::Ready(v) = fut.as_mut().poll(&mut cx) {
            return v;
        }
        // A spurious wake-up only costs another poll.
        std::thread::park();
    }
}

/// A GPU that can relight.
pub struct GpuRelighter {
    device: wgpu::Device,
    queue: wgpu::Queue,
    pipeline: wgpu::ComputePipeline,
    /// The adapter's name and backend, for messages.
    pub adapter: String,
    /// A software adapter (lavapipe, llvmpipe, WARP): slower than the CPU path.
    pub software: bool,
}

impl std::fmt::Debug for GpuRelighter {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("GpuRelighter")
            .field("adapter", &self.adapter)
            .finish_non_exhaustive()
    }
}

/// Uniforms, laid out as the shader's `Params`.
#[repr(C)]
#[derive(Clone, Copy)]
struct Params {
    // Per light: direction (xyz, w unused) and colour x intensity (rgb, w unused).
    dirs: [[f32; 4]; MAX_LIGHTS],
    colours: [[f32; 4]; MAX_LIGHTS],
    ambient: [f32; 4],
    // width, height, light count, flags
    dims: [u32; 4],
    // exaggeration, roughness, strength, shaded albedo
    a: [f32; 4],
    // curvature scale, enhancement kd, ks, exponent
    b: [f32; 4],
}

const FLAG_UNIFORM: u32 = 1;
const FLAG_SPECULAR: u32 = 2;
const FLAG_CURVATURE: u32 = 4;
const FLAG_NORMALS: u32 = 8;
const FLAG_ENHANCEMENT: u32 = 16;
const FLAG_SHADING: u32 = 32;

fn f32_bytes(v: &[f32]) -> Vec<u8> {
    v.iter().flat_map(|x| x.to_ne_bytes()).collect()
}

fn params_bytes(p: &Params) -> Vec<u8> {
    let mut out = Vec::with_capacity(std::mem::size_of::<Params>());
    for v in p
        .dirs
        .iter()
        .chain(&p.colours)
        .chain(std::iter::once(&p.ambient))
    {
        out.extend(f32_bytes(v));
    }
    out.extend(p.dims.iter().flat_map(|x| x.to_ne_bytes()));
    out.extend(f32_bytes(&p.a));
    out.extend(f32_bytes(&p.b));
    out
}

impl GpuRelighter {
    /// The first adapter the environment offers (a software one, such as
    /// lavapipe, counts); `Err` says why there is none.
    pub fn new() -> Result<Self, String> {
        let instance =
            wgpu::Instance::new(wgpu::InstanceDescriptor::new_without_display_handle_from_env());
        let adapter = block_on(instance.request_adapter(&wgpu::RequestAdapterOptions {
            power_preference: wgpu::PowerPreference::HighPerformance,
            force_fallback_adapter: false,
            compatible_surface: None,
            apply_limit_buckets: false,
        }))
        .map_err(|e| format!("no GPU adapter is available ({e})"))?;
        let info = adapter.get_info();
        if !adapter
            .get_downlevel_capabilities()
            .flags
            .contains(wgpu::DownlevelFlags::COMPUTE_SHADERS)
        {
            return Err(format!("the GPU {} has no compute shaders", info.name));
        }
        let limits = adapter.limits();
        let (device, queue) = block_on(adapter.request_device(&wgpu::DeviceDescriptor {
            label: Some("wedgelight relight"),
            required_limits: limits,
            ..Default::default()
        }))
        .map_err(|e| format!("the GPU {} refused a device ({e})", info.name))?;
        // Errors come back as values, never as a panic of wgpu's default handler.
        device.on_uncaptured_error(Arc::new(|e| eprintln!("wedgelight: GPU error: {e}")));
        let scope = device.push_error_scope(wgpu::ErrorFilter::Validation);
        let module = device.create_shader_module(wgpu::ShaderModuleDescriptor {
            label: Some("relight.wgsl"),
            source: wgpu::ShaderSource::Wgsl(SHADER.into()),
        });
        let pipeline = device.create_compute_pipeline(&wgpu::ComputePipelineDescriptor {
            label: Some("relight"),
            layout: None,
            module: &module,
            entry_point: Some("main"),
            compilation_options: Default::default(),
            cache: None,
        });
        if let Some(e) = block_on(scope.pop()) {
            return Err(format!(
                "the GPU {} cannot build the relighting shader ({e})",
                info.name
            ));
        }
        Ok(Self {
            device,
            queue,
            pipeline,
            adapter: format!("{} ({:?})", info.name, info.backend),
            software: info.device_type == wgpu::DeviceType::Cpu,
        })
    }

    /// Renders the view (linear RGB), as `processing::relight::render` does.
    pub fn render(
        &self,
        maps: MapsRef<'_>,
        setup: &LightSetup,
        style: &Style,
        options: &StyleOptions,
    ) -> Result<Vec<[f32; 3]>, String> {
        let MapsRef {
            width,
            height,
            normals,
            albedo,
        } = maps;
        let pixels = width * height;
        let (p, curvature) = frame_params(maps, setup, style, options)?;
        // Undefined (NaN) pixels go up as zero vectors: shaders may not keep NaN.
        let pack = |m: &[[f32; 3]]| -> Vec<f32> {
            m.iter()
                .flat_map(|v| {
                    if v.iter().all(|c| c.is_finite()) {
                        [v[0], v[1], v[2], 0.0]
                    } else {
                        [0.0; 4]
                    }
                })
                .collect()
        };
        let storage = |label: &str, data: &[u8]| {
            self.device
                .create_buffer_init(&wgpu::util::BufferInitDescriptor {
                    label: Some(label),
                    contents: data,
                    usage: wgpu::BufferUsages::STORAGE,
                })
        };
        let nbuf = storage("normals", &f32_bytes(&pack(normals)));
        let abuf = storage("albedo", &f32_bytes(&pack(albedo)));
        let cbuf = storage("curvature", &f32_bytes(&curvature));
        let ubuf = self
            .device
            .create_buffer_init(&wgpu::util::BufferInitDescriptor {
                label: Some("params"),
                contents: &params_bytes(&p),
                usage: wgpu::BufferUsages::UNIFORM,
            });
        let size = (pixels * 16) as u64;
        let out = self.device.create_buffer(&wgpu::BufferDescriptor {
            label: Some("out"),
            size,
            usage: wgpu::BufferUsages::STORAGE | wgpu::BufferUsages::COPY_SRC,
            mapped_at_creation: false,
        });
        let readback = self.device.create_buffer(&wgpu::BufferDescriptor {
            label: Some("readback"),
            size,
            usage: wgpu::BufferUsages::MAP_READ | wgpu::BufferUsages::COPY_DST,
            mapped_at_creation: false,
        });
        let scope = self.device.push_error_scope(wgpu::ErrorFilter::Validation);
        let layout = self.pipeline.get_bind_group_layout(0);
        let bind = self.device.create_bind_group(&wgpu::BindGroupDescriptor {
            label: Some("relight"),
            layout: &layout,
            entries: &[
                wgpu::BindGroupEntry {
                    binding: 0,
                    resource: ubuf.as_entire_binding(),
                },
                wgpu::BindGroupEntry {
                    binding: 1,
                    resource: nbuf.as_entire_binding(),
                },
                wgpu::BindGroupEntry {
                    binding: 2,
                    resource: abuf.as_entire_binding(),
                },
                wgpu::BindGroupEntry {
                    binding: 3,
                    resource: cbuf.as_entire_binding(),
                },
                wgpu::BindGroupEntry {
                    binding: 4,
                    resource: out.as_entire_binding(),
                },
            ],
        });
        let mut encoder = self
            .device
            .create_command_encoder(&wgpu::CommandEncoderDescriptor {
                label: Some("relight"),
            });
        {
            let mut pass = encoder.begin_compute_pass(&wgpu::ComputePassDescriptor {
                label: Some("relight"),
                timestamp_writes: None,
            });
            pass.set_pipeline(&self.pipeline);
            pass.set_bind_group(0, &bind, &[]);
            pass.dispatch_workgroups((width as u32).div_ceil(16), (height as u32).div_ceil(16), 1);
        }
        encoder.copy_buffer_to_buffer(&out, 0, &readback, 0, size);
        self.queue.submit([encoder.finish()]);
        if let Some(e) = block_on(scope.pop()) {
            return Err(format!("the GPU refused the frame ({e})"));
        }
        let slice = readback.slice(..);
        let (tx, rx) = std::sync::mpsc::channel();
        slice.map_async(wgpu::MapMode::Read, move |r| {
            let _ = tx.send(r);
        });
        self.device
            .poll(wgpu::PollType::wait_indefinitely())
            .map_err(|e| format!("the GPU did not finish ({e})"))?;
        rx.recv()
            .map_err(|_| "the GPU readback was dropped".to_owned())?
            .map_err(|e| format!("the GPU readback failed ({e})"))?;
        let view = slice
            .get_mapped_range()
            .map_err(|e| format!("the GPU readback cannot be read ({e})"))?;
        let floats: Vec<f32> = view
            .chunks_exact(4)
            .map(|b| f32::from_ne_bytes([b[0], b[1], b[2], b[3]]))
            .collect();
        drop(view);
        readback.unmap();
        Ok(floats.chunks_exact(4).map(|c| [c[0], c[1], c[2]]).collect())
    }
}

/// The frame's uniform parameters and, for `curvature`, the mean-curvature
/// map the shader reads (the CPU computes it once per normal map).
fn frame_params(
    maps: MapsRef<'_>,
    setup: &LightSetup,
    style: &Style,
    options: &StyleOptions,
) -> Result<(Params, Vec<f32>), String> {
    let MapsRef {
        width,
        height,
        normals,
        ..
    } = maps;
    if !maps.sizes_match() {
        return Err("the maps do not match the image size".into());
    }
    if setup.lights.len() > MAX_LIGHTS {
        return Err(format!("at most {MAX_LIGHTS} lights"));
    }
    if style.unsharp {
        return Err("unsharp masking runs on the CPU renderer".into());
    }
    let mut p = Params {
        dirs: [[0.0; 4]; MAX_LIGHTS],
        colours: [[0.0; 4]; MAX_LIGHTS],
        ambient: [setup.ambient[0], setup.ambient[1], setup.ambient[2], 0.0],
        dims: [width as u32, height as u32, setup.lights.len() as u32, 0],
        a: [
            style.exaggeration,
            options.roughness,
            options.strength,
            options.shaded_albedo,
        ],
        b: [
            1.0,
            options.enhancement_kd,
            options.enhancement_ks,
            options.enhancement_exponent,
        ],
    };
    for (i, l) in setup.lights.iter().enumerate() {
        let n = (l.direction.iter().map(|v| v * v).sum::<f32>()).sqrt();
        if !(n > 0.0) || !n.is_finite() {
            return Err(format!("light {i} has no direction"));
        }
        p.dirs[i] = [
            l.direction[0] / n,
            l.direction[1] / n,
            l.direction[2] / n,
            0.0,
        ];
        p.colours[i] = [
            l.colour[0] * l.intensity,
            l.colour[1] * l.intensity,
            l.colour[2] * l.intensity,
            0.0,
        ];
    }
    let mut flags = 0;
    if style.uniform_albedo {
        flags |= FLAG_UNIFORM;
    }
    if style.specular {
        flags |= FLAG_SPECULAR;
    }
    if style.normals {
        flags |= FLAG_NORMALS;
    }
    if style.enhancement {
        flags |= FLAG_ENHANCEMENT;
    }
    if style.shading {
        flags |= FLAG_SHADING;
    }
    let curvature = if style.curvature {
        flags |= FLAG_CURVATURE;
        let (h, scale) = curvature_map(normals, width, height, options);
        p.b[0] = scale;
        h
    } else {
        vec![0.0]
    };
    p.dims[3] = flags;
    Ok((p, curvature))
}
