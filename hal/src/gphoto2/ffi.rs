//! libgphoto2 (`libgphoto2.so.6`) opened at run time, and the few owning
//! wrappers the backend uses. Every `unsafe` of the tethered backend is here.
//!
//! The signatures are libgphoto2 2.5's C declarations (as bindgen renders
//! them; enums as their `unsigned int`, so that no value the library returns
//! can be an invalid Rust enum). Ownership follows libgphoto2's: contexts,
//! cameras, lists and files we create are ours (`*_unref`), as is a widget
//! `gp_camera_get_single_config` returns (`gp_widget_free`); strings the
//! library returns stay its own and are copied at once.
//!
//! Nothing here is thread-safe by itself: libgphoto2 allows one call at a
//! time per camera, and the backend makes every call from one worker thread.
#![allow(unsafe_code)]

use std::ffi::{c_char, c_int, c_uint, c_ulong, c_void, CString};
use std::fmt;
use std::ptr;
use std::sync::atomic::{AtomicU64, Ordering};
use std::sync::{Arc, OnceLock};
use std::time::Instant;

use crate::dynlib::{self, dynamic_library, LoadError};

/// `CameraFilePath`: where a capture landed on the camera.
#[repr(C)]
struct CameraFilePath {
    name: [c_char; 128],
    folder: [c_char; 1024],
}

/// `CameraAbilities`, passed by value to `gp_camera_set_abilities`, so its
/// layout must be the header's whole (2504 bytes, 4-aligned); only `model`
/// is read.
#[repr(C)]
struct CameraAbilities {
    model: [c_char; 128],
    status: c_uint,
    port: c_uint,
    speed: [c_int; 64],
    operations: c_uint,
    file_operations: c_uint,
    folder_operations: c_uint,
    usb_vendor: c_int,
    usb_product: c_int,
    usb_class: c_int,
    usb_subclass: c_int,
    usb_protocol: c_int,
    library: [c_char; 1024],
    id: [c_char; 1024],
    device_type: c_uint,
    reserved2: c_int,
    reserved3: c_int,
    reserved4: c_int,
    reserved5: c_int,
    reserved6: c_int,
    reserved7: c_int,
    reserved8: c_int,
}

const _: () = assert!(std::mem::size_of::<CameraAbilities>() == 2504);
const _: () = assert!(std::mem::align_of::<CameraAbilities>() == 4);
const _: () = assert!(std::mem::size_of::<CameraFilePath>() == 1152);

/// `GPContextCancelFunc`.
type CancelFunc = Option<unsafe extern "C" fn(context: *mut c_void, data: *mut c_void) -> c_uint>;

dynamic_library! {
    /// The libgphoto2 functions the backend calls.
    pub(super) struct Gphoto2 in ["libgphoto2.so.6"] {
        fn gp_result_as_string(result: c_int) -> *const c_char;
        fn gp_context_new() -> *mut c_void;
        fn gp_context_unref(context: *mut c_void);
        fn gp_context_set_cancel_func(context: *mut c_void, func: CancelFunc, data: *mut c_void);
        fn gp_list_new(list: *mut *mut c_void) -> c_int;
        fn gp_list_unref(list: *mut c_void) -> c_int;
        fn gp_list_count(list: *mut c_void) -> c_int;
        fn gp_list_get_name(list: *mut c_void, index: c_int, name: *mut *const c_char) -> c_int;
        fn gp_list_get_value(list: *mut c_void, index: c_int, value: *mut *const c_char) -> c_int;
        fn gp_camera_autodetect(list: *mut c_void, context: *mut c_void) -> c_int;
        fn gp_abilities_list_new(list: *mut *mut c_void) -> c_int;
        fn gp_abilities_list_free(list: *mut c_void) -> c_int;
        fn gp_abilities_list_load(list: *mut c_void, context: *mut c_void) -> c_int;
        fn gp_abilities_list_lookup_model(list: *mut c_void, model: *const c_char) -> c_int;
        fn gp_abilities_list_get_abilities(
            list: *mut c_void, index: c_int, abilities: *mut CameraAbilities
        ) -> c_int;
        // libgphoto2_port's, which libgphoto2 links: the loader finds them
        // through its handle.
        fn gp_port_info_list_new(list: *mut *mut c_void) -> c_int;
        fn gp_port_info_list_free(list: *mut c_void) -> c_int;
        fn gp_port_info_list_load(list: *mut c_void) -> c_int;
        fn gp_port_info_list_lookup_path(list: *mut c_void, path: *const c_char) -> c_int;
        fn gp_port_info_list_get_info(list: *mut c_void, n: c_int, info: *mut *mut c_void) -> c_int;
        fn gp_camera_new(camera: *mut *mut c_void) -> c_int;
        fn gp_camera_set_abilities(camera: *mut c_void, abilities: CameraAbilities) -> c_int;
        fn gp_camera_get_abilities(camera: *mut c_void, abilities: *mut CameraAbilities) -> c_int;
        fn gp_camera_set_port_info(camera: *mut c_void, info: *mut c_void) -> c_int;
        fn gp_camera_init(camera: *mut c_void, context: *mut c_void) -> c_int;
        fn gp_camera_exit(camera: *mut c_void, context: *mut c_void) -> c_int;
        fn gp_camera_unref(camera: *mut c_void) -> c_int;
        fn gp_camera_get_single_config(
            camera: *mut c_void, name: *const c_char, widget: *mut *mut c_void,
            context: *mut c_void
        ) -> c_int;
        fn gp_camera_set_single_config(
            camera: *mut c_void, name: *const c_char, widget: *mut c_void, context: *mut c_void
        ) -> c_int;
        fn gp_widget_free(widget: *mut c_void) -> c_int;
        fn gp_widget_get_type(widget: *mut c_void, type_: *mut c_uint) -> c_int;
        fn gp_widget_get_readonly(widget: *mut c_void, readonly: *mut c_int) -> c_int;
        fn gp_widget_count_choices(widget: *mut c_void) -> c_int;
        fn gp_widget_get_choice(widget: *mut c_void, choice_number: c_int, choice: *mut *const c_char) -> c_int;
        fn gp_widget_get_value(widget: *mut c_void, value: *mut c_void) -> c_int;
        fn gp_widget_set_value(widget: *mut c_void, value: *const c_void) -> c_int;
        fn gp_camera_capture(
            camera: *mut c_void, type_: c_uint, path: *mut CameraFilePath, context: *mut c_void
        ) -> c_int;
        fn gp_file_new(file: *mut *mut c_void) -> c_int;
        fn gp_file_unref(file: *mut c_void) -> c_int;
        fn gp_file_get_data_and_size(
            file: *mut c_void, data: *mut *const c_char, size: *mut c_ulong
        ) -> c_int;
        fn gp_camera_file_get(
            camera: *mut c_void, folder: *const c_char, file: *const c_char, type_: c_uint,
            camera_file: *mut c_void, context: *mut c_void
        ) -> c_int;
        fn gp_camera_file_delete(
            camera: *mut c_void, folder: *const c_char, file: *const c_char, context: *mut c_void
        ) -> c_int;
    }
}

// Result codes (`gphoto2-result.h`, `gphoto2-port-result.h`).
pub(super) const GP_ERROR_BAD_PARAMETERS: c_int = -2;
pub(super) const GP_ERROR_NO_MEMORY: c_int = -3;
pub(super) const GP_ERROR_UNKNOWN_PORT: c_int = -5;
pub(super) const GP_ERROR_NOT_SUPPORTED: c_int = -6;
pub(super) const GP_ERROR_IO: c_int = -7;
pub(super) const GP_ERROR_TIMEOUT: c_int = -10;
pub(super) const GP_ERROR_IO_READ: c_int = -34;
pub(super) const GP_ERROR_IO_WRITE: c_int = -35;
pub(super) const GP_ERROR_IO_UPDATE: c_int = -37;
pub(super) const GP_ERROR_IO_USB_CLEAR_HALT: c_int = -51;
pub(super) const GP_ERROR_IO_USB_FIND: c_int = -52;
pub(super) const GP_ERROR_IO_USB_CLAIM: c_int = -53;
pub(super) const GP_ERROR_IO_LOCK: c_int = -60;
pub(super) const GP_ERROR_CORRUPTED_DATA: c_int = -102;
pub(super) const GP_ERROR_MODEL_NOT_FOUND: c_int = -105;
pub(super) const GP_ERROR_CAMERA_BUSY: c_int = -110;
pub(super) const GP_ERROR_CANCEL: c_int = -112;

/// `GPContextFeedback`.
const GP_CONTEXT_FEEDBACK_OK: c_uint = 0;
const GP_CONTEXT_FEEDBACK_CANCEL: c_uint = 1;
/// `CameraWidgetType`: the two kinds of menu.
const GP_WIDGET_RADIO: c_uint = 5;
const GP_WIDGET_MENU: c_uint = 6;
/// `CameraCaptureType`.
const GP_CAPTURE_IMAGE: c_uint = 0;
/// `CameraFileType`.
const GP_FILE_TYPE_NORMAL: c_uint = 1;

static GPHOTO2: OnceLock<Result<Gphoto2, LoadError>> = OnceLock::new();

/// The library, loaded on first use and never unloaded.
pub(super) fn library() -> Result<&'static Gphoto2, &'static LoadError> {
    GPHOTO2.get_or_init(Gphoto2::load).as_ref()
}

/// A libgphoto2 result code below zero, with the library's words for it.
#[derive(Clone, PartialEq, Eq)]
pub(super) struct GpError {
    pub(super) code: c_int,
    text: String,
}

impl GpError {
    fn new(gp: &Gphoto2, code: c_int) -> Self {
        // SAFETY: `gp_result_as_string` takes any code and returns a static
        // string (or null).
        let text = unsafe { dynlib::string((gp.gp_result_as_string)(code)) }
            .unwrap_or_else(|| format!("error {code}"));
        Self { code, text }
    }

    /// The call was cancelled: its deadline passed.
    pub(super) fn cancelled(&self) -> bool {
        self.code == GP_ERROR_CANCEL
    }
}

impl fmt::Display for GpError {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        f.write_str(&self.text)
    }
}

impl fmt::Debug for GpError {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        write!(f, "{} ({})", self.text, self.code)
    }
}

/// `Ok` for a code of zero or more.
fn check(gp: &Gphoto2, code: c_int) -> Result<c_int, GpError> {
    if code < 0 {
        Err(GpError::new(gp, code))
    } else {
        Ok(code)
    }
}

/// A string for C; an inner NUL is a bad parameter, as libgphoto2 would say.
fn c_string(gp: &Gphoto2, s: &str) -> Result<CString, GpError> {
    CString::new(s).map_err(|_| GpError::new(gp, GP_ERROR_BAD_PARAMETERS))
}

/// A fixed-size C string field, up to its first NUL.
fn field(chars: &[c_char]) -> String {
    let bytes: Vec<u8> = chars
        .iter()
        .take_while(|c| **c != 0)
        .map(|c| c.to_ne_bytes()[0])
        .collect();
    String::from_utf8_lossy(&bytes).into_owned()
}

/// The instant a context's calls are cancelled at, as nanoseconds since
/// [`epoch`]; `u64::MAX` for none.
#[derive(Debug)]
struct Deadline(AtomicU64);

fn epoch() -> Instant {
    static EPOCH: OnceLock<Instant> = OnceLock::new();
    *EPOCH.get_or_init(Instant::now)
}

fn nanos_since_epoch(at: Instant) -> u64 {
    u64::try_from(at.saturating_duration_since(epoch()).as_nanos()).unwrap_or(u64::MAX - 1)
}

/// libgphoto2 asks this while a call runs (between transfers, while a
/// driver waits on the camera): the call gives up with `GP_ERROR_CANCEL`
/// once its deadline has passed.
unsafe extern "C" fn cancel_after_deadline(_context: *mut c_void, data: *mut c_void) -> c_uint {
    // SAFETY: `data` is the `Deadline` the context's owner keeps alive (an
    // `Arc` in `Context`) until it has unset this function.
    let deadline = unsafe { &*data.cast::<Deadline>() };
    if nanos_since_epoch(Instant::now()) >= deadline.0.load(Ordering::Relaxed) {
        GP_CONTEXT_FEEDBACK_CANCEL
    } else {
        GP_CONTEXT_FEEDBACK_OK
    }
}

/// An owned `GPContext`, which cancels calls once its deadline passes.
pub(super) struct Context {
    gp: &'static Gphoto2,
    ptr: *mut c_void,
    deadline: Arc<Deadline>,
}

// SAFETY: libgphoto2 ties a context to no thread (it keeps no thread-local
// state, and its callbacks here read only an atomic); what it needs is one
// call at a time, which holds because a context is used only through `&self`
// of its owner, which the backend keeps behind a `Mutex` and calls from its
// one worker thread.
unsafe impl Send for Context {}

impl fmt::Debug for Context {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        f.debug_struct("Context").finish_non_exhaustive()
    }
}

impl Context {
    pub(super) fn new(gp: &'static Gphoto2) -> Result<Self, GpError> {
        // SAFETY: no arguments; the result is ours, or null when out of memory.
        let ptr = unsafe { (gp.gp_context_new)() };
        if ptr.is_null() {
            return Err(GpError::new(gp, GP_ERROR_NO_MEMORY));
        }
        let deadline = Arc::new(Deadline(AtomicU64::new(u64::MAX)));
        // SAFETY: `ptr` is a live context; the `Deadline` outlives its use
        // as user data (dropped after the function is unset, in `drop`).
        unsafe {
            (gp.gp_context_set_cancel_func)(
                ptr,
                Some(cancel_after_deadline),
                Arc::as_ptr(&deadline).cast_mut().cast(),
            );
        }
        Ok(Self { gp, ptr, deadline })
    }

    /// Calls through this context made from now on give up at `at` (`None`:
    /// never).
    pub(super) fn set_deadline(&self, at: Option<Instant>) {
        let nanos = at.map_or(u64::MAX, nanos_since_epoch);
        self.deadline.0.store(nanos, Ordering::Relaxed);
    }

    /// The cameras attached, as (model, port).
    pub(super) fn autodetect(&self) -> Result<Vec<(String, String)>, GpError> {
        let list = List::new(self.gp)?;
        // SAFETY: both pointers are live and ours.
        check(self.gp, unsafe {
            (self.gp.gp_camera_autodetect)(list.ptr, self.ptr)
        })?;
        Ok(list.pairs())
    }
}

impl Drop for Context {
    fn drop(&mut self) {
        // SAFETY: `ptr` is ours; the cancel function is unset first, so that
        // no one can call it with the `Deadline` about to be dropped.
        unsafe {
            (self.gp.gp_context_set_cancel_func)(self.ptr, None, ptr::null_mut());
            (self.gp.gp_context_unref)(self.ptr);
        }
    }
}

/// An owned `CameraList` of (name, value) pairs.
struct List {
    gp: &'static Gphoto2,
    ptr: *mut c_void,
}

impl List {
    fn new(gp: &'static Gphoto2) -> Result<Self, GpError> {
        let mut ptr = ptr::null_mut();
        // SAFETY: `ptr` is a valid out-pointer.
        check(gp, unsafe { (gp.gp_list_new)(&mut ptr) })?;
        Ok(Self { gp, ptr })
    }

    fn pairs(&self) -> Vec<(String, String)> {
        // SAFETY: `ptr` is a live list.
        let n = unsafe { (self.gp.gp_list_count)(self.ptr) };
        (0..n)
            .filter_map(|i| {
                let (mut name, mut value) = (ptr::null(), ptr::null());
                // SAFETY: `i` is in range; the strings are the list's, copied
                // before it changes.
                unsafe {
                    check(self.gp, (self.gp.gp_list_get_name)(self.ptr, i, &mut name)).ok()?;
                    check(
                        self.gp,
                        (self.gp.gp_list_get_value)(self.ptr, i, &mut value),
                    )
                    .ok()?;
                    Some((dynlib::string(name)?, dynlib::string(value)?))
                }
            })
            .collect()
    }
}

impl Drop for List {
    fn drop(&mut self) {
        // SAFETY: `ptr` is ours.
        unsafe { (self.gp.gp_list_unref)(self.ptr) };
    }
}

/// An owned, initialised `Camera`, with the context its calls go through.
pub(super) struct Camera {
    gp: &'static Gphoto2,
    ptr: *mut c_void,
    context: Context,
}

// SAFETY: as for `Context`: libgphoto2 ties a camera (its driver and port)
// to no thread, only to one call at a time, which holds because the backend
// keeps it behind a `Mutex` and calls it from its one worker thread.
unsafe impl Send for Camera {}

impl fmt::Debug for Camera {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        f.debug_struct("Camera").finish_non_exhaustive()
    }
}

impl Camera {
    fn new(context: Context) -> Result<Self, GpError> {
        let gp = context.gp;
        let mut ptr = ptr::null_mut();
        // SAFETY: `ptr` is a valid out-pointer.
        check(gp, unsafe { (gp.gp_camera_new)(&mut ptr) })?;
        Ok(Self { gp, ptr, context })
    }

    /// The first camera libgphoto2 detects.
    pub(super) fn autodetected(context: Context) -> Result<Self, GpError> {
        let camera = Self::new(context)?;
        camera.init()?;
        Ok(camera)
    }

    /// Camera `model` on `port`, as [`Context::autodetect`] lists them.
    pub(super) fn at(context: Context, model: &str, port: &str) -> Result<Self, GpError> {
        let gp = context.gp;
        let camera = Self::new(context)?;
        let (model, port) = (c_string(gp, model)?, c_string(gp, port)?);
        let abilities = AbilitiesList::new(&camera.context)?;
        let mut a = std::mem::MaybeUninit::<CameraAbilities>::uninit();
        // SAFETY: live pointers and NUL-terminated strings; `a` is written
        // whole on success (checked before it is read).
        unsafe {
            let index = check(
                gp,
                (gp.gp_abilities_list_lookup_model)(abilities.ptr, model.as_ptr()),
            )?;
            check(
                gp,
                (gp.gp_abilities_list_get_abilities)(abilities.ptr, index, a.as_mut_ptr()),
            )?;
            check(
                gp,
                (gp.gp_camera_set_abilities)(camera.ptr, a.assume_init()),
            )?;
        }
        let ports = PortInfoList::new(gp)?;
        let mut info = ptr::null_mut();
        // SAFETY: live pointers; `info` points into `ports`, which
        // `gp_camera_set_port_info` copies before `ports` is freed.
        unsafe {
            let index = check(
                gp,
                (gp.gp_port_info_list_lookup_path)(ports.ptr, port.as_ptr()),
            )?;
            check(
                gp,
                (gp.gp_port_info_list_get_info)(ports.ptr, index, &mut info),
            )?;
            check(gp, (gp.gp_camera_set_port_info)(camera.ptr, info))?;
        }
        camera.init()?;
        Ok(camera)
    }

    fn init(&self) -> Result<(), GpError> {
        // SAFETY: live camera and context.
        check(self.gp, unsafe {
            (self.gp.gp_camera_init)(self.ptr, self.context.ptr)
        })
        .map(drop)
    }

    pub(super) fn context(&self) -> &Context {
        &self.context
    }

    /// The model's name, as libgphoto2 knows it.
    pub(super) fn model(&self) -> Result<String, GpError> {
        let mut a = std::mem::MaybeUninit::<CameraAbilities>::uninit();
        // SAFETY: live camera; `a` is written whole on success.
        unsafe {
            check(
                self.gp,
                (self.gp.gp_camera_get_abilities)(self.ptr, a.as_mut_ptr()),
            )?;
            Ok(field(&a.assume_init_ref().model))
        }
    }

    /// Configuration widget `name`, when it is a menu.
    pub(super) fn menu(&self, name: &str) -> Result<Option<Menu>, GpError> {
        let widget = self.widget(name)?;
        Ok(widget.is_menu().then(|| widget.menu()))
    }

    /// Sets menu (or any text-valued widget) `name` to `value` on the camera.
    /// The error says which step failed: the value, or the camera's write.
    pub(super) fn set_menu(&self, name: &str, value: &str) -> Result<(), (SetStep, GpError)> {
        let widget = self.widget(name).map_err(|e| (SetStep::Write, e))?;
        let c_name = c_string(self.gp, name).map_err(|e| (SetStep::Value, e))?;
        widget.set_text(value).map_err(|e| (SetStep::Value, e))?;
        // SAFETY: live camera, widget and context; a NUL-terminated name.
        check(self.gp, unsafe {
            (self.gp.gp_camera_set_single_config)(
                self.ptr,
                c_name.as_ptr(),
                widget.ptr,
                self.context.ptr,
            )
        })
        .map(drop)
        .map_err(|e| (SetStep::Write, e))
    }

    fn widget(&self, name: &str) -> Result<Widget, GpError> {
        let c_name = c_string(self.gp, name)?;
        let mut ptr = ptr::null_mut();
        // SAFETY: live camera and context, a NUL-terminated name, a valid
        // out-pointer; the widget returned is ours.
        check(self.gp, unsafe {
            (self.gp.gp_camera_get_single_config)(
                self.ptr,
                c_name.as_ptr(),
                &mut ptr,
                self.context.ptr,
            )
        })?;
        Ok(Widget { gp: self.gp, ptr })
    }

    /// Takes one picture; where it landed, as (folder, name).
    pub(super) fn capture(&self) -> Result<(String, String), GpError> {
        let mut path = CameraFilePath {
            name: [0; 128],
            folder: [0; 1024],
        };
        // SAFETY: live camera and context; `path` is a valid out-struct.
        check(self.gp, unsafe {
            (self.gp.gp_camera_capture)(self.ptr, GP_CAPTURE_IMAGE, &mut path, self.context.ptr)
        })?;
        Ok((field(&path.folder), field(&path.name)))
    }

    /// Downloads file `name` of `folder`.
    pub(super) fn download(&self, folder: &str, name: &str) -> Result<File, GpError> {
        let (c_folder, c_name) = (c_string(self.gp, folder)?, c_string(self.gp, name)?);
        let file = File::new(self.gp)?;
        // SAFETY: live camera, file and context; NUL-terminated strings.
        check(self.gp, unsafe {
            (self.gp.gp_camera_file_get)(
                self.ptr,
                c_folder.as_ptr(),
                c_name.as_ptr(),
                GP_FILE_TYPE_NORMAL,
                file.ptr,
                self.context.ptr,
            )
        })?;
        Ok(file)
    }

    /// Deletes file `name` of `folder` on the camera.
    pub(super) fn delete(&self, folder: &str, name: &str) -> Result<(), GpError> {
        let (c_folder, c_name) = (c_string(self.gp, folder)?, c_string(self.gp, name)?);
        // SAFETY: live camera and context; NUL-terminated strings.
        check(self.gp, unsafe {
            (self.gp.gp_camera_file_delete)(
                self.ptr,
                c_folder.as_ptr(),
                c_name.as_ptr(),
                self.context.ptr,
            )
        })
        .map(drop)
    }
}

impl Drop for Camera {
    fn drop(&mut self) {
        // Closing the session must not be cut short by a past deadline.
        self.context.set_deadline(None);
        // SAFETY: `ptr` is ours and `context` live; after `gp_camera_exit`
        // the camera is only unreferenced (which frees it).
        unsafe {
            (self.gp.gp_camera_exit)(self.ptr, self.context.ptr);
            (self.gp.gp_camera_unref)(self.ptr);
        }
    }
}

/// Which step of setting a widget failed.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub(super) enum SetStep {
    /// The widget refused the value.
    Value,
    /// Reading the widget, or writing it to the camera.
    Write,
}

/// A configuration menu, read out of its widget.
#[derive(Debug, Clone, PartialEq, Eq)]
pub(super) struct Menu {
    pub(super) choices: Vec<String>,
    /// The current choice.
    pub(super) choice: String,
    /// The camera shows the setting but software cannot change it.
    pub(super) readonly: bool,
}

/// An owned `CameraWidget` (with its children).
struct Widget {
    gp: &'static Gphoto2,
    ptr: *mut c_void,
}

impl Widget {
    fn is_menu(&self) -> bool {
        let mut kind: c_uint = 0;
        // SAFETY: live widget, valid out-pointer.
        let ok = unsafe { (self.gp.gp_widget_get_type)(self.ptr, &mut kind) } >= 0;
        ok && matches!(kind, GP_WIDGET_RADIO | GP_WIDGET_MENU)
    }

    /// Its choices, current choice and whether it is read-only; a part the
    /// widget will not give reads as empty (or writable).
    fn menu(&self) -> Menu {
        // SAFETY: live widget.
        let n = unsafe { (self.gp.gp_widget_count_choices)(self.ptr) };
        let choices = (0..n)
            .filter_map(|i| {
                let mut s = ptr::null();
                // SAFETY: `i` is in range; the string is the widget's, copied
                // at once.
                unsafe {
                    check(self.gp, (self.gp.gp_widget_get_choice)(self.ptr, i, &mut s)).ok()?;
                    dynlib::string(s)
                }
            })
            .collect();
        let mut value: *const c_char = ptr::null();
        // SAFETY: a menu's value is a `const char *`, written into `value`;
        // the string is the widget's, copied at once.
        let choice = unsafe {
            let ok = (self.gp.gp_widget_get_value)(self.ptr, ptr::from_mut(&mut value).cast()) >= 0;
            if ok {
                dynlib::string(value)
            } else {
                None
            }
        };
        let mut readonly: c_int = 0;
        // SAFETY: live widget, valid out-pointer.
        let ok = unsafe { (self.gp.gp_widget_get_readonly)(self.ptr, &mut readonly) } >= 0;
        Menu {
            choices,
            choice: choice.unwrap_or_default(),
            readonly: ok && readonly == 1,
        }
    }

    fn set_text(&self, value: &str) -> Result<(), GpError> {
        let c_value = c_string(self.gp, value)?;
        // SAFETY: a text or menu widget's value is a `const char *`, which
        // libgphoto2 copies.
        check(self.gp, unsafe {
            (self.gp.gp_widget_set_value)(self.ptr, c_value.as_ptr().cast())
        })
        .map(drop)
    }
}

impl Drop for Widget {
    fn drop(&mut self) {
        // SAFETY: `ptr` is ours (the root of its own tree).
        unsafe { (self.gp.gp_widget_free)(self.ptr) };
    }
}

/// An owned `CameraFile` in memory.
pub(super) struct File {
    gp: &'static Gphoto2,
    ptr: *mut c_void,
}

impl fmt::Debug for File {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        f.debug_struct("File").finish_non_exhaustive()
    }
}

impl File {
    fn new(gp: &'static Gphoto2) -> Result<Self, GpError> {
        let mut ptr = ptr::null_mut();
        // SAFETY: valid out-pointer.
        check(gp, unsafe { (gp.gp_file_new)(&mut ptr) })?;
        Ok(Self { gp, ptr })
    }

    /// A copy of its bytes.
    pub(super) fn data(&self) -> Result<Vec<u8>, GpError> {
        let (mut data, mut size): (*const c_char, c_ulong) = (ptr::null(), 0);
        // SAFETY: live file, valid out-pointers.
        check(self.gp, unsafe {
            (self.gp.gp_file_get_data_and_size)(self.ptr, &mut data, &mut size)
        })?;
        let len = usize::try_from(size).map_err(|_| GpError::new(self.gp, GP_ERROR_NO_MEMORY))?;
        if data.is_null() || len == 0 {
            return Ok(Vec::new());
        }
        // SAFETY: a memory file's data is `size` bytes the file owns, alive
        // until the file changes or is freed (after this copy).
        Ok(unsafe { std::slice::from_raw_parts(data.cast::<u8>(), len) }.to_vec())
    }
}

impl Drop for File {
    fn drop(&mut self) {
        // SAFETY: `ptr` is ours.
        unsafe { (self.gp.gp_file_unref)(self.ptr) };
    }
}

/// An owned `CameraAbilitiesList`, loaded with every driver's models.
struct AbilitiesList {
    gp: &'static Gphoto2,
    ptr: *mut c_void,
}

impl AbilitiesList {
    fn new(context: &Context) -> Result<Self, GpError> {
        let gp = context.gp;
        let mut ptr = ptr::null_mut();
        // SAFETY: valid out-pointer.
        check(gp, unsafe { (gp.gp_abilities_list_new)(&mut ptr) })?;
        let list = Self { gp, ptr };
        // SAFETY: live list and context.
        check(gp, unsafe {
            (gp.gp_abilities_list_load)(list.ptr, context.ptr)
        })?;
        Ok(list)
    }
}

impl Drop for AbilitiesList {
    fn drop(&mut self) {
        // SAFETY: `ptr` is ours.
        unsafe { (self.gp.gp_abilities_list_free)(self.ptr) };
    }
}

/// An owned `GPPortInfoList`, loaded with every port libgphoto2 can use.
struct PortInfoList {
    gp: &'static Gphoto2,
    ptr: *mut c_void,
}

impl PortInfoList {
    fn new(gp: &'static Gphoto2) -> Result<Self, GpError> {
        let mut ptr = ptr::null_mut();
        // SAFETY: valid out-pointer.
        check(gp, unsafe { (gp.gp_port_info_list_new)(&mut ptr) })?;
        let list = Self { gp, ptr };
        // SAFETY: live list.
        check(gp, unsafe { (gp.gp_port_info_list_load)(list.ptr) })?;
        Ok(list)
    }
}

impl Drop for PortInfoList {
    fn drop(&mut self) {
        // SAFETY: `ptr` is ours.
        unsafe { (self.gp.gp_port_info_list_free)(self.ptr) };
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn fixed_fields_stop_at_their_nul() {
        let mut chars = [0 as c_char; 8];
        for (c, b) in chars.iter_mut().zip(b"IMG_1.CR2") {
            *c = *b as c_char;
        }
        assert_eq!(field(&chars), "IMG_1.CR");
        chars[3] = 0;
        assert_eq!(field(&chars), "IMG");
    }

    #[test]
    fn a_past_deadline_cancels() {
        let d = Deadline(AtomicU64::new(u64::MAX));
        let data = ptr::from_ref(&d).cast_mut().cast();
        // SAFETY: `data` is a live `Deadline`; the context is not read.
        let ask = || unsafe { cancel_after_deadline(ptr::null_mut(), data) };
        assert_eq!(ask(), GP_CONTEXT_FEEDBACK_OK);
        d.0.store(nanos_since_epoch(Instant::now()), Ordering::Relaxed);
        assert_eq!(ask(), GP_CONTEXT_FEEDBACK_CANCEL);
    }
}
