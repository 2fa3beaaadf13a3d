//! What can go wrong decoding a JPEG, in the three kinds the caller acts on differently
//! ([`JpegError::Unsupported`]: decode it another way; `TooLarge`; `Invalid`), and the shorthands
//! the other files of the decoder return them with. Its own file because every stage reports
//! errors and none of them should depend on the driver for that.

use std::fmt;

/// Why a JPEG was not decoded.
#[derive(Clone, Debug, PartialEq, Eq)]
pub enum JpegError {
    /// A well-formed JPEG of a kind this decoder leaves to another one (lossless, arithmetic
    /// coding, 12-bit samples, CMYK/YCCK, sampling factors 3 or 4, a progressive image libjpeg
    /// would block-smooth).
    Unsupported(String),
    /// Larger than the `Limits` given to `decode_rgb` allow.
    TooLarge(String),
    /// Not a decodable JPEG: truncated, corrupt or malformed.
    Invalid(String),
}

impl fmt::Display for JpegError {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        match self {
            JpegError::Unsupported(m) => write!(f, "unsupported JPEG: {m}"),
            JpegError::TooLarge(m) => write!(f, "JPEG too large: {m}"),
            JpegError::Invalid(m) => write!(f, "invalid JPEG: {m}"),
        }
    }
}

impl std::error::Error for JpegError {}

pub(super) type Result<T> = std::result::Result<T, JpegError>;

pub(super) fn invalid<T>(msg: impl Into<String>) -> Result<T> {
    Err(JpegError::Invalid(msg.into()))
}

pub(super) fn unsupported<T>(msg: impl Into<String>) -> Result<T> {
    Err(JpegError::Unsupported(msg.into()))
}
