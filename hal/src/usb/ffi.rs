//! libusb 1.0 (`libusb-1.0.so.0`) opened at run time, and owning wrappers
//! for a context and an opened device. Every `unsafe` of the USB backend is
//! here. The signatures are libusb 1.0's C declarations (`libusb.h`).
#![allow(unsafe_code)]

use std::ffi::{c_char, c_int, c_uint, c_void};
use std::io;
use std::ptr::{self, NonNull};
use std::sync::OnceLock;
use std::time::Duration;

use crate::dynlib::{self, dynamic_library, LoadError};

/// `struct libusb_device_descriptor` (USB 2.0 table 9-8, in host order).
#[repr(C)]
#[derive(Debug, Default, Clone, Copy)]
#[allow(clippy::struct_field_names)]
struct DeviceDescriptor {
    b_length: u8,
    b_descriptor_type: u8,
    bcd_usb: u16,
    b_device_class: u8,
    b_device_sub_class: u8,
    b_device_protocol: u8,
    b_max_packet_size0: u8,
    id_vendor: u16,
    id_product: u16,
    bcd_device: u16,
    i_manufacturer: u8,
    i_product: u8,
    i_serial_number: u8,
    b_num_configurations: u8,
}

dynamic_library! {
    /// The libusb functions the backend calls.
    pub(super) struct Libusb in ["libusb-1.0.so.0", "libusb-1.0.so"] {
        fn libusb_init(context: *mut *mut c_void) -> c_int;
        fn libusb_exit(context: *mut c_void);
        fn libusb_get_device_list(context: *mut c_void, list: *mut *mut *mut c_void) -> isize;
        fn libusb_free_device_list(list: *mut *mut c_void, unref_devices: c_int);
        fn libusb_get_device_descriptor(device: *mut c_void, descriptor: *mut DeviceDescriptor) -> c_int;
        fn libusb_get_bus_number(device: *mut c_void) -> u8;
        fn libusb_get_device_address(device: *mut c_void) -> u8;
        fn libusb_open(device: *mut c_void, handle: *mut *mut c_void) -> c_int;
        fn libusb_close(handle: *mut c_void);
        fn libusb_set_auto_detach_kernel_driver(handle: *mut c_void, enable: c_int) -> c_int;
        fn libusb_claim_interface(handle: *mut c_void, interface: c_int) -> c_int;
        fn libusb_release_interface(handle: *mut c_void, interface: c_int) -> c_int;
        fn libusb_control_transfer(
            handle: *mut c_void, request_type: u8, request: u8, value: u16, index: u16,
            data: *mut u8, length: u16, timeout_ms: c_uint
        ) -> c_int;
        fn libusb_error_name(code: c_int) -> *const c_char;
    }
}

/// libusb's error codes that callers tell apart.
pub(super) const ERROR_ACCESS: c_int = -3;
pub(super) const ERROR_TIMEOUT: c_int = -7;

static LIBUSB: OnceLock<Result<Libusb, LoadError>> = OnceLock::new();

/// The library, loaded on first use.
pub(super) fn library() -> Result<&'static Libusb, &'static LoadError> {
    LIBUSB.get_or_init(Libusb::load).as_ref()
}

/// A libusb error code.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub(super) struct UsbError(pub(super) c_int);

impl UsbError {
    pub(super) fn to_io(self) -> io::Error {
        let kind = match self.0 {
            ERROR_TIMEOUT => io::ErrorKind::TimedOut,
            -4 | -5 => io::ErrorKind::NotConnected,
            -6 => io::ErrorKind::ResourceBusy,
            ERROR_ACCESS => io::ErrorKind::PermissionDenied,
            -10 => io::ErrorKind::Interrupted,
            _ => io::ErrorKind::Other,
        };
        let name = library()
            .ok()
            // SAFETY: libusb_error_name returns a static string for any code.
            .and_then(|lib| unsafe { dynlib::string((lib.libusb_error_name)(self.0)) })
            .unwrap_or_else(|| format!("libusb error {}", self.0));
        io::Error::new(kind, name)
    }
}

fn check(code: c_int) -> Result<c_int, UsbError> {
    if code < 0 {
        Err(UsbError(code))
    } else {
        Ok(code)
    }
}

/// A libusb context of our own (never the global default one, whose
/// failure modes are process-wide).
pub(super) struct Context {
    lib: &'static Libusb,
    raw: NonNull<c_void>,
}

// SAFETY: libusb contexts are thread-safe (libusb's documentation).
unsafe impl Send for Context {}

impl Drop for Context {
    fn drop(&mut self) {
        // SAFETY: our context; every handle opened on it was closed first
        // (a `Handle` owns its context and closes before dropping it).
        unsafe { (self.lib.libusb_exit)(self.raw.as_ptr()) }
    }
}

/// One device of a listing.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub(super) struct Listed {
    pub(super) vendor_id: u16,
    pub(super) product_id: u16,
    pub(super) bus: u8,
    pub(super) address: u8,
}

impl Context {
    pub(super) fn new(lib: &'static Libusb) -> Result<Self, UsbError> {
        let mut raw = ptr::null_mut();
        // SAFETY: an out slot for the new context.
        check(unsafe { (lib.libusb_init)(&raw mut raw) })?;
        NonNull::new(raw)
            .map(|raw| Self { lib, raw })
            .ok_or(UsbError(-99))
    }

    /// Calls `each` with every attached device (its listing and its raw
    /// pointer, valid only during the call) until one returns `Some`.
    fn with_devices<T>(
        &self,
        mut each: impl FnMut(Listed, *mut c_void) -> Option<T>,
    ) -> Result<Option<T>, UsbError> {
        let mut list = ptr::null_mut();
        // SAFETY: our context and an out slot; the list is freed below with
        // its devices unreferenced, after `each` has used them.
        let n = unsafe { (self.lib.libusb_get_device_list)(self.raw.as_ptr(), &raw mut list) };
        if n < 0 {
            return Err(UsbError(n as c_int));
        }
        let mut found = None;
        for i in 0..n as usize {
            // SAFETY: `list` holds `n` device pointers.
            let device = unsafe { *list.add(i) };
            let mut descriptor = DeviceDescriptor::default();
            // SAFETY: a listed device and a descriptor of libusb's layout.
            if unsafe { (self.lib.libusb_get_device_descriptor)(device, &raw mut descriptor) } < 0 {
                continue;
            }
            let listed = Listed {
                vendor_id: descriptor.id_vendor,
                product_id: descriptor.id_product,
                // SAFETY: a listed device.
                bus: unsafe { (self.lib.libusb_get_bus_number)(device) },
                // SAFETY: a listed device.
                address: unsafe { (self.lib.libusb_get_device_address)(device) },
            };
            if let Some(t) = each(listed, device) {
                found = Some(t);
                break;
            }
        }
        // SAFETY: the list libusb gave us; an opened handle keeps its own
        // reference to its device.
        unsafe { (self.lib.libusb_free_device_list)(list, 1) };
        Ok(found)
    }

    /// Every attached device.
    pub(super) fn devices(&self) -> Result<Vec<Listed>, UsbError> {
        let mut all = Vec::new();
        self.with_devices(|listed, _| {
            all.push(listed);
            None::<()>
        })?;
        Ok(all)
    }

    /// Opens the first device with these IDs; `Ok(None)` when none is attached.
    pub(super) fn open(self, vendor_id: u16, product_id: u16) -> Result<Option<Handle>, UsbError> {
        let lib = self.lib;
        let opened = self.with_devices(|listed, device| {
            if listed.vendor_id != vendor_id || listed.product_id != product_id {
                return None;
            }
            let mut raw = ptr::null_mut();
            // SAFETY: a listed device and an out slot for its handle.
            Some(check(unsafe { (lib.libusb_open)(device, &raw mut raw) }).map(|_| raw))
        })?;
        match opened {
            None => Ok(None),
            Some(Err(e)) => Err(e),
            Some(Ok(raw)) => Ok(NonNull::new(raw).map(|raw| Handle {
                raw,
                claimed: None,
                context: self,
            })),
        }
    }
}

/// An opened device, with the context it was opened on.
pub(super) struct Handle {
    raw: NonNull<c_void>,
    claimed: Option<c_int>,
    context: Context,
}

// SAFETY: libusb device handles may be used from any thread, one call at a
// time (`&mut self`).
unsafe impl Send for Handle {}

impl Drop for Handle {
    fn drop(&mut self) {
        let lib = self.context.lib;
        // SAFETY: our handle, released and closed once, before the context
        // (a field) is dropped after this body.
        unsafe {
            if let Some(interface) = self.claimed {
                (lib.libusb_release_interface)(self.raw.as_ptr(), interface);
            }
            (lib.libusb_close)(self.raw.as_ptr());
        }
    }
}

impl Handle {
    pub(super) fn set_auto_detach_kernel_driver(&mut self, enable: bool) -> Result<(), UsbError> {
        // SAFETY: our handle.
        check(unsafe {
            (self.context.lib.libusb_set_auto_detach_kernel_driver)(
                self.raw.as_ptr(),
                c_int::from(enable),
            )
        })
        .map(|_| ())
    }

    pub(super) fn claim_interface(&mut self, interface: u8) -> Result<(), UsbError> {
        let interface = c_int::from(interface);
        // SAFETY: our handle.
        check(unsafe { (self.context.lib.libusb_claim_interface)(self.raw.as_ptr(), interface) })?;
        self.claimed = Some(interface);
        Ok(())
    }

    /// A control transfer; OUT transfers send `data`, IN ones fill it.
    /// The bytes moved.
    pub(super) fn control(
        &mut self,
        request_type: u8,
        request: u8,
        data: &mut [u8],
        timeout: Duration,
    ) -> Result<usize, UsbError> {
        let length = u16::try_from(data.len()).map_err(|_| UsbError(-2))?;
        // 0 would mean "no timeout" to libusb.
        let timeout_ms = timeout.as_millis().clamp(1, u128::from(c_uint::MAX)) as c_uint;
        // SAFETY: our handle and a buffer of `length` bytes that libusb reads
        // (OUT) or writes (IN) within the call.
        let n = check(unsafe {
            (self.context.lib.libusb_control_transfer)(
                self.raw.as_ptr(),
                request_type,
                request,
                0,
                0,
                data.as_mut_ptr(),
                length,
                timeout_ms,
            )
        })?;
        Ok(n as usize)
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn the_descriptor_has_libusbs_layout() {
        assert_eq!(std::mem::size_of::<DeviceDescriptor>(), 18);
        assert_eq!(std::mem::offset_of!(DeviceDescriptor, id_vendor), 8);
        assert_eq!(
            std::mem::offset_of!(DeviceDescriptor, b_num_configurations),
            17
        );
    }
}
