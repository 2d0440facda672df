//! The C ABI, and every line of unsafe code of the plugin system.
//!
//! A plugin library exports one symbol, [`ENTRY_SYMBOL`], a function that
//! returns a pointer to a static [`LibraryDecl`]. Its first two fields, the
//! ABI version and the struct's size, are read and checked before anything
//! else is touched. Then the host calls `init` once, and reaches each
//! plugin through the function pointers of its [`PluginDecl`].
//!
//! Rules both sides keep:
//! - Nothing unwinds across the boundary: every trampoline on the plugin
//!   side runs the author's code under `catch_unwind` and returns
//!   [`Status::Panicked`] instead.
//! - Memory is freed by whoever allocated it. The host allocates the output
//!   arrays and hands the plugin mutable views; text the plugin produces
//!   (errors, JSON results) is copied by the host inside a callback.
//! - Rich data crosses as versioned JSON strings.
//! - Libraries are never unloaded, so `'static` data of a plugin (its ids,
//!   its declarations) stays valid for the life of the process.

#![allow(unsafe_code)]

use std::ffi::c_void;
use std::panic::{catch_unwind, AssertUnwindSafe};
use std::path::Path;
use std::sync::OnceLock;

use crate::{
    Context, FilterRequest, FitRequest, Kind, PluginError, Registered, Samples, SolveBuffers,
    SolveRequest, StackRef,
};

/// The exported entry point's name.
pub const ENTRY_SYMBOL: &str = "wedgelight_plugin_entry";

/// Status of every call across the boundary.
#[repr(i32)]
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Status {
    Ok = 0,
    Failed = 1,
    Cancelled = 2,
    Panicked = 3,
    /// The host passed something this plugin cannot use.
    BadInput = 4,
}

impl Status {
    fn from_raw(v: i32) -> Self {
        match v {
            0 => Self::Ok,
            2 => Self::Cancelled,
            3 => Self::Panicked,
            4 => Self::BadInput,
            _ => Self::Failed,
        }
    }
}

/// A borrowed UTF-8 string.
#[repr(C)]
#[derive(Debug, Clone, Copy)]
pub struct Str {
    pub ptr: *const u8,
    pub len: usize,
}

impl Str {
    fn new(s: &str) -> Self {
        Self {
            ptr: s.as_ptr(),
            len: s.len(),
        }
    }

    /// The text; invalid UTF-8 or a null pointer reads as `None`.
    fn read<'a>(self) -> Option<&'a str> {
        if self.ptr.is_null() {
            return (self.len == 0).then_some("");
        }
        // SAFETY: both sides build `Str` from a live `&str` (or a static one)
        // that outlives the call reading it.
        let bytes = unsafe { std::slice::from_raw_parts(self.ptr, self.len) };
        std::str::from_utf8(bytes).ok()
    }
}

/// Callbacks from the plugin to the host, valid for one call.
#[repr(C)]
#[derive(Debug)]
pub struct HostCall {
    pub ctx: *mut c_void,
    pub progress: extern "C" fn(ctx: *mut c_void, stage: Str, done: u64, total: u64),
    pub cancelled: extern "C" fn(ctx: *mut c_void) -> u8,
    /// Copies an error message into the host.
    pub set_error: extern "C" fn(ctx: *mut c_void, message: Str),
    /// Copies a JSON result into the host.
    pub set_result: extern "C" fn(ctx: *mut c_void, json: Str),
}

/// Tiled image stack, as `processing` lays it out.
#[repr(C)]
#[derive(Debug)]
pub struct StackDesc {
    pub width: u64,
    pub height: u64,
    pub channels: u32,
    pub lights: u32,
    /// 8, 16 or 32 (float).
    pub bits: u32,
    pub tile_pixels: u32,
    pub data: *const c_void,
    /// In samples.
    pub len: u64,
    pub saturation_level: f32,
}

#[repr(C)]
#[derive(Debug)]
pub struct SolveInput {
    pub stack: StackDesc,
    /// `3 * lights` floats.
    pub directions: *const f32,
    /// One byte per pixel, non-zero = solve; null = every pixel.
    pub mask: *const u8,
    /// Calibration JSON; empty for none.
    pub calibration_json: Str,
    pub options_json: Str,
}

/// Host-allocated outputs of a solve, one entry per pixel.
#[repr(C)]
#[derive(Debug)]
pub struct SolveOutput {
    pub pixels: u64,
    pub normals: *mut f32,
    pub albedo: *mut f32,
    pub inliers: *mut u16,
    pub residual: *mut f32,
}

#[repr(C)]
#[derive(Debug)]
pub struct FitInput {
    pub stack: StackDesc,
    pub directions: *const f32,
    pub options_json: Str,
}

/// Host-allocated outputs of a PTM fit.
#[repr(C)]
#[derive(Debug)]
pub struct FitOutput {
    /// Floats available at `coefficients` (6 per pixel for LRGB, 18 for RGB).
    pub coefficients_len: u64,
    pub coefficients: *mut f32,
    /// 3 per pixel (LRGB colour); may be null for RGB fits.
    pub rgb_len: u64,
    pub rgb: *mut f32,
}

#[repr(C)]
#[derive(Debug)]
pub struct FilterInput {
    pub width: u64,
    pub height: u64,
    /// `3 * pixels` floats each; NaN normals mark undefined pixels.
    pub normals: *const f32,
    pub albedo: *const f32,
    pub params_json: Str,
}

#[repr(C)]
#[derive(Debug)]
pub struct FilterOutput {
    /// `3 * pixels` floats, linear RGB.
    pub rgb: *mut f32,
    pub len: u64,
}

pub type SolveFn = extern "C" fn(u32, *const HostCall, *const SolveInput, *mut SolveOutput) -> i32;
pub type FitFn = extern "C" fn(u32, *const HostCall, *const FitInput, *mut FitOutput) -> i32;
pub type FilterFn =
    extern "C" fn(u32, *const HostCall, *const FilterInput, *mut FilterOutput) -> i32;
pub type StoreFn = extern "C" fn(u32, *const HostCall, Str) -> i32;
pub type InitFn = extern "C" fn(*const HostCall) -> i32;

/// One plugin of a library.
#[repr(C)]
#[derive(Debug)]
pub struct PluginDecl {
    pub struct_size: u32,
    /// [`Kind`] as a number.
    pub kind: u32,
    pub id: Str,
    pub version: Str,
    pub description: Str,
    pub solve: Option<SolveFn>,
    pub fit: Option<FitFn>,
    pub filter: Option<FilterFn>,
    pub store: Option<StoreFn>,
}

/// What [`ENTRY_SYMBOL`] returns. The first two fields never move.
#[repr(C)]
#[derive(Debug)]
pub struct LibraryDecl {
    pub abi_version: u32,
    pub struct_size: u32,
    pub init: InitFn,
    pub plugin_count: u32,
    pub plugins: *const PluginDecl,
}

pub type EntryFn = extern "C" fn() -> *const LibraryDecl;

// ------------------------------------------------------------ plugin side

/// The registry of this library, set by the export macro's entry function.
static REGISTRY: OnceLock<Registry> = OnceLock::new();

#[derive(Debug)]
struct Registry {
    plugins: &'static [Registered],
    init: Option<fn() -> Result<(), String>>,
    decl: LibraryDecl,
    decls: Vec<PluginDecl>,
}

// SAFETY: the raw pointers inside point at data owned by the registry
// itself or at 'static strings; nothing mutates them after construction.
unsafe impl Send for Registry {}
unsafe impl Sync for Registry {}

/// Plugin side: builds (once) the declaration the entry point returns.
/// Called by [`crate::export_plugins!`]; not meant to be called by hand.
#[doc(hidden)]
pub fn library_decl(
    abi_version: u32,
    plugins: fn() -> Vec<Registered>,
    init: Option<fn() -> Result<(), String>>,
) -> *const LibraryDecl {
    let reg = REGISTRY.get_or_init(|| {
        // Panics stay inside the plugin, and quietly: the host reports them.
        std::panic::set_hook(Box::new(|_| {}));
        let list: &'static [Registered] =
            Box::leak(catch_unwind(plugins).unwrap_or_default().into_boxed_slice());
        let decls: Vec<PluginDecl> = list
            .iter()
            .map(|r| PluginDecl {
                struct_size: std::mem::size_of::<PluginDecl>() as u32,
                kind: r.kind() as u32,
                id: Str::new(r.id()),
                version: Str::new(r.version()),
                description: Str::new(r.description()),
                solve: matches!(r, Registered::Solver { .. })
                    .then_some(solve_trampoline as SolveFn),
                fit: matches!(r, Registered::PtmFitter { .. }).then_some(fit_trampoline as FitFn),
                filter: matches!(r, Registered::Filter { .. })
                    .then_some(filter_trampoline as FilterFn),
                store: matches!(r, Registered::AnnotationStore { .. })
                    .then_some(store_trampoline as StoreFn),
            })
            .collect();
        let mut reg = Registry {
            plugins: list,
            init,
            decl: LibraryDecl {
                abi_version,
                struct_size: std::mem::size_of::<LibraryDecl>() as u32,
                init: init_trampoline,
                plugin_count: 0,
                plugins: std::ptr::null(),
            },
            decls,
        };
        reg.decl.plugin_count = reg.decls.len() as u32;
        reg.decl.plugins = reg.decls.as_ptr();
        reg
    });
    std::ptr::addr_of!(reg.decl)
}

/// The plugin side's view of the host callbacks.
#[derive(Debug)]
pub(crate) struct PluginCtx<'a> {
    host: &'a HostCall,
}

// SAFETY: the host's progress and cancel callbacks are `Sync` closures
// (see `call`), so the plugin may call them from any of its threads; the
// error and result callbacks are only called by `guarded`, on the calling
// thread, after the author's code has returned.
unsafe impl Send for PluginCtx<'_> {}
unsafe impl Sync for PluginCtx<'_> {}

impl PluginCtx<'_> {
    pub(crate) fn progress(&self, stage: &str, done: u64, total: u64) {
        (self.host.progress)(self.host.ctx, Str::new(stage), done, total);
    }
    pub(crate) fn cancelled(&self) -> bool {
        (self.host.cancelled)(self.host.ctx) != 0
    }
    fn error(&self, message: &str) {
        (self.host.set_error)(self.host.ctx, Str::new(message));
    }
    fn result(&self, json: &str) {
        (self.host.set_result)(self.host.ctx, Str::new(json));
    }
}

/// Runs `f` with the host's callbacks; turns errors and panics into a status.
fn guarded(
    host: *const HostCall,
    f: impl FnOnce(&Context<'_>) -> Result<String, PluginError>,
) -> i32 {
    if host.is_null() {
        return Status::BadInput as i32;
    }
    // SAFETY: the host passes a `HostCall` that lives for the whole call.
    let host = unsafe { &*host };
    let ctx = PluginCtx { host };
    let context = Context { inner: &ctx };
    match catch_unwind(AssertUnwindSafe(|| f(&context))) {
        Ok(Ok(json)) => {
            ctx.result(&json);
            Status::Ok as i32
        }
        Ok(Err(e)) => {
            ctx.error(&e.message);
            e.status as i32
        }
        Err(payload) => {
            let what = payload
                .downcast_ref::<&str>()
                .map(|s| (*s).to_owned())
                .or_else(|| payload.downcast_ref::<String>().cloned())
                .unwrap_or_else(|| "unknown panic".to_owned());
            ctx.error(&format!("the plugin crashed (a Rust panic: {what})"));
            Status::Panicked as i32
        }
    }
}

fn registered(index: u32) -> Result<&'static Registered, PluginError> {
    REGISTRY
        .get()
        .and_then(|r| r.plugins.get(index as usize))
        .ok_or_else(|| PluginError::bad_input(format!("no plugin number {index} in this library")))
}

extern "C" fn init_trampoline(host: *const HostCall) -> i32 {
    guarded(host, |_| {
        if let Some(init) = REGISTRY.get().and_then(|r| r.init) {
            init().map_err(PluginError::failed)?;
        }
        Ok(String::new())
    })
}

/// Reads a stack description into safe borrowed samples.
fn read_stack<'a>(d: &'a StackDesc) -> Result<StackRef<'a>, PluginError> {
    let bad = |m: &str| PluginError::bad_input(format!("the stack description is invalid: {m}"));
    let pixels = d
        .width
        .checked_mul(d.height)
        .ok_or_else(|| bad("size overflows"))?;
    let tile = u64::from(d.tile_pixels.max(1));
    let expected = pixels
        .div_ceil(tile)
        .checked_mul(tile * u64::from(d.lights) * u64::from(d.channels))
        .ok_or_else(|| bad("size overflows"))?;
    if d.len != expected || d.data.is_null() {
        return Err(bad("its length does not match its size"));
    }
    let len = usize::try_from(d.len).map_err(|_| bad("too large"))?;
    // SAFETY: the host built the description from a live slice of `len`
    // samples of the declared type, borrowed for the whole call.
    let samples = unsafe {
        match d.bits {
            8 => Samples::U8(std::slice::from_raw_parts(d.data.cast::<u8>(), len)),
            16 => Samples::U16(std::slice::from_raw_parts(d.data.cast::<u16>(), len)),
            32 => Samples::F32(std::slice::from_raw_parts(d.data.cast::<f32>(), len)),
            _ => return Err(bad("the sample depth is not 8, 16 or 32 bits")),
        }
    };
    Ok(StackRef {
        width: d.width as usize,
        height: d.height as usize,
        channels: d.channels as usize,
        lights: d.lights as usize,
        tile_pixels: d.tile_pixels as usize,
        samples,
        saturation_level: d.saturation_level,
    })
}

/// A host slice of `len` items at `ptr`, or an empty one for a null pointer.
///
/// SAFETY (of callers): `ptr` is null or valid for `len` reads for the call.
unsafe fn slice<'a, T>(ptr: *const T, len: usize) -> &'a [T] {
    if ptr.is_null() || len == 0 {
        &[]
    } else {
        // SAFETY: see the function's contract.
        unsafe { std::slice::from_raw_parts(ptr, len) }
    }
}

/// SAFETY (of callers): `ptr` is null or valid for `len` writes for the call.
unsafe fn slice_mut<'a, T>(ptr: *mut T, len: usize) -> &'a mut [T] {
    if ptr.is_null() || len == 0 {
        &mut []
    } else {
        // SAFETY: see the function's contract.
        unsafe { std::slice::from_raw_parts_mut(ptr, len) }
    }
}

extern "C" fn solve_trampoline(
    index: u32,
    host: *const HostCall,
    input: *const SolveInput,
    output: *mut SolveOutput,
) -> i32 {
    guarded(host, |ctx| {
        let Registered::Solver { plugin, .. } = registered(index)? else {
            return Err(PluginError::bad_input("this plugin is not a solver"));
        };
        if input.is_null() || output.is_null() {
            return Err(PluginError::bad_input("null input or output"));
        }
        // SAFETY: the host passes live structs for the whole call.
        let (input, output) = unsafe { (&*input, &mut *output) };
        let stack = read_stack(&input.stack)?;
        let pixels = stack.width * stack.height;
        if output.pixels as usize != pixels {
            return Err(PluginError::bad_input(
                "the output buffers do not match the stack",
            ));
        }
        // SAFETY: the host sized every array for `pixels` (checked above)
        // and the lights; they live for the whole call.
        let request = unsafe {
            SolveRequest {
                stack,
                directions: slice(input.directions, 3 * stack.lights),
                mask: (!input.mask.is_null()).then(|| slice(input.mask, pixels)),
                calibration_json: input.calibration_json.read().filter(|s| !s.is_empty()),
                options_json: input.options_json.read().unwrap_or(""),
            }
        };
        // SAFETY: as above, for the host's output arrays.
        let mut buffers = unsafe {
            SolveBuffers {
                normals: slice_mut(output.normals, 3 * pixels),
                albedo: slice_mut(output.albedo, 3 * pixels),
                inliers: slice_mut(output.inliers, pixels),
                residual: slice_mut(output.residual, pixels),
            }
        };
        if buffers.normals.len() != 3 * pixels
            || buffers.albedo.len() != 3 * pixels
            || buffers.inliers.len() != pixels
            || buffers.residual.len() != pixels
        {
            return Err(PluginError::bad_input("an output buffer is missing"));
        }
        plugin.solve(&request, ctx, &mut buffers)
    })
}

extern "C" fn fit_trampoline(
    index: u32,
    host: *const HostCall,
    input: *const FitInput,
    output: *mut FitOutput,
) -> i32 {
    guarded(host, |ctx| {
        let Registered::PtmFitter { plugin, .. } = registered(index)? else {
            return Err(PluginError::bad_input("this plugin is not a PTM fitter"));
        };
        if input.is_null() || output.is_null() {
            return Err(PluginError::bad_input("null input or output"));
        }
        // SAFETY: the host passes live structs for the whole call.
        let (input, output) = unsafe { (&*input, &mut *output) };
        let stack = read_stack(&input.stack)?;
        // SAFETY: the host sized the arrays as declared; they live for the call.
        let (request, coefficients, rgb) = unsafe {
            (
                FitRequest {
                    stack,
                    directions: slice(input.directions, 3 * stack.lights),
                    options_json: input.options_json.read().unwrap_or(""),
                },
                slice_mut(output.coefficients, output.coefficients_len as usize),
                slice_mut(output.rgb, output.rgb_len as usize),
            )
        };
        plugin.fit(&request, ctx, coefficients, rgb)
    })
}

extern "C" fn filter_trampoline(
    index: u32,
    host: *const HostCall,
    input: *const FilterInput,
    output: *mut FilterOutput,
) -> i32 {
    guarded(host, |ctx| {
        let Registered::Filter { plugin, .. } = registered(index)? else {
            return Err(PluginError::bad_input("this plugin is not a filter"));
        };
        if input.is_null() || output.is_null() {
            return Err(PluginError::bad_input("null input or output"));
        }
        // SAFETY: the host passes live structs for the whole call.
        let (input, output) = unsafe { (&*input, &mut *output) };
        let pixels = (input.width as usize)
            .checked_mul(input.height as usize)
            .ok_or_else(|| PluginError::bad_input("the image size overflows"))?;
        if output.len as usize != 3 * pixels {
            return Err(PluginError::bad_input(
                "the output buffer does not match the image",
            ));
        }
        // SAFETY: the host sized the arrays for `pixels`; they live for the call.
        let (request, rgb) = unsafe {
            (
                FilterRequest {
                    width: input.width as usize,
                    height: input.height as usize,
                    normals: slice(input.normals, 3 * pixels),
                    albedo: slice(input.albedo, 3 * pixels),
                    params_json: input.params_json.read().unwrap_or(""),
                },
                slice_mut(output.rgb, 3 * pixels),
            )
        };
        if request.normals.len() != 3 * pixels || request.albedo.len() != 3 * pixels {
            return Err(PluginError::bad_input("an input map is missing"));
        }
        plugin.apply(&request, ctx, rgb)
    })
}

extern "C" fn store_trampoline(index: u32, host: *const HostCall, request: Str) -> i32 {
    guarded(host, |ctx| {
        let Registered::AnnotationStore { plugin, .. } = registered(index)? else {
            return Err(PluginError::bad_input(
                "this plugin is not an annotation store",
            ));
        };
        let request = request
            .read()
            .ok_or_else(|| PluginError::bad_input("the request is not UTF-8"))?;
        plugin.handle(request, ctx)
    })
}

// -------------------------------------------------------------- host side

/// Progress callback of the host: `(stage, done, total)`, from any thread.
pub type ProgressFn<'a> = &'a (dyn Fn(&str, u64, u64) + Sync + 'a);
/// Cancel query of the host, from any thread.
pub type CancelFn<'a> = &'a (dyn Fn() -> bool + Sync + 'a);

/// What the host keeps of a call: the plugin's words, copied.
struct CallState<'a> {
    progress: Option<ProgressFn<'a>>,
    cancelled: Option<CancelFn<'a>>,
    error: Option<String>,
    result: Option<String>,
}

extern "C" fn host_progress(ctx: *mut c_void, stage: Str, done: u64, total: u64) {
    // SAFETY: `ctx` is the `CallState` of the call in progress.
    let state = unsafe { &*(ctx as *const CallState<'_>) };
    if let (Some(cb), Some(stage)) = (state.progress, stage.read()) {
        let _ = catch_unwind(AssertUnwindSafe(|| cb(stage, done, total)));
    }
}

extern "C" fn host_cancelled(ctx: *mut c_void) -> u8 {
    // SAFETY: as above.
    let state = unsafe { &*(ctx as *const CallState<'_>) };
    state
        .cancelled
        .map(|c| catch_unwind(AssertUnwindSafe(c)).unwrap_or(false))
        .map_or(0, u8::from)
}

extern "C" fn host_set_error(ctx: *mut c_void, message: Str) {
    // SAFETY: as above; the plugin does not call back concurrently with the
    // end of the call, and errors are set from the calling thread.
    let state = unsafe { &mut *(ctx.cast::<CallState<'_>>()) };
    state.error = Some(
        message
            .read()
            .unwrap_or("(an error message that is not UTF-8)")
            .to_owned(),
    );
}

extern "C" fn host_set_result(ctx: *mut c_void, json: Str) {
    // SAFETY: as above.
    let state = unsafe { &mut *(ctx.cast::<CallState<'_>>()) };
    state.result = Some(json.read().unwrap_or("").to_owned());
}

/// Why a call into a plugin did not succeed.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct CallError {
    pub status: Status,
    pub message: String,
}

/// Runs `f` with a fresh `HostCall` whose callbacks reach `progress` and
/// `cancelled`; returns what `f` returned and what the plugin said through it.
fn with_host<'a, R>(
    progress: Option<ProgressFn<'a>>,
    cancelled: Option<CancelFn<'a>>,
    f: impl FnOnce(&HostCall) -> R,
) -> (R, CallState<'a>) {
    let mut state = CallState {
        progress,
        cancelled,
        error: None,
        result: None,
    };
    let host = HostCall {
        ctx: std::ptr::addr_of_mut!(state).cast::<c_void>(),
        progress: host_progress,
        cancelled: host_cancelled,
        set_error: host_set_error,
        set_result: host_set_result,
    };
    let r = f(&host);
    (r, state)
}

/// Runs one call with a fresh `HostCall`; returns the plugin's JSON result.
fn call(
    progress: Option<ProgressFn<'_>>,
    cancelled: Option<CancelFn<'_>>,
    f: impl FnOnce(*const HostCall) -> i32,
) -> Result<String, CallError> {
    let (raw, state) = with_host(progress, cancelled, |host| f(host));
    let status = Status::from_raw(raw);
    if status == Status::Ok {
        Ok(state.result.unwrap_or_default())
    } else {
        Err(CallError {
            status,
            message: state
                .error
                .unwrap_or_else(|| format!("the plugin failed ({status:?}) without a message")),
        })
    }
}

/// Runs `f` with a [`Context`] whose progress and cancel reach these
/// callbacks, as a call from the host would: a plugin's trait can be driven
/// in this process without loading its library (a plugin crate's own unit
/// tests do this). What `f` returns is returned as is.
pub fn in_process<R>(
    progress: Option<ProgressFn<'_>>,
    cancelled: Option<CancelFn<'_>>,
    f: impl FnOnce(&Context<'_>) -> R,
) -> R {
    with_host(progress, cancelled, |host| {
        let ctx = PluginCtx { host };
        f(&Context { inner: &ctx })
    })
    .0
}

/// A library the host opened: the handle, kept by the host's registry for
/// the life of the process (never unloaded, so its declarations and code
/// stay valid), and what reading it gave.
#[derive(Debug)]
pub(crate) struct OpenedLibrary {
    /// Held, never dropped: dropping it would unload the code that every
    /// `DeclaredPlugin` of this library points into.
    _library: libloading::Library,
    /// The plugins it declares (each, or why it is refused), or why the
    /// whole library is refused.
    pub(crate) outcome: Result<Vec<Result<DeclaredPlugin, String>>, String>,
}

/// A plugin declaration as the host reads it.
#[derive(Debug, Clone)]
pub(crate) struct DeclaredPlugin {
    pub kind: Kind,
    pub id: String,
    pub version: String,
    pub description: String,
    pub index: u32,
    pub solve: Option<SolveFn>,
    pub fit: Option<FitFn>,
    pub filter: Option<FilterFn>,
    pub store: Option<StoreFn>,
}

/// Opens `path` (`Err`: it is no loadable library, and nothing stayed
/// loaded); then finds the entry, checks the ABI version and size, runs
/// `init`, and reads the declarations. Every refusal is one sentence. Called
/// once per library and process by the host's registry, so `init` runs once.
pub(crate) fn open_library(path: &Path) -> Result<OpenedLibrary, String> {
    // SAFETY: loading a library runs its initialisers; a plugin is trusted
    // code by installation, and this is the one place that loads it.
    let library = unsafe { libloading::Library::new(path) }
        .map_err(|e| format!("it is not a loadable library ({e})"))?;
    let outcome = read_library(&library);
    Ok(OpenedLibrary {
        _library: library,
        outcome,
    })
}

/// The entry, the checks, `init` and the declarations of a loaded library.
/// The returned declarations point into `lib`, which the caller keeps loaded.
fn read_library(lib: &libloading::Library) -> Result<Vec<Result<DeclaredPlugin, String>>, String> {
    // SAFETY: the symbol, if present, has the entry's signature by the ABI's definition.
    let entry: libloading::Symbol<'_, EntryFn> = unsafe { lib.get(ENTRY_SYMBOL.as_bytes()) }
        .map_err(|_| {
            format!("it has no `{ENTRY_SYMBOL}` entry symbol, so it is not a Wedgelight plugin")
        })?;
    let raw = entry();
    if raw.is_null() {
        return Err("its entry returned nothing".into());
    }
    // The version and size first, before reading anything else.
    // SAFETY: every ABI version starts with these two u32 fields.
    let (version, size) = unsafe {
        let head = raw.cast::<u32>();
        (head.read_unaligned(), head.add(1).read_unaligned())
    };
    if version != crate::ABI_VERSION {
        return Err(format!(
            "it was built for plugin ABI version {version}, and this Wedgelight speaks version {}; rebuild it against this wedgelight-plugin-api",
            crate::ABI_VERSION
        ));
    }
    if size as usize != std::mem::size_of::<LibraryDecl>() {
        return Err(format!(
            "its declaration is {size} bytes, not the {} of ABI version {}; rebuild it",
            std::mem::size_of::<LibraryDecl>(),
            crate::ABI_VERSION
        ));
    }
    // SAFETY: version and size match this ABI's `LibraryDecl`, which is
    // static in the library, and the library is never unloaded.
    let decl: &'static LibraryDecl = unsafe { &*raw };
    let init = decl.init;
    call(None, None, |host| init(host)).map_err(|e| match e.status {
        Status::Panicked => format!("its init crashed: {}", e.message),
        _ => format!("its init failed: {}", e.message),
    })?;
    let decls: &'static [PluginDecl] = if decl.plugins.is_null() || decl.plugin_count == 0 {
        &[]
    } else {
        // SAFETY: the library declares `plugin_count` entries at `plugins`, static.
        unsafe { std::slice::from_raw_parts(decl.plugins, decl.plugin_count as usize) }
    };
    let plugins = decls
        .iter()
        .enumerate()
        .map(|(i, d)| {
            if d.struct_size as usize != std::mem::size_of::<PluginDecl>() {
                return Err(format!("plugin {i} has a declaration of the wrong size"));
            }
            let text = |s: Str, what: &str| {
                s.read()
                    .map(str::to_owned)
                    .ok_or_else(|| format!("plugin {i}'s {what} is not UTF-8"))
            };
            let id = text(d.id, "id")?;
            if id.is_empty()
                || !id
                    .chars()
                    .all(|c| c.is_ascii_alphanumeric() || "-_.".contains(c))
            {
                return Err(format!("plugin {i} has an invalid id {id:?}"));
            }
            let kind = Kind::from_raw(d.kind)
                .ok_or_else(|| format!("plugin {id} has an unknown kind {}", d.kind))?;
            let has = match kind {
                Kind::Solver => d.solve.is_some(),
                Kind::PtmFitter => d.fit.is_some(),
                Kind::Filter => d.filter.is_some(),
                Kind::AnnotationStore => d.store.is_some(),
            };
            if !has {
                return Err(format!(
                    "plugin {id} declares itself a {} but has no such function",
                    kind.name()
                ));
            }
            Ok(DeclaredPlugin {
                kind,
                id,
                version: text(d.version, "version")?,
                description: text(d.description, "description")?,
                index: i as u32,
                solve: d.solve,
                fit: d.fit,
                filter: d.filter,
                store: d.store,
            })
        })
        .collect();
    Ok(plugins)
}

fn stack_desc(s: &StackRef<'_>) -> StackDesc {
    let (bits, data, len) = match s.samples {
        Samples::U8(v) => (8, v.as_ptr().cast::<c_void>(), v.len()),
        Samples::U16(v) => (16, v.as_ptr().cast::<c_void>(), v.len()),
        Samples::F32(v) => (32, v.as_ptr().cast::<c_void>(), v.len()),
    };
    StackDesc {
        width: s.width as u64,
        height: s.height as u64,
        channels: s.channels as u32,
        lights: s.lights as u32,
        bits,
        tile_pixels: s.tile_pixels as u32,
        data,
        len: len as u64,
        saturation_level: s.saturation_level,
    }
}

/// Host side: calls a solver.
pub(crate) fn call_solve(
    f: SolveFn,
    index: u32,
    req: &SolveRequest<'_>,
    out: &mut SolveBuffers<'_>,
    progress: Option<ProgressFn<'_>>,
    cancelled: Option<CancelFn<'_>>,
) -> Result<String, CallError> {
    let pixels = req.stack.width * req.stack.height;
    if out.normals.len() != 3 * pixels
        || out.albedo.len() != 3 * pixels
        || out.inliers.len() != pixels
        || out.residual.len() != pixels
        || req.directions.len() != 3 * req.stack.lights
        || req.mask.is_some_and(|m| m.len() != pixels)
    {
        return Err(CallError {
            status: Status::BadInput,
            message: "the buffers do not match the stack".into(),
        });
    }
    let input = SolveInput {
        stack: stack_desc(&req.stack),
        directions: req.directions.as_ptr(),
        mask: req.mask.map_or(std::ptr::null(), <[u8]>::as_ptr),
        calibration_json: Str::new(req.calibration_json.unwrap_or("")),
        options_json: Str::new(req.options_json),
    };
    let mut output = SolveOutput {
        pixels: pixels as u64,
        normals: out.normals.as_mut_ptr(),
        albedo: out.albedo.as_mut_ptr(),
        inliers: out.inliers.as_mut_ptr(),
        residual: out.residual.as_mut_ptr(),
    };
    call(progress, cancelled, |host| {
        f(index, host, &input, &mut output)
    })
}

/// Host side: calls a PTM fitter.
pub(crate) fn call_fit(
    f: FitFn,
    index: u32,
    req: &FitRequest<'_>,
    coefficients: &mut [f32],
    rgb: &mut [f32],
    progress: Option<ProgressFn<'_>>,
) -> Result<String, CallError> {
    let input = FitInput {
        stack: stack_desc(&req.stack),
        directions: req.directions.as_ptr(),
        options_json: Str::new(req.options_json),
    };
    let mut output = FitOutput {
        coefficients_len: coefficients.len() as u64,
        coefficients: coefficients.as_mut_ptr(),
        rgb_len: rgb.len() as u64,
        rgb: rgb.as_mut_ptr(),
    };
    call(progress, None, |host| f(index, host, &input, &mut output))
}

/// Host side: calls a filter.
pub(crate) fn call_filter(
    f: FilterFn,
    index: u32,
    req: &FilterRequest<'_>,
    rgb: &mut [f32],
) -> Result<String, CallError> {
    let pixels = req.width * req.height;
    if req.normals.len() != 3 * pixels || req.albedo.len() != 3 * pixels || rgb.len() != 3 * pixels
    {
        return Err(CallError {
            status: Status::BadInput,
            message: "the maps do not match the image size".into(),
        });
    }
    let input = FilterInput {
        width: req.width as u64,
        height: req.height as u64,
        normals: req.normals.as_ptr(),
        albedo: req.albedo.as_ptr(),
        params_json: Str::new(req.params_json),
    };
    let mut output = FilterOutput {
        rgb: rgb.as_mut_ptr(),
        len: rgb.len() as u64,
    };
    call(None, None, |host| f(index, host, &input, &mut output))
}

/// Host side: sends a request to an annotation store.
pub(crate) fn call_store(f: StoreFn, index: u32, request: &str) -> Result<String, CallError> {
    call(None, None, |host| f(index, host, Str::new(request)))
}

/// Exports a library's plugins. Use it once per plugin crate:
///
/// ```ignore
/// wedgelight_plugin_api::export_plugins! {
///     solver "my-solver", "A better solver" => MySolver,
/// }
/// ```
///
/// Kinds: `solver`, `ptm_fitter`, `filter`, `annotation_store`. An optional
/// first line `init = path::to::fn;` runs once when the host loads the
/// library (`fn() -> Result<(), String>`).
#[macro_export]
macro_rules! export_plugins {
    (@abi $abi:expr; init = $init:path; $($kind:ident $id:literal, $desc:literal => $value:expr),* $(,)?) => {
        #[allow(unsafe_code)]
        #[no_mangle]
        pub extern "C" fn wedgelight_plugin_entry() -> *const $crate::abi::LibraryDecl {
            fn plugins() -> ::std::vec::Vec<$crate::Registered> {
                ::std::vec![$($crate::Registered::$kind($id, env!("CARGO_PKG_VERSION"), $desc, $value)),*]
            }
            $crate::abi::library_decl($abi, plugins, Some($init))
        }
    };
    (@abi $abi:expr; $($kind:ident $id:literal, $desc:literal => $value:expr),* $(,)?) => {
        #[allow(unsafe_code)]
        #[no_mangle]
        pub extern "C" fn wedgelight_plugin_entry() -> *const $crate::abi::LibraryDecl {
            fn plugins() -> ::std::vec::Vec<$crate::Registered> {
                ::std::vec![$($crate::Registered::$kind($id, env!("CARGO_PKG_VERSION"), $desc, $value)),*]
            }
            $crate::abi::library_decl($abi, plugins, None)
        }
    };
    (init = $init:path; $($rest:tt)*) => {
        $crate::export_plugins!(@abi $crate::ABI_VERSION; init = $init; $($rest)*);
    };
    ($($rest:tt)*) => {
        $crate::export_plugins!(@abi $crate::ABI_VERSION; $($rest)*);
    };
}
