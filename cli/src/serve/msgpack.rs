//! msgpack read in place: a [`Value`] borrows from the received message (strings, bytes and arrays
//! are slices of it), containers are walked when asked, and [`parse`] first proves the whole
//! message well-formed within [`Limits`] (depth, elements per container, values in all) without
//! allocating. A client cannot make the server build a tree of what it sent: a 60 MiB list of nils
//! is refused at its header, before any of it is read.
//!
//! [`Out`] is the other direction: the server's own small replies.

/// How much structure one message may have.
#[derive(Clone, Copy, Debug)]
pub struct Limits {
    /// Containers inside containers (the top-level map is depth 1).
    pub depth: usize,
    /// Elements of one list, or entries of one map.
    pub container: usize,
    /// Values in the whole message.
    pub values: usize,
}

impl Default for Limits {
    /// Far beyond what openpi and starVLA clients send (a handful of keys, arrays as bytes, a
    /// batch of examples), far below what could cost memory or time.
    fn default() -> Limits {
        Limits { depth: 16, container: 4096, values: 1 << 16 }
    }
}

/// One msgpack value, borrowing from the message.
#[derive(Clone, Copy, Debug)]
pub enum Value<'a> {
    Nil,
    Bool(bool),
    /// Any integer from 0 up.
    Uint(u64),
    /// A negative integer.
    Int(i64),
    Float(f64),
    /// A msgpack str: UTF-8 is checked when it is read as text ([`Value::as_str`]).
    Str(&'a [u8]),
    Bin(&'a [u8]),
    Array(Items<'a>),
    Map(Items<'a>),
    /// An extension value (its type and bytes are skipped: no request field is one).
    Ext,
}

/// The elements of a list (or the keys and values of a map, alternating), read one at a time.
#[derive(Clone, Copy, Debug)]
pub struct Items<'a> {
    rest: &'a [u8],
    left: usize,
    /// Entries: for a map, twice the values read.
    pub len: usize,
}

impl<'a> Iterator for Items<'a> {
    type Item = Value<'a>;
    fn next(&mut self) -> Option<Value<'a>> {
        if self.left == 0 {
            return None;
        }
        // `parse` walked the whole message before any `Items` was handed out, so reading again
        // cannot fail; ending the walk is the safe answer if it ever did.
        let (v, rest) = read(self.rest, usize::MAX).ok()?;
        self.rest = skip_contents(v, rest).ok()?;
        self.left -= 1;
        Some(v)
    }
}

impl<'a> Value<'a> {
    /// The value's type in words, for errors (never its contents: they are the client's).
    pub fn kind(&self) -> &'static str {
        match self {
            Value::Nil => "nil",
            Value::Bool(_) => "a boolean",
            Value::Uint(_) | Value::Int(_) => "an integer",
            Value::Float(_) => "a float",
            Value::Str(_) => "a string",
            Value::Bin(_) => "bytes",
            Value::Array(_) => "a list",
            Value::Map(_) => "a map",
            Value::Ext => "an extension value",
        }
    }

    /// A str's text; `Err` for a str that is not UTF-8, `Ok(None)` for any other type.
    pub fn as_str(&self) -> Result<Option<&'a str>, String> {
        match self {
            Value::Str(b) => std::str::from_utf8(b).map(Some).map_err(|_| "a string that is not valid UTF-8".into()),
            _ => Ok(None),
        }
    }

    pub fn as_f64(&self) -> Option<f64> {
        match *self {
            Value::Uint(u) => Some(u as f64),
            Value::Int(i) => Some(i as f64),
            Value::Float(f) => Some(f),
            _ => None,
        }
    }

    /// The value of `key` in a map (str and bin keys alike: openpi's arrays use bin markers).
    /// `None` when `self` is not a map or has no such key; a key that appears twice is an error,
    /// so no two readers of one message can see different values.
    pub fn get(&self, key: &str) -> Result<Option<Value<'a>>, String> {
        let Value::Map(items) = *self else { return Ok(None) };
        let mut found = None;
        let mut it = items;
        while let (Some(k), Some(v)) = (it.next(), it.next()) {
            let same = match k {
                Value::Str(b) | Value::Bin(b) => b == key.as_bytes(),
                _ => false,
            };
            if same {
                if found.is_some() {
                    return Err(format!("the key `{key}` appears twice in one map"));
                }
                found = Some(v);
            }
        }
        Ok(found)
    }
}

/// Read one whole message: a single value, well-formed within `limits`, nothing after it.
pub fn parse(bytes: &[u8], limits: Limits) -> Result<Value<'_>, String> {
    let mut values = 0usize;
    let (v, rest) = read(bytes, limits.container).map_err(|e| e.describe(bytes, "not a msgpack message"))?;
    let rest = check(v, rest, 1, &limits, &mut values).map_err(|e| e.describe(bytes, "not a msgpack message"))?;
    if !rest.is_empty() {
        return Err(format!("{} bytes after the msgpack value", rest.len()));
    }
    Ok(v)
}

/// Why a message was refused, and where.
enum Bad {
    /// Ends before the value does, at the bytes left then.
    Truncated(usize),
    /// Byte 0xc1, which msgpack never uses.
    Reserved(usize),
    /// A limit, in words.
    Limit(String),
}

impl Bad {
    fn describe(self, whole: &[u8], what: &str) -> String {
        match self {
            Bad::Truncated(left) => format!("{what}: it ends early (byte {})", whole.len() - left),
            Bad::Reserved(left) => format!("{what}: byte {} is 0xc1, never used by msgpack", whole.len() - left),
            Bad::Limit(m) => m,
        }
    }
}

/// Walk a container's contents (a scalar has none), checking every limit on the way.
fn check<'a>(
    v: Value<'a>,
    mut rest: &'a [u8],
    depth: usize,
    limits: &Limits,
    values: &mut usize,
) -> Result<&'a [u8], Bad> {
    *values += 1;
    if *values > limits.values {
        return Err(Bad::Limit(format!("a message of over {} values; requests carry arrays as bytes", limits.values)));
    }
    let n = match v {
        Value::Array(items) | Value::Map(items) => items.left,
        _ => return Ok(rest),
    };
    if depth > limits.depth {
        return Err(Bad::Limit(format!("containers nested over {} deep", limits.depth)));
    }
    for _ in 0..n {
        let (item, after) = read(rest, limits.container)?;
        rest = check(item, after, depth + 1, limits, values)?;
    }
    Ok(rest)
}

/// After `v` was read from a container's elements: the bytes after its contents. Only called on
/// messages `parse` accepted.
fn skip_contents<'a>(v: Value<'a>, mut rest: &'a [u8]) -> Result<&'a [u8], Bad> {
    if let Value::Array(items) | Value::Map(items) = v {
        for _ in 0..items.left {
            let (item, after) = read(rest, usize::MAX)?;
            rest = skip_contents(item, after)?;
        }
    }
    Ok(rest)
}

fn take(b: &[u8], n: usize) -> Result<(&[u8], &[u8]), Bad> {
    if b.len() < n {
        return Err(Bad::Truncated(b.len()));
    }
    Ok(b.split_at(n))
}

fn be(b: &[u8]) -> u64 {
    b.iter().fold(0u64, |acc, &x| acc << 8 | x as u64)
}

/// Read one value's header (and a str, bin or ext's bytes); a container's contents follow in the
/// returned rest. A container's length is refused above `container`, and above the bytes left
/// (each element takes at least one), before anything is allocated or walked.
fn read(b: &[u8], container: usize) -> Result<(Value<'_>, &[u8]), Bad> {
    let (&m, rest) = b.split_first().ok_or(Bad::Truncated(0))?;
    fn sized(rest: &[u8], width: usize) -> Result<(usize, &[u8]), Bad> {
        let (n, rest) = take(rest, width)?;
        Ok((be(n) as usize, rest))
    }
    fn bytes(rest: &[u8], width: usize) -> Result<(&[u8], &[u8]), Bad> {
        let (n, rest) = sized(rest, width)?;
        take(rest, n)
    }
    let seq = |rest, n: usize, map: bool| -> Result<(Value<'_>, &[u8]), Bad> {
        let what = if map { "a map of" } else { "a list of" };
        if n > container {
            return Err(Bad::Limit(format!("{what} {n} entries (at most {container})")));
        }
        let left = if map { n * 2 } else { n };
        if left > <[u8]>::len(rest) {
            return Err(Bad::Truncated(rest.len()));
        }
        let items = Items { rest, left, len: n };
        Ok((if map { Value::Map(items) } else { Value::Array(items) }, rest))
    };
    fn ext(rest: &[u8], len: usize) -> Result<(Value<'_>, &[u8]), Bad> {
        let (_type, rest) = take(rest, 1)?;
        let (_data, rest) = take(rest, len)?;
        Ok((Value::Ext, rest))
    }
    match m {
        0x00..=0x7f => Ok((Value::Uint(m as u64), rest)),
        0x80..=0x8f => seq(rest, (m & 0x0f) as usize, true),
        0x90..=0x9f => seq(rest, (m & 0x0f) as usize, false),
        0xa0..=0xbf => take(rest, (m & 0x1f) as usize).map(|(s, r)| (Value::Str(s), r)),
        0xc0 => Ok((Value::Nil, rest)),
        0xc1 => Err(Bad::Reserved(b.len())),
        0xc2 => Ok((Value::Bool(false), rest)),
        0xc3 => Ok((Value::Bool(true), rest)),
        0xc4 => bytes(rest, 1).map(|(s, r)| (Value::Bin(s), r)),
        0xc5 => bytes(rest, 2).map(|(s, r)| (Value::Bin(s), r)),
        0xc6 => bytes(rest, 4).map(|(s, r)| (Value::Bin(s), r)),
        0xc7 => sized(rest, 1).and_then(|(n, r)| ext(r, n)),
        0xc8 => sized(rest, 2).and_then(|(n, r)| ext(r, n)),
        0xc9 => sized(rest, 4).and_then(|(n, r)| ext(r, n)),
        0xca => take(rest, 4).map(|(x, r)| (Value::Float(f32::from_bits(be(x) as u32) as f64), r)),
        0xcb => take(rest, 8).map(|(x, r)| (Value::Float(f64::from_bits(be(x))), r)),
        0xcc => take(rest, 1).map(|(x, r)| (Value::Uint(be(x)), r)),
        0xcd => take(rest, 2).map(|(x, r)| (Value::Uint(be(x)), r)),
        0xce => take(rest, 4).map(|(x, r)| (Value::Uint(be(x)), r)),
        0xcf => take(rest, 8).map(|(x, r)| (Value::Uint(be(x)), r)),
        0xd0 => take(rest, 1).map(|(x, r)| (int(x[0] as i8 as i64), r)),
        0xd1 => take(rest, 2).map(|(x, r)| (int(be(x) as u16 as i16 as i64), r)),
        0xd2 => take(rest, 4).map(|(x, r)| (int(be(x) as u32 as i32 as i64), r)),
        0xd3 => take(rest, 8).map(|(x, r)| (int(be(x) as i64), r)),
        0xd4 => ext(rest, 1),
        0xd5 => ext(rest, 2),
        0xd6 => ext(rest, 4),
        0xd7 => ext(rest, 8),
        0xd8 => ext(rest, 16),
        0xd9 => bytes(rest, 1).map(|(s, r)| (Value::Str(s), r)),
        0xda => bytes(rest, 2).map(|(s, r)| (Value::Str(s), r)),
        0xdb => bytes(rest, 4).map(|(s, r)| (Value::Str(s), r)),
        0xdc => sized(rest, 2).and_then(|(n, r)| seq(r, n, false)),
        0xdd => sized(rest, 4).and_then(|(n, r)| seq(r, n, false)),
        0xde => sized(rest, 2).and_then(|(n, r)| seq(r, n, true)),
        0xdf => sized(rest, 4).and_then(|(n, r)| seq(r, n, true)),
        0xe0..=0xff => Ok((Value::Int(m as i8 as i64), rest)),
    }
}

/// A signed integer in its canonical variant (non-negative ones are `Uint`, whatever the encoding).
fn int<'a>(i: i64) -> Value<'a> {
    if i >= 0 {
        Value::Uint(i as u64)
    } else {
        Value::Int(i)
    }
}

/// A value the server writes.
#[derive(Clone, Debug)]
pub enum Out {
    Nil,
    Bool(bool),
    Uint(u64),
    Int(i64),
    Float(f64),
    Str(String),
    Bin(Vec<u8>),
    Array(Vec<Out>),
    Map(Vec<(Out, Out)>),
}

impl From<&str> for Out {
    fn from(s: &str) -> Out {
        Out::Str(s.to_string())
    }
}

impl From<String> for Out {
    fn from(s: String) -> Out {
        Out::Str(s)
    }
}

impl From<f64> for Out {
    fn from(f: f64) -> Out {
        Out::Float(f)
    }
}

impl From<bool> for Out {
    fn from(b: bool) -> Out {
        Out::Bool(b)
    }
}

impl From<usize> for Out {
    fn from(n: usize) -> Out {
        Out::Uint(n as u64)
    }
}

impl Out {
    /// A map with str keys.
    pub fn map(entries: Vec<(&str, Out)>) -> Out {
        Out::Map(entries.into_iter().map(|(k, v)| (Out::from(k), v)).collect())
    }

    pub fn strs(v: &[String]) -> Out {
        Out::Array(v.iter().map(|s| Out::from(s.as_str())).collect())
    }

    pub fn encode(&self) -> Vec<u8> {
        let mut out = Vec::new();
        self.write(&mut out);
        out
    }

    fn write(&self, out: &mut Vec<u8>) {
        match self {
            Out::Nil => out.push(0xc0),
            Out::Bool(b) => out.push(if *b { 0xc3 } else { 0xc2 }),
            Out::Uint(u) => match *u {
                0..=0x7f => out.push(*u as u8),
                0x80..=0xff => out.extend([0xcc, *u as u8]),
                0x100..=0xffff => header(out, 0xcd, *u, 2),
                0x1_0000..=0xffff_ffff => header(out, 0xce, *u, 4),
                _ => header(out, 0xcf, *u, 8),
            },
            Out::Int(i) if *i >= 0 => Out::Uint(*i as u64).write(out),
            Out::Int(i) if *i >= -32 => out.push(*i as i8 as u8),
            Out::Int(i) => header(out, 0xd3, *i as u64, 8),
            Out::Float(f) => header(out, 0xcb, f.to_bits(), 8),
            Out::Str(s) => {
                match s.len() {
                    n @ 0..=31 => out.push(0xa0 | n as u8),
                    n => sized(out, [0xd9, 0xda, 0xdb], n),
                }
                out.extend_from_slice(s.as_bytes());
            }
            Out::Bin(b) => {
                sized(out, [0xc4, 0xc5, 0xc6], b.len());
                out.extend_from_slice(b);
            }
            Out::Array(items) => {
                match items.len() {
                    n @ 0..=15 => out.push(0x90 | n as u8),
                    n => counted(out, [0xdc, 0xdd], n),
                }
                items.iter().for_each(|v| v.write(out));
            }
            Out::Map(entries) => {
                match entries.len() {
                    n @ 0..=15 => out.push(0x80 | n as u8),
                    n => counted(out, [0xde, 0xdf], n),
                }
                for (k, v) in entries {
                    k.write(out);
                    v.write(out);
                }
            }
        }
    }
}

fn header(out: &mut Vec<u8>, marker: u8, value: u64, width: usize) {
    out.push(marker);
    out.extend_from_slice(&value.to_be_bytes()[8 - width..]);
}

/// A length in the smallest of the 1-, 2- and 4-byte forms `markers` name.
fn sized(out: &mut Vec<u8>, markers: [u8; 3], n: usize) {
    match n {
        0..=0xff => header(out, markers[0], n as u64, 1),
        0x100..=0xffff => header(out, markers[1], n as u64, 2),
        _ => header(out, markers[2], n as u64, 4),
    }
}

/// A container's length in the 2- or 4-byte form (no 1-byte form exists for lists and maps).
fn counted(out: &mut Vec<u8>, markers: [u8; 2], n: usize) {
    if n <= 0xffff {
        header(out, markers[0], n as u64, 2)
    } else {
        header(out, markers[1], n as u64, 4)
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn parsed(bytes: &[u8]) -> Result<Value<'_>, String> {
        parse(bytes, Limits::default())
    }

    #[test]
    fn what_the_server_writes_it_reads_back() {
        let out = Out::map(vec![
            ("n", Out::Nil),
            ("t", Out::from(true)),
            ("small", Out::from(7usize)),
            ("big", Out::Uint(1 << 40)),
            ("neg", Out::Int(-5)),
            ("neg64", Out::Int(-(1 << 40))),
            ("x", Out::from(-2.5)),
            ("s", Out::from("é".repeat(40))),
            ("b", Out::Bin(vec![1; 300])),
            ("list", Out::Array((0..20).map(Out::from).collect())),
        ]);
        let bytes = out.encode();
        let v = parsed(&bytes).unwrap();
        assert!(matches!(v.get("n").unwrap(), Some(Value::Nil)));
        assert!(matches!(v.get("t").unwrap(), Some(Value::Bool(true))));
        assert!(matches!(v.get("small").unwrap(), Some(Value::Uint(7))));
        assert!(matches!(v.get("big").unwrap(), Some(Value::Uint(u)) if u == 1 << 40));
        assert!(matches!(v.get("neg").unwrap(), Some(Value::Int(-5))));
        assert!(matches!(v.get("neg64").unwrap(), Some(Value::Int(i)) if i == -(1 << 40)));
        assert_eq!(v.get("x").unwrap().and_then(|x| x.as_f64()), Some(-2.5));
        assert_eq!(v.get("s").unwrap().unwrap().as_str().unwrap(), Some("é".repeat(40).as_str()));
        assert!(matches!(v.get("b").unwrap(), Some(Value::Bin(b)) if b == [1; 300]));
        let Some(Value::Array(list)) = v.get("list").unwrap() else { panic!("no list") };
        let got: Vec<f64> = list.map(|x| x.as_f64().unwrap()).collect();
        assert_eq!(got, (0..20).map(|i| i as f64).collect::<Vec<_>>());
        assert!(v.get("absent").unwrap().is_none());
    }

    #[test]
    fn malformed_and_oversized_structure_is_refused_before_it_is_walked() {
        assert!(parsed(&[0x92, 0xc0]).unwrap_err().contains("ends early"), "a list missing an element");
        assert!(parsed(&[0xc1]).unwrap_err().contains("0xc1"));
        assert!(parsed(&[0xc0, 0xc0]).unwrap_err().contains("1 bytes after"));
        assert!(parsed(&[0xdb, 0xff, 0xff, 0xff, 0xff]).unwrap_err().contains("ends early"), "a 4 GiB string header");
        // A list header claiming more elements than bytes left, under the entry limit.
        assert!(parsed(&[0xdc, 0x0f, 0xff, 0xc0]).unwrap_err().contains("ends early"));
        let mut huge = vec![0xdd];
        huge.extend_from_slice(&u32::MAX.to_be_bytes());
        assert!(parsed(&huge).unwrap_err().contains("at most 4096"));
        let deep = [vec![0x91; 17], vec![0xc0]].concat();
        assert!(parsed(&deep).unwrap_err().contains("nested over 16"));
        let ok = [vec![0x91; 16], vec![0xc0]].concat();
        assert!(parsed(&ok).is_ok(), "16 levels are allowed");
        let tight = Limits { values: 10, ..Limits::default() };
        assert!(parse(&[0x9a, 0, 1, 2, 3, 4, 5, 6, 7, 8, 9], tight).unwrap_err().contains("over 10 values"));
        // The same key twice: which one a reader sees must not depend on the reader.
        let dup = Out::Map(vec![(Out::from("k"), Out::Nil), (Out::Bin(b"k".to_vec()), Out::from(true))]).encode();
        assert!(parsed(&dup).unwrap().get("k").unwrap_err().contains("twice"));
        let bad_utf8 = [0xa2, 0xff, 0xfe];
        assert!(parsed(&bad_utf8).unwrap().as_str().unwrap_err().contains("UTF-8"));
    }
}
