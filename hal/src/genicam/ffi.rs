//! Aravis 0.8 (`libaravis-0.8.so.0`) opened at run time, and the few owning
//! wrappers the backend uses. Every `unsafe` of the GenICam backend is here.
//!
//! The signatures are Aravis 0.8's and GLib's C declarations. Ownership
//! follows Aravis's annotations: cameras, streams and buffers we create or
//! pop are ours (`g_object_unref` on drop); a buffer pushed onto a stream is
//! the stream's; strings a camera returns are the camera's, except the array
//! of pixel formats, whose container is ours (`g_free`).
#![allow(unsafe_code)]

use std::ffi::{c_char, c_double, c_int, c_uint, c_void, CString};
use std::ptr::{self, NonNull};
use std::sync::OnceLock;

use crate::dynlib::{self, dynamic_library, LoadError};

/// GLib's `GError`: only its message is read.
#[repr(C)]
struct GError {
    domain: u32,
    code: c_int,
    message: *const c_char,
}

dynamic_library! {
    /// The Aravis functions the backend calls.
    pub(super) struct Aravis in ["libaravis-0.8.so.0", "libaravis-0.8.so"] {
        fn arv_update_device_list();
        fn arv_get_n_devices() -> c_uint;
        fn arv_get_device_id(index: c_uint) -> *const c_char;
        fn arv_get_device_vendor(index: c_uint) -> *const c_char;
        fn arv_get_device_model(index: c_uint) -> *const c_char;
        fn arv_get_device_protocol(index: c_uint) -> *const c_char;
        fn arv_get_device_address(index: c_uint) -> *const c_char;
        fn arv_camera_new(name: *const c_char, error: *mut *mut GError) -> *mut c_void;
        fn arv_camera_dup_available_pixel_formats_as_strings(
            camera: *mut c_void, n: *mut c_uint, error: *mut *mut GError
        ) -> *mut *const c_char;
        fn arv_camera_get_region(
            camera: *mut c_void, x: *mut c_int, y: *mut c_int, width: *mut c_int,
            height: *mut c_int, error: *mut *mut GError
        );
        fn arv_camera_is_exposure_time_available(camera: *mut c_void, error: *mut *mut GError) -> c_int;
        fn arv_camera_get_exposure_time_bounds(
            camera: *mut c_void, min: *mut c_double, max: *mut c_double, error: *mut *mut GError
        );
        fn arv_camera_get_device(camera: *mut c_void) -> *mut c_void;
        fn arv_camera_is_feature_available(
            camera: *mut c_void, feature: *const c_char, error: *mut *mut GError
        ) -> c_int;
        fn arv_device_get_feature(device: *mut c_void, feature: *const c_char) -> *mut c_void;
        fn arv_gc_float_get_type() -> usize;
        fn arv_gc_float_get_unit(gc_float: *mut c_void) -> *const c_char;
        fn arv_camera_get_float_bounds(
            camera: *mut c_void, feature: *const c_char, min: *mut c_double,
            max: *mut c_double, error: *mut *mut GError
        );
        fn arv_camera_get_vendor_name(camera: *mut c_void, error: *mut *mut GError) -> *const c_char;
        fn arv_camera_get_model_name(camera: *mut c_void, error: *mut *mut GError) -> *const c_char;
        fn arv_camera_start_acquisition(camera: *mut c_void, error: *mut *mut GError);
        fn arv_camera_stop_acquisition(camera: *mut c_void, error: *mut *mut GError);
        fn arv_camera_create_stream(
            camera: *mut c_void, callback: *const c_void, user_data: *mut c_void,
            error: *mut *mut GError
        ) -> *mut c_void;
        fn arv_camera_get_payload(camera: *mut c_void, error: *mut *mut GError) -> c_uint;
        fn arv_camera_acquisition(camera: *mut c_void, timeout_us: u64, error: *mut *mut GError) -> *mut c_void;
        fn arv_camera_software_trigger(camera: *mut c_void, error: *mut *mut GError);
        fn arv_camera_clear_triggers(camera: *mut c_void, error: *mut *mut GError);
        fn arv_camera_set_trigger(camera: *mut c_void, source: *const c_char, error: *mut *mut GError);
        fn arv_camera_is_exposure_auto_available(camera: *mut c_void, error: *mut *mut GError) -> c_int;
        fn arv_camera_set_exposure_time_auto(camera: *mut c_void, mode: c_int, error: *mut *mut GError);
        fn arv_camera_get_exposure_time(camera: *mut c_void, error: *mut *mut GError) -> c_double;
        fn arv_camera_set_exposure_time(camera: *mut c_void, us: c_double, error: *mut *mut GError);
        fn arv_camera_is_gain_auto_available(camera: *mut c_void, error: *mut *mut GError) -> c_int;
        fn arv_camera_set_gain_auto(camera: *mut c_void, mode: c_int, error: *mut *mut GError);
        fn arv_camera_set_float(
            camera: *mut c_void, feature: *const c_char, value: c_double, error: *mut *mut GError
        );
        fn arv_camera_get_float(camera: *mut c_void, feature: *const c_char, error: *mut *mut GError) -> c_double;
        fn arv_camera_set_pixel_format_from_string(
            camera: *mut c_void, format: *const c_char, error: *mut *mut GError
        );
        fn arv_buffer_new_allocate(size: usize) -> *mut c_void;
        fn arv_buffer_get_status(buffer: *mut c_void) -> c_int;
        fn arv_buffer_get_payload_type(buffer: *mut c_void) -> c_int;
        fn arv_buffer_get_image_data(buffer: *mut c_void, size: *mut usize) -> *const u8;
        fn arv_buffer_get_image_width(buffer: *mut c_void) -> c_int;
        fn arv_buffer_get_image_height(buffer: *mut c_void) -> c_int;
        fn arv_buffer_get_frame_id(buffer: *mut c_void) -> u64;
        fn arv_buffer_get_timestamp(buffer: *mut c_void) -> u64;
        fn arv_stream_push_buffer(stream: *mut c_void, buffer: *mut c_void);
        fn arv_stream_try_pop_buffer(stream: *mut c_void) -> *mut c_void;
        fn arv_stream_timeout_pop_buffer(stream: *mut c_void, timeout_us: u64) -> *mut c_void;
        // GLib and GObject, which libaravis links: the loader finds them
        // through its handle.
        fn g_object_unref(object: *mut c_void);
        fn g_error_free(error: *mut GError);
        fn g_free(memory: *mut c_void);
        fn g_type_check_instance_is_a(instance: *mut c_void, iface_type: usize) -> c_int;
    }
}

/// `ArvAuto`.
pub(super) const AUTO_OFF: c_int = 0;
pub(super) const AUTO_CONTINUOUS: c_int = 2;
/// `ArvBufferStatus` success.
pub(super) const BUFFER_STATUS_SUCCESS: c_int = 0;
/// `ArvBufferPayloadType`: an image, and an image with chunk data beside it.
pub(super) const PAYLOAD_IMAGE: c_int = 1;
pub(super) const PAYLOAD_EXTENDED_CHUNK_DATA: c_int = 5;

/// The name of an `ArvBufferStatus`, for messages.
#[must_use]
pub(super) fn buffer_status_name(status: c_int) -> &'static str {
    match status {
        0 => "success",
        1 => "cleared",
        2 => "timeout",
        3 => "missing packets",
        4 => "wrong packet id",
        5 => "size mismatch",
        6 => "still filling",
        7 => "aborted",
        8 => "payload not supported",
        _ => "unknown status",
    }
}

static ARAVIS: OnceLock<Result<Aravis, LoadError>> = OnceLock::new();

/// The library, loaded on first use.
pub(super) fn library() -> Result<&'static Aravis, &'static LoadError> {
    ARAVIS.get_or_init(Aravis::load).as_ref()
}

/// An Aravis error's message.
#[derive(Debug, Clone, PartialEq, Eq)]
pub(super) struct ArvError(pub(super) String);

impl ArvError {
    pub(super) fn message(&self) -> &str {
        &self.0
    }
}

/// Calls `f` with a `GError**` and turns a set error into `Err`.
fn checked<T>(lib: &Aravis, f: impl FnOnce(*mut *mut GError) -> T) -> Result<T, ArvError> {
    let mut error: *mut GError = ptr::null_mut();
    let value = f(&raw mut error);
    if error.is_null() {
        return Ok(value);
    }
    // SAFETY: Aravis set a valid GError, which we own and free once.
    let message = unsafe {
        let message = dynlib::string((*error).message).unwrap_or_default();
        (lib.g_error_free)(error);
        message
    };
    Err(ArvError(message))
}

fn c_string(s: &str) -> Result<CString, ArvError> {
    CString::new(s).map_err(|_| ArvError(format!("`{s}` holds a NUL byte")))
}

/// One camera of the device list.
#[derive(Debug, Clone)]
pub(super) struct Listed {
    pub(super) id: String,
    pub(super) vendor: String,
    pub(super) model: String,
    pub(super) protocol: String,
    pub(super) address: String,
}

/// Updates Aravis's global device list and copies it. The caller holds the
/// lock that serialises every use of the global list.
pub(super) fn device_list(lib: &Aravis) -> Vec<Listed> {
    // SAFETY: the list functions take an index below arv_get_n_devices()
    // and return strings Aravis owns until the next update, copied at once.
    unsafe {
        (lib.arv_update_device_list)();
        let n = (lib.arv_get_n_devices)();
        (0..n)
            .map(|i| {
                let s = |p: *const c_char| dynlib::string(p).unwrap_or_default();
                Listed {
                    id: s((lib.arv_get_device_id)(i)),
                    vendor: s((lib.arv_get_device_vendor)(i)),
                    model: s((lib.arv_get_device_model)(i)),
                    protocol: s((lib.arv_get_device_protocol)(i)),
                    address: s((lib.arv_get_device_address)(i)),
                }
            })
            .collect()
    }
}

/// An `ArvCamera` we own.
pub(super) struct ArvCamera {
    lib: &'static Aravis,
    raw: NonNull<c_void>,
}

// SAFETY: an ArvCamera is a GObject with no thread affinity; the backend
// uses it from one thread at a time (`&mut self` methods of the camera).
unsafe impl Send for ArvCamera {}

impl Drop for ArvCamera {
    fn drop(&mut self) {
        // SAFETY: we hold the one reference arv_camera_new gave us.
        unsafe { (self.lib.g_object_unref)(self.raw.as_ptr()) }
    }
}

impl ArvCamera {
    /// Opens the camera with this id or address, or the first one.
    pub(super) fn new(lib: &'static Aravis, id: Option<&str>) -> Result<Self, ArvError> {
        let id = id.map(c_string).transpose()?;
        let name = id.as_ref().map_or(ptr::null(), |c| c.as_ptr());
        // SAFETY: a NUL-terminated id or null (the first camera).
        let raw = checked(lib, |e| unsafe { (lib.arv_camera_new)(name, e) })?;
        NonNull::new(raw)
            .map(|raw| Self { lib, raw })
            .ok_or_else(|| ArvError("Aravis returned no camera".to_owned()))
    }

    /// Calls that take only the camera and an error slot.
    fn void(&self, f: unsafe extern "C" fn(*mut c_void, *mut *mut GError)) -> Result<(), ArvError> {
        // SAFETY: a live camera and an error slot.
        checked(self.lib, |e| unsafe { f(self.raw.as_ptr(), e) })
    }

    pub(super) fn start_acquisition(&self) -> Result<(), ArvError> {
        self.void(self.lib.arv_camera_start_acquisition)
    }

    pub(super) fn stop_acquisition(&self) -> Result<(), ArvError> {
        self.void(self.lib.arv_camera_stop_acquisition)
    }

    pub(super) fn software_trigger(&self) -> Result<(), ArvError> {
        self.void(self.lib.arv_camera_software_trigger)
    }

    pub(super) fn clear_triggers(&self) -> Result<(), ArvError> {
        self.void(self.lib.arv_camera_clear_triggers)
    }

    /// Bytes of one frame's payload.
    pub(super) fn payload(&self) -> Result<u32, ArvError> {
        // SAFETY: a live camera and an error slot.
        checked(self.lib, |e| unsafe {
            (self.lib.arv_camera_get_payload)(self.raw.as_ptr(), e)
        })
    }

    /// The exposure time, µs.
    pub(super) fn exposure_time(&self) -> Result<f64, ArvError> {
        // SAFETY: a live camera and an error slot.
        checked(self.lib, |e| unsafe {
            (self.lib.arv_camera_get_exposure_time)(self.raw.as_ptr(), e)
        })
    }

    /// Flag queries: GLib's `gboolean` is an int.
    fn flag(
        &self,
        f: unsafe extern "C" fn(*mut c_void, *mut *mut GError) -> c_int,
    ) -> Result<bool, ArvError> {
        // SAFETY: a live camera and an error slot.
        checked(self.lib, |e| unsafe { f(self.raw.as_ptr(), e) }).map(|v| v != 0)
    }

    pub(super) fn is_exposure_time_available(&self) -> Result<bool, ArvError> {
        self.flag(self.lib.arv_camera_is_exposure_time_available)
    }

    pub(super) fn is_exposure_auto_available(&self) -> Result<bool, ArvError> {
        self.flag(self.lib.arv_camera_is_exposure_auto_available)
    }

    pub(super) fn is_gain_auto_available(&self) -> Result<bool, ArvError> {
        self.flag(self.lib.arv_camera_is_gain_auto_available)
    }

    pub(super) fn is_feature_available(&self, feature: &str) -> Result<bool, ArvError> {
        let feature = c_string(feature)?;
        // SAFETY: a live camera, a NUL-terminated name, an error slot.
        checked(self.lib, |e| unsafe {
            (self.lib.arv_camera_is_feature_available)(self.raw.as_ptr(), feature.as_ptr(), e)
        })
        .map(|v| v != 0)
    }

    /// The names of the pixel formats the camera offers.
    pub(super) fn available_pixel_formats(&self) -> Result<Vec<String>, ArvError> {
        let mut n: c_uint = 0;
        // SAFETY: a live camera, a count slot and an error slot.
        let array = checked(self.lib, |e| unsafe {
            (self.lib.arv_camera_dup_available_pixel_formats_as_strings)(
                self.raw.as_ptr(),
                &raw mut n,
                e,
            )
        })?;
        if array.is_null() {
            return Ok(Vec::new());
        }
        // SAFETY: `array` holds `n` strings owned by the camera; the array
        // itself is ours to g_free.
        let names = unsafe {
            let names = (0..n as usize)
                .filter_map(|i| dynlib::string(*array.add(i)))
                .collect();
            (self.lib.g_free)(array.cast());
            names
        };
        Ok(names)
    }

    /// `(x, y, width, height)` of the region of interest.
    pub(super) fn region(&self) -> Result<(i32, i32, i32, i32), ArvError> {
        let (mut x, mut y, mut w, mut h) = (0, 0, 0, 0);
        // SAFETY: a live camera, four int slots and an error slot.
        checked(self.lib, |e| unsafe {
            (self.lib.arv_camera_get_region)(
                self.raw.as_ptr(),
                &raw mut x,
                &raw mut y,
                &raw mut w,
                &raw mut h,
                e,
            );
        })?;
        Ok((x, y, w, h))
    }

    /// Exposure time bounds, µs.
    pub(super) fn exposure_time_bounds(&self) -> Result<(f64, f64), ArvError> {
        let (mut lo, mut hi) = (0.0, 0.0);
        // SAFETY: a live camera, two double slots and an error slot.
        checked(self.lib, |e| unsafe {
            (self.lib.arv_camera_get_exposure_time_bounds)(
                self.raw.as_ptr(),
                &raw mut lo,
                &raw mut hi,
                e,
            );
        })?;
        Ok((lo, hi))
    }

    pub(super) fn float_bounds(&self, feature: &str) -> Result<(f64, f64), ArvError> {
        let feature = c_string(feature)?;
        let (mut lo, mut hi) = (0.0, 0.0);
        // SAFETY: as above, with a NUL-terminated feature name.
        checked(self.lib, |e| unsafe {
            (self.lib.arv_camera_get_float_bounds)(
                self.raw.as_ptr(),
                feature.as_ptr(),
                &raw mut lo,
                &raw mut hi,
                e,
            );
        })?;
        Ok((lo, hi))
    }

    /// The unit of a float feature: `None` when the feature is absent or is
    /// not a float, `Some(None)` when it names no unit.
    pub(super) fn float_unit(&self, feature: &str) -> Option<Option<String>> {
        let feature = c_string(feature).ok()?;
        // SAFETY: the device and its feature nodes belong to the camera
        // (transfer none) and live as long as it; the node is checked to be
        // an ArvGcFloat before the float call.
        unsafe {
            let device = (self.lib.arv_camera_get_device)(self.raw.as_ptr());
            if device.is_null() {
                return None;
            }
            let node = (self.lib.arv_device_get_feature)(device, feature.as_ptr());
            if node.is_null()
                || (self.lib.g_type_check_instance_is_a)(node, (self.lib.arv_gc_float_get_type)())
                    == 0
            {
                return None;
            }
            Some(dynlib::string((self.lib.arv_gc_float_get_unit)(node)))
        }
    }

    fn name_string(
        &self,
        f: unsafe extern "C" fn(*mut c_void, *mut *mut GError) -> *const c_char,
    ) -> Result<String, ArvError> {
        // SAFETY: the string belongs to the camera and is copied at once.
        checked(self.lib, |e| unsafe {
            dynlib::string(f(self.raw.as_ptr(), e))
        })
        .map(Option::unwrap_or_default)
    }

    pub(super) fn vendor_name(&self) -> Result<String, ArvError> {
        self.name_string(self.lib.arv_camera_get_vendor_name)
    }

    pub(super) fn model_name(&self) -> Result<String, ArvError> {
        self.name_string(self.lib.arv_camera_get_model_name)
    }

    pub(super) fn set_trigger(&self, source: &str) -> Result<(), ArvError> {
        let source = c_string(source)?;
        // SAFETY: a live camera, a NUL-terminated source, an error slot.
        checked(self.lib, |e| unsafe {
            (self.lib.arv_camera_set_trigger)(self.raw.as_ptr(), source.as_ptr(), e);
        })
    }

    pub(super) fn set_pixel_format_from_string(&self, format: &str) -> Result<(), ArvError> {
        let format = c_string(format)?;
        // SAFETY: as above.
        checked(self.lib, |e| unsafe {
            (self.lib.arv_camera_set_pixel_format_from_string)(
                self.raw.as_ptr(),
                format.as_ptr(),
                e,
            );
        })
    }

    pub(super) fn set_exposure_time_auto(&self, continuous: bool) -> Result<(), ArvError> {
        let mode = if continuous {
            AUTO_CONTINUOUS
        } else {
            AUTO_OFF
        };
        // SAFETY: a live camera, an ArvAuto value, an error slot.
        checked(self.lib, |e| unsafe {
            (self.lib.arv_camera_set_exposure_time_auto)(self.raw.as_ptr(), mode, e);
        })
    }

    pub(super) fn set_gain_auto_off(&self) -> Result<(), ArvError> {
        // SAFETY: as above.
        checked(self.lib, |e| unsafe {
            (self.lib.arv_camera_set_gain_auto)(self.raw.as_ptr(), AUTO_OFF, e);
        })
    }

    pub(super) fn set_exposure_time(&self, us: f64) -> Result<(), ArvError> {
        // SAFETY: a live camera, a double, an error slot.
        checked(self.lib, |e| unsafe {
            (self.lib.arv_camera_set_exposure_time)(self.raw.as_ptr(), us, e);
        })
    }

    pub(super) fn set_float(&self, feature: &str, value: f64) -> Result<(), ArvError> {
        let feature = c_string(feature)?;
        // SAFETY: as above, with a NUL-terminated feature name.
        checked(self.lib, |e| unsafe {
            (self.lib.arv_camera_set_float)(self.raw.as_ptr(), feature.as_ptr(), value, e);
        })
    }

    pub(super) fn float(&self, feature: &str) -> Result<f64, ArvError> {
        let feature = c_string(feature)?;
        // SAFETY: as above.
        checked(self.lib, |e| unsafe {
            (self.lib.arv_camera_get_float)(self.raw.as_ptr(), feature.as_ptr(), e)
        })
    }

    /// A stream without a callback.
    pub(super) fn create_stream(&self) -> Result<ArvStream, ArvError> {
        // SAFETY: a live camera, no callback, an error slot.
        let raw = checked(self.lib, |e| unsafe {
            (self.lib.arv_camera_create_stream)(self.raw.as_ptr(), ptr::null(), ptr::null_mut(), e)
        })?;
        NonNull::new(raw)
            .map(|raw| ArvStream { lib: self.lib, raw })
            .ok_or_else(|| ArvError("Aravis returned no stream".to_owned()))
    }

    /// One frame of a single-frame acquisition.
    pub(super) fn acquisition(&self, timeout_us: u64) -> Result<ArvBuffer, ArvError> {
        // SAFETY: a live camera, a timeout, an error slot; the buffer is ours.
        let raw = checked(self.lib, |e| unsafe {
            (self.lib.arv_camera_acquisition)(self.raw.as_ptr(), timeout_us, e)
        })?;
        NonNull::new(raw)
            .map(|raw| ArvBuffer { lib: self.lib, raw })
            .ok_or_else(|| ArvError("no frame arrived".to_owned()))
    }
}

/// An `ArvStream` we own.
pub(super) struct ArvStream {
    lib: &'static Aravis,
    raw: NonNull<c_void>,
}

// SAFETY: the stream's queues are locked inside Aravis; we use the handle
// from one thread at a time.
unsafe impl Send for ArvStream {}

impl Drop for ArvStream {
    fn drop(&mut self) {
        // SAFETY: our one reference; the stream frees the buffers it holds.
        unsafe { (self.lib.g_object_unref)(self.raw.as_ptr()) }
    }
}

impl ArvStream {
    /// Hands a buffer to the stream (it becomes the stream's).
    pub(super) fn push_buffer(&self, buffer: ArvBuffer) {
        let raw = buffer.raw.as_ptr();
        std::mem::forget(buffer);
        // SAFETY: a live stream and a buffer whose ownership moves to it.
        unsafe { (self.lib.arv_stream_push_buffer)(self.raw.as_ptr(), raw) }
    }

    pub(super) fn try_pop_buffer(&self) -> Option<ArvBuffer> {
        // SAFETY: a live stream; a popped buffer is ours.
        let raw = unsafe { (self.lib.arv_stream_try_pop_buffer)(self.raw.as_ptr()) };
        NonNull::new(raw).map(|raw| ArvBuffer { lib: self.lib, raw })
    }

    pub(super) fn timeout_pop_buffer(&self, timeout_us: u64) -> Option<ArvBuffer> {
        // SAFETY: as above.
        let raw =
            unsafe { (self.lib.arv_stream_timeout_pop_buffer)(self.raw.as_ptr(), timeout_us) };
        NonNull::new(raw).map(|raw| ArvBuffer { lib: self.lib, raw })
    }
}

/// An `ArvBuffer` we own.
pub(super) struct ArvBuffer {
    lib: &'static Aravis,
    raw: NonNull<c_void>,
}

// SAFETY: a buffer popped from a stream is no longer touched by Aravis.
unsafe impl Send for ArvBuffer {}

impl Drop for ArvBuffer {
    fn drop(&mut self) {
        // SAFETY: our one reference.
        unsafe { (self.lib.g_object_unref)(self.raw.as_ptr()) }
    }
}

impl ArvBuffer {
    /// A buffer of `size` bytes; `None` when GLib cannot allocate it.
    pub(super) fn new_allocate(lib: &'static Aravis, size: usize) -> Option<Self> {
        // SAFETY: any size; the new buffer is ours.
        let raw = unsafe { (lib.arv_buffer_new_allocate)(size) };
        NonNull::new(raw).map(|raw| Self { lib, raw })
    }

    pub(super) fn status(&self) -> c_int {
        // SAFETY: a live buffer.
        unsafe { (self.lib.arv_buffer_get_status)(self.raw.as_ptr()) }
    }

    pub(super) fn payload_type(&self) -> c_int {
        // SAFETY: a live buffer.
        unsafe { (self.lib.arv_buffer_get_payload_type)(self.raw.as_ptr()) }
    }

    /// The image's bytes, copied. Only for a buffer whose payload is an
    /// image (Aravis's precondition).
    pub(super) fn image_data(&self) -> Vec<u8> {
        let mut size = 0usize;
        // SAFETY: a live buffer with an image payload (checked by the
        // caller); the data stays valid while we hold the buffer.
        unsafe {
            let data = (self.lib.arv_buffer_get_image_data)(self.raw.as_ptr(), &raw mut size);
            if data.is_null() {
                return Vec::new();
            }
            std::slice::from_raw_parts(data, size).to_vec()
        }
    }

    pub(super) fn image_width(&self) -> i32 {
        // SAFETY: a live buffer with an image payload.
        unsafe { (self.lib.arv_buffer_get_image_width)(self.raw.as_ptr()) }
    }

    pub(super) fn image_height(&self) -> i32 {
        // SAFETY: as above.
        unsafe { (self.lib.arv_buffer_get_image_height)(self.raw.as_ptr()) }
    }

    pub(super) fn frame_id(&self) -> u64 {
        // SAFETY: a live buffer.
        unsafe { (self.lib.arv_buffer_get_frame_id)(self.raw.as_ptr()) }
    }

    pub(super) fn timestamp_ns(&self) -> u64 {
        // SAFETY: a live buffer.
        unsafe { (self.lib.arv_buffer_get_timestamp)(self.raw.as_ptr()) }
    }
}
