//! The boundary to C: status codes, the error object, and the guard every entry point runs its
//! body in, which turns a failure or a caught panic into a status and a message, and the checks
//! that turn C's pointers and lengths into Rust references or an error.

use std::ffi::{c_char, CStr, CString};
use std::panic::{catch_unwind, AssertUnwindSafe};

/// What a call returned. Every function that can fail returns one; `WT_OK` is 0.
#[repr(C)]
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum wt_status {
    WT_OK = 0,
    /// A required pointer argument was NULL.
    WT_ERROR_NULL = 1,
    /// An argument is malformed on its own: text that is not UTF-8, a pointer with a length that
    /// cannot be a buffer, an image whose row stride is shorter than its row, an option out of range.
    WT_ERROR_ARGUMENT = 2,
    /// The request does not fit the policy: the number of views or their sizes, the state or the
    /// noise length, the instruction's length, an unknown dataset.
    WT_ERROR_INPUT = 3,
    /// The output buffer holds fewer floats than the chunk (action_horizon × action_dim).
    WT_ERROR_BUFFER_TOO_SMALL = 4,
    /// The package could not be loaded, or the engine or the device failed.
    WT_ERROR_RUNTIME = 5,
    /// The value asked for does not exist: a timing the adapter cannot measure, or no step yet.
    WT_ERROR_UNAVAILABLE = 6,
    /// A bug inside the library, caught at the boundary (a Rust panic). Close the handle.
    WT_ERROR_INTERNAL = 7,
}

/// A failure's status and message: returned through a function's `wt_error **error` argument
/// (when it is not NULL), read with `wt_error_message`, freed with `wt_error_free`.
pub struct wt_error {
    status: wt_status,
    message: CString,
}

/// The message of an error: one sentence or more that reads on its own. Valid until the error is
/// freed. NULL gives a static "(no error)".
///
/// # Safety
/// `error` is NULL or an error this library returned and the caller has not freed.
#[no_mangle]
pub unsafe extern "C" fn wt_error_message(error: *const wt_error) -> *const c_char {
    match unsafe { error.as_ref() } {
        Some(e) => e.message.as_ptr(),
        None => c"(no error)".as_ptr(),
    }
}

/// The status the failing call returned (`WT_OK` for NULL).
///
/// # Safety
/// `error` is NULL or an error this library returned and the caller has not freed.
#[no_mangle]
pub unsafe extern "C" fn wt_error_status(error: *const wt_error) -> wt_status {
    unsafe { error.as_ref() }.map_or(wt_status::WT_OK, |e| e.status)
}

/// Free an error (NULL is allowed and does nothing).
///
/// # Safety
/// `error` is NULL or an error this library returned, freed at most once.
#[no_mangle]
pub unsafe extern "C" fn wt_error_free(error: *mut wt_error) {
    if !error.is_null() {
        drop(unsafe { Box::from_raw(error) });
    }
}

/// Why a call fails, before it becomes a [`wt_error`].
#[derive(Debug)]
pub(crate) struct Failure {
    pub status: wt_status,
    pub message: String,
}

impl Failure {
    pub fn new(status: wt_status, message: impl Into<String>) -> Failure {
        Failure { status, message: message.into() }
    }

    pub fn null(what: &str) -> Failure {
        Failure::new(wt_status::WT_ERROR_NULL, format!("{what} is NULL; this argument is required"))
    }

    pub fn argument(message: impl Into<String>) -> Failure {
        Failure::new(wt_status::WT_ERROR_ARGUMENT, message)
    }
}

impl From<worldtokens_runtime::Error> for Failure {
    fn from(e: worldtokens_runtime::Error) -> Failure {
        let status = if e.is_input() { wt_status::WT_ERROR_INPUT } else { wt_status::WT_ERROR_RUNTIME };
        Failure::new(status, e.to_string())
    }
}

/// Run an entry point's body: its failure, or a panic, becomes the returned status and, when
/// `error` is not NULL, a new [`wt_error`] in `*error` (left untouched on success).
pub(crate) fn guard(error: *mut *mut wt_error, body: impl FnOnce() -> Result<(), Failure>) -> wt_status {
    let failure = match catch_unwind(AssertUnwindSafe(body)) {
        Ok(Ok(())) => return wt_status::WT_OK,
        Ok(Err(f)) => f,
        Err(panic) => {
            let what = panic
                .downcast_ref::<&str>()
                .map(|s| s.to_string())
                .or_else(|| panic.downcast_ref::<String>().cloned())
                .unwrap_or_else(|| "a panic without a message".into());
            Failure::new(
                wt_status::WT_ERROR_INTERNAL,
                format!("internal error in libworldtokens (please report it): {what}"),
            )
        }
    };
    let status = failure.status;
    if !error.is_null() {
        // A message with a NUL inside would end early in C; none of ours has one, but a path or
        // an instruction quoted in a message might.
        let message = CString::new(failure.message.replace('\0', "\\0")).unwrap_or_default();
        let boxed = Box::into_raw(Box::new(wt_error { status, message }));
        // SAFETY: the caller passes NULL or a pointer to writable storage for one pointer.
        unsafe { *error = boxed };
    }
    status
}

/// A reference from a pointer the caller must give.
///
/// # Safety
/// `p` is NULL or points to a valid `T` for `'a`.
pub(crate) unsafe fn required<'a, T>(p: *const T, what: &str) -> Result<&'a T, Failure> {
    unsafe { p.as_ref() }.ok_or_else(|| Failure::null(what))
}

/// A UTF-8 string from a NUL-terminated pointer the caller must give.
///
/// # Safety
/// `p` is NULL or a NUL-terminated string valid for `'a`.
pub(crate) unsafe fn text<'a>(p: *const c_char, what: &str) -> Result<&'a str, Failure> {
    if p.is_null() {
        return Err(Failure::null(what));
    }
    let bytes = unsafe { CStr::from_ptr(p) };
    bytes.to_str().map_err(|e| {
        Failure::argument(format!("{what} is not valid UTF-8 (at byte {}); pass UTF-8 text", e.valid_up_to()))
    })
}

/// An optional UTF-8 string: NULL is `None`.
///
/// # Safety
/// As [`text`].
pub(crate) unsafe fn optional_text<'a>(p: *const c_char, what: &str) -> Result<Option<&'a str>, Failure> {
    if p.is_null() {
        Ok(None)
    } else {
        unsafe { text(p, what) }.map(Some)
    }
}

/// A slice from a pointer and a length. An empty slice may have any pointer, NULL included; a
/// non-empty one needs a pointer, and a length whose bytes can be an allocation.
///
/// # Safety
/// When `len > 0`, `p` is NULL or points to `len` valid `T`s for `'a`.
pub(crate) unsafe fn slice<'a, T>(p: *const T, len: usize, what: &str) -> Result<&'a [T], Failure> {
    if len == 0 {
        return Ok(&[]);
    }
    if p.is_null() {
        return Err(Failure::null(&format!("{what} (with length {len})")));
    }
    if len.checked_mul(std::mem::size_of::<T>()).is_none_or(|b| b > isize::MAX as usize) {
        return Err(Failure::argument(format!("{what} has length {len}, more than any buffer can hold")));
    }
    Ok(unsafe { std::slice::from_raw_parts(p, len) })
}

/// A NUL-terminated copy of a string for a getter to return (a NUL inside becomes "\0").
pub(crate) fn c_string(s: &str) -> CString {
    CString::new(s.replace('\0', "\\0")).unwrap_or_default()
}

#[cfg(test)]
mod tests {
    use super::*;

    /// The one failure C cannot provoke: a panic inside an entry point is caught, and comes back
    /// as `WT_ERROR_INTERNAL` with its message, not as an unwind into C.
    #[test]
    fn a_panic_becomes_an_internal_error_with_its_message() {
        let mut error: *mut wt_error = std::ptr::null_mut();
        let status = guard(&mut error, || panic!("index 3 out of range"));
        assert_eq!(status, wt_status::WT_ERROR_INTERNAL);
        let message = unsafe { CStr::from_ptr(wt_error_message(error)) }.to_str().unwrap().to_string();
        assert!(message.contains("internal error") && message.contains("index 3 out of range"), "{message}");
        assert_eq!(unsafe { wt_error_status(error) }, wt_status::WT_ERROR_INTERNAL);
        unsafe { wt_error_free(error) };
        // A NULL error pointer: the status alone; a success leaves `*error` untouched.
        assert_eq!(guard(std::ptr::null_mut(), || panic!("again")), wt_status::WT_ERROR_INTERNAL);
        let mut untouched: *mut wt_error = std::ptr::null_mut();
        assert_eq!(guard(&mut untouched, || Ok(())), wt_status::WT_OK);
        assert!(untouched.is_null());
    }
}
