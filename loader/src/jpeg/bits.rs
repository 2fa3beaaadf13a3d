//! The byte stream under the marker segments: the marker search (with libjpeg's tolerance of
//! stray bytes and FF fill), used both between segments and at restart points, and the MSB-first
//! bit reader for entropy-coded data, which undoes FF 00 stuffing, supplies zero bits at a marker
//! or the end of the file as libjpeg does, and decodes Huffman symbols.

use super::huffman::{Huffman, LOOKUP_BITS};

/// The next marker at or after `p`, skipping stray bytes and FF fill bytes as libjpeg does:
/// (marker code, position just after it), or None at the end of the file.
pub(super) fn next_marker(d: &[u8], mut p: usize) -> Option<(u8, usize)> {
    loop {
        while p < d.len() && d[p] != 0xFF {
            p += 1;
        }
        while p < d.len() && d[p] == 0xFF {
            p += 1;
        }
        match d.get(p) {
            None => return None,
            Some(0) => p += 1, // a stuffed FF 00 outside a scan: skip it
            Some(&m) => return Some((m, p + 1)),
        }
    }
}

#[derive(Clone, Copy, PartialEq, Eq, Debug)]
pub(super) enum End {
    /// A marker (at `pos`) ends the segment.
    Marker,
    /// The file ends inside the segment.
    Eof,
}

/// MSB-first bit reader over entropy-coded bytes, undoing FF 00 stuffing. At a marker or the end
/// of the file it supplies zero bits, and notes whether any of them were actually consumed.
pub(super) struct Bits<'a> {
    data: &'a [u8],
    /// Next byte to load; at a marker, the position of its first FF.
    pub(super) pos: usize,
    /// Bit buffer, left-aligned: the next bit is bit 63.
    buf: u64,
    /// Bits in `buf`.
    nbits: u32,
    /// How many of those are real data (the rest are zero padding after `end`).
    real: u32,
    pub(super) end: Option<End>,
    /// Padding bits were consumed (libjpeg's "insufficient data").
    pub(super) overrun: bool,
}

impl<'a> Bits<'a> {
    pub(super) fn new(data: &'a [u8], pos: usize) -> Self {
        Bits { data, pos, buf: 0, nbits: 0, real: 0, end: None, overrun: false }
    }

    /// Load bytes until at least 57 bits are buffered.
    #[inline]
    fn fill(&mut self) {
        while self.nbits <= 56 {
            let byte = match self.data.get(self.pos) {
                Some(&b) if b != 0xFF && self.end.is_none() => {
                    self.pos += 1;
                    self.real += 8;
                    b
                }
                _ => self.special_byte(),
            };
            self.buf |= (byte as u64) << (56 - self.nbits);
            self.nbits += 8;
        }
    }

    /// The next byte where it is not plain data: FF 00 is a data FF, FF FF … are fill bytes,
    /// FF xx is a marker; at a marker or the end of the file, zero padding.
    #[cold]
    fn special_byte(&mut self) -> u8 {
        if self.end.is_some() {
            return 0;
        }
        if self.pos >= self.data.len() {
            self.end = Some(End::Eof);
            return 0;
        }
        let mut q = self.pos + 1;
        while self.data.get(q) == Some(&0xFF) {
            q += 1;
        }
        match self.data.get(q) {
            Some(0) => {
                self.pos = q + 1;
                self.real += 8;
                0xFF
            }
            Some(_) => {
                self.end = Some(End::Marker);
                0
            }
            None => {
                self.end = Some(End::Eof);
                0
            }
        }
    }

    #[inline]
    fn consume(&mut self, n: u32) {
        self.buf <<= n;
        self.nbits -= n;
        if n > self.real {
            self.overrun = true;
            self.real = 0;
        } else {
            self.real -= n;
        }
    }

    /// The next `n` (1..=16) bits as an unsigned value.
    #[inline]
    pub(super) fn bits(&mut self, n: u32) -> u32 {
        if self.nbits < n {
            self.fill();
        }
        let v = (self.buf >> (64 - n)) as u32;
        self.consume(n);
        v
    }

    /// `n` bits (0..=16) as a signed coefficient value (JPEG's EXTEND).
    #[inline]
    pub(super) fn receive_extend(&mut self, n: u32) -> i32 {
        if n == 0 {
            return 0;
        }
        let v = self.bits(n) as i32;
        if v < 1 << (n - 1) {
            v - (1 << n) + 1
        } else {
            v
        }
    }

    /// The next Huffman-coded symbol. A bit pattern that matches no code (corrupt data) reads as
    /// symbol 0 after 17 bits, as in libjpeg (which warns and goes on).
    #[inline]
    pub(super) fn decode(&mut self, t: &Huffman) -> u8 {
        if self.nbits < 17 {
            self.fill();
        }
        let e = t.lookup[(self.buf >> (64 - LOOKUP_BITS)) as usize];
        if e != 0 {
            self.consume((e >> 8) as u32);
            return e as u8;
        }
        let mut l = LOOKUP_BITS as usize + 1;
        let mut code = (self.buf >> (64 - l)) as i32;
        while code > t.maxcode[l] {
            l += 1;
            if l > 16 {
                self.consume(17);
                return 0;
            }
            code = (self.buf >> (64 - l)) as i32;
        }
        self.consume(l as u32);
        t.symbols[((code + t.valoffset[l]) & 0xFF) as usize]
    }
}
