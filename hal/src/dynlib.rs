//! System libraries opened at run time (`dlopen`), so that a default build
//! needs no `-dev` package: a backend whose library is missing says what to
//! install when it is used, instead of the build failing.
//!
//! [`dynamic_library!`] declares a table of C functions and loads every one
//! of them at once: a library that lacks a symbol is refused whole, with its
//! name, rather than failing later in the middle of a capture. The loaded
//! tables live for the process (`OnceLock`): these libraries keep global
//! state (GLib's type system, libusb's contexts) that must never be unloaded.
//!
//! Every backend's `unsafe` is confined to its own `ffi` module plus this
//! one; the rest of each backend is safe code over small owning wrappers.
#![allow(unsafe_code)]

use std::fmt;

/// Why a library could not be used.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct LoadError {
    /// The file names that were tried (`libaravis-0.8.so.0`).
    pub tried: Vec<&'static str>,
    /// The loader's own words for the first attempt.
    pub reason: String,
}

impl fmt::Display for LoadError {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        write!(
            f,
            "{} could not be loaded ({})",
            self.tried.join(" or "),
            self.reason
        )
    }
}

/// Opens the first of `files` that the dynamic loader finds.
pub(crate) fn open(files: &[&'static str]) -> Result<libloading::Library, LoadError> {
    let mut first_reason = None;
    for file in files {
        // SAFETY: these are system libraries whose initialisers are known to
        // be benign (GLib, libusb, libgphoto2 run no code that could race
        // with ours at load).
        match unsafe { libloading::Library::new(*file) } {
            Ok(library) => return Ok(library),
            Err(e) => {
                first_reason.get_or_insert_with(|| e.to_string());
            }
        }
    }
    Err(LoadError {
        tried: files.to_vec(),
        reason: first_reason.unwrap_or_default(),
    })
}

/// Declares `struct $name` holding one `unsafe extern "C"` function pointer
/// per declared function, and `$name::load()`, which opens the first of the
/// listed files and resolves every symbol. The signatures must be copied from
/// the library's C headers: nothing can check them.
macro_rules! dynamic_library {
    (
        $(#[$meta:meta])*
        $vis:vis struct $name:ident in [$($file:literal),+ $(,)?] {
            $( fn $f:ident ( $($arg:ident : $ty:ty),* $(,)? ) $(-> $ret:ty)? ; )*
        }
    ) => {
        $(#[$meta])*
        #[allow(non_snake_case, clippy::struct_field_names)]
        $vis struct $name {
            // Kept so that the pointers below stay valid (it is never dropped:
            // the table lives in a static).
            _library: libloading::Library,
            $( $f: unsafe extern "C" fn($($ty),*) $(-> $ret)?, )*
        }

        impl ::std::fmt::Debug for $name {
            fn fmt(&self, f: &mut ::std::fmt::Formatter<'_>) -> ::std::fmt::Result {
                f.debug_struct(stringify!($name)).finish_non_exhaustive()
            }
        }

        impl $name {
            /// The files tried, in order.
            pub(crate) const FILES: &'static [&'static str] = &[$($file),+];

            /// Opens the library and resolves every function of the table.
            pub(crate) fn load() -> Result<Self, $crate::dynlib::LoadError> {
                let library = $crate::dynlib::open(Self::FILES)?;
                // SAFETY: each pointer's type is the function's C declaration
                // (see the table), and the library outlives the pointers.
                unsafe {
                    Ok(Self {
                        $( $f: *library
                            .get::<unsafe extern "C" fn($($ty),*) $(-> $ret)?>(
                                concat!(stringify!($f), "\0").as_bytes(),
                            )
                            .map_err(|e| $crate::dynlib::LoadError {
                                tried: Self::FILES.to_vec(),
                                reason: format!("it lacks {}: {e}", stringify!($f)),
                            })?, )*
                        _library: library,
                    })
                }
            }
        }
    };
}
pub(crate) use dynamic_library;

/// Copies a C string the library owns; `None` for a null pointer.
///
/// # Safety
/// `s` is null or points at a NUL-terminated string that stays valid for
/// the call.
pub(crate) unsafe fn string(s: *const std::ffi::c_char) -> Option<String> {
    if s.is_null() {
        return None;
    }
    // SAFETY: non-null and NUL-terminated by the caller's contract.
    Some(
        unsafe { std::ffi::CStr::from_ptr(s) }
            .to_string_lossy()
            .into_owned(),
    )
}

#[cfg(test)]
mod tests {
    use super::*;

    dynamic_library! {
        /// libc's `strlen`, which every Linux process can load.
        struct Libc in ["libc.so.6"] {
            fn strlen(s: *const std::ffi::c_char) -> usize;
        }
    }

    dynamic_library! {
        #[allow(dead_code)]
        struct Missing in ["libwedgelight-no-such-library.so.0", "libwedgelight-nor-this.so"] {
            fn strlen(s: *const std::ffi::c_char) -> usize;
        }
    }

    dynamic_library! {
        #[allow(dead_code)]
        struct LacksSymbol in ["libc.so.6"] {
            fn wedgelight_no_such_function() -> i32;
        }
    }

    #[test]
    fn a_table_loads_and_calls() {
        let libc = Libc::load().expect("libc");
        // SAFETY: a NUL-terminated literal.
        let n = unsafe { (libc.strlen)(c"wedge".as_ptr()) };
        assert_eq!(n, 5);
    }

    #[test]
    fn a_missing_library_names_every_file_tried() {
        let e = Missing::load().expect_err("missing");
        let text = e.to_string();
        assert!(text.starts_with("libwedgelight-no-such-library.so.0 or libwedgelight-nor-this.so could not be loaded ("), "{text}");
    }

    #[test]
    fn a_missing_symbol_refuses_the_whole_table() {
        let e = LacksSymbol::load().expect_err("no symbol");
        assert!(
            e.reason.contains("wedgelight_no_such_function"),
            "{}",
            e.reason
        );
    }

    #[test]
    fn null_strings_are_none() {
        // SAFETY: null is allowed.
        assert_eq!(unsafe { string(std::ptr::null()) }, None);
        // SAFETY: a NUL-terminated literal.
        assert_eq!(
            unsafe { string(c"Mono8".as_ptr()) }.as_deref(),
            Some("Mono8")
        );
    }
}
