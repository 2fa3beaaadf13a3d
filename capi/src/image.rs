//! Image files for C programs that have no decoder: `wt_image_load` decodes a PNG or JPEG as the
//! CLI does (JPEG bit-exact to Pillow), so a C program and `worldtokens act` see the same pixels.

use crate::boundary::{guard, text, wt_error, Failure};
use crate::step::wt_view;
use std::path::Path;
use worldtokens_loader::Rgb8;

/// A decoded image (an opaque handle): read it with `wt_image_view`, free it with `wt_image_free`.
pub struct wt_image {
    rgb: Rgb8,
}

/// Decode a PNG or JPEG file into `*image`.
///
/// # Safety
/// `path` is NULL or NUL-terminated; `image` is NULL or writable; `error` is NULL or writable.
#[no_mangle]
pub unsafe extern "C" fn wt_image_load(
    path: *const std::ffi::c_char,
    image: *mut *mut wt_image,
    error: *mut *mut wt_error,
) -> crate::wt_status {
    guard(error, || {
        let path = unsafe { text(path, "path") }?;
        if image.is_null() {
            return Err(Failure::null("image (where the decoded image goes)"));
        }
        let rgb = Rgb8::open(Path::new(path)).map_err(|e| Failure::argument(e.to_string()))?;
        unsafe { *image = Box::into_raw(Box::new(wt_image { rgb })) };
        Ok(())
    })
}

/// The image's pixels as a view for `wt_step` (tightly packed rows), valid until the image is
/// freed. A NULL image gives a view of NULL data and zero size.
///
/// # Safety
/// `image` is NULL or an image this library returned and the caller has not freed.
#[no_mangle]
pub unsafe extern "C" fn wt_image_view(image: *const wt_image) -> wt_view {
    match unsafe { image.as_ref() } {
        Some(i) => wt_view {
            data: i.rgb.data.as_ptr(),
            height: i.rgb.height as u32,
            width: i.rgb.width as u32,
            row_stride: 3 * i.rgb.width,
        },
        None => wt_view { data: std::ptr::null(), height: 0, width: 0, row_stride: 0 },
    }
}

/// Free an image (NULL does nothing).
///
/// # Safety
/// `image` is NULL or an image this library returned, freed at most once.
#[no_mangle]
pub unsafe extern "C" fn wt_image_free(image: *mut wt_image) {
    if !image.is_null() {
        drop(unsafe { Box::from_raw(image) });
    }
}
