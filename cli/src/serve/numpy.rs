//! NumPy arrays over msgpack the way openpi's `msgpack_numpy` writes them: a map whose marker
//! keys are msgpack *bin* — `{b"__ndarray__": True, b"data": bytes, b"dtype": "<f4", b"shape": [..]}`,
//! and `{b"__npgeneric__": True, b"data": value, b"dtype": ".."}` for NumPy scalars.

use rmpv::Value;

/// An array received from a client: its dtype string (`|u1`, `<f4`, …), shape and raw bytes.
pub struct Array<'a> {
    pub dtype: &'a str,
    pub shape: Vec<usize>,
    pub data: &'a [u8],
}

/// The value of `key` in a msgpack map, matching str and bin keys alike.
pub fn get<'a>(map: &'a Value, key: &str) -> Option<&'a Value> {
    map.as_map()?.iter().find(|(k, _)| key_is(k, key)).map(|(_, v)| v)
}

fn key_is(k: &Value, key: &str) -> bool {
    match k {
        Value::String(s) => s.as_str() == Some(key),
        Value::Binary(b) => b.as_slice() == key.as_bytes(),
        _ => false,
    }
}

/// `v` as an array, if it is one (a scalar `__npgeneric__` is a 0-d array of its value).
pub fn as_array(v: &Value) -> Result<Option<Array<'_>>, String> {
    if get(v, "__ndarray__").is_none() {
        return Ok(None);
    }
    let dtype = get(v, "dtype").and_then(Value::as_str).ok_or("an __ndarray__ without a string `dtype`")?;
    let data = match get(v, "data") {
        Some(Value::Binary(b)) => b.as_slice(),
        _ => return Err("an __ndarray__ without binary `data`".into()),
    };
    let shape: Vec<usize> = match get(v, "shape") {
        Some(Value::Array(dims)) => dims
            .iter()
            .map(|d| d.as_u64().and_then(|d| usize::try_from(d).ok()).ok_or("a negative or non-integer dimension"))
            .collect::<Result<_, _>>()?,
        _ => return Err("an __ndarray__ without a `shape` list".into()),
    };
    let elems = shape.iter().try_fold(1usize, |n, &d| n.checked_mul(d)).ok_or("an array shape that overflows")?;
    let size = element_size(dtype).ok_or_else(|| format!("unsupported array dtype `{dtype}`"))?;
    if elems.checked_mul(size) != Some(data.len()) {
        return Err(format!("an array of shape {shape:?} and dtype {dtype} carries {} bytes", data.len()));
    }
    Ok(Some(Array { dtype, shape, data }))
}

/// Bytes per element of the dtypes the server reads.
fn element_size(dtype: &str) -> Option<usize> {
    Some(match dtype.trim_start_matches(['<', '>', '|', '=']) {
        "u1" | "i1" | "b1" => 1,
        "f2" | "u2" | "i2" => 2,
        "f4" | "u4" | "i4" => 4,
        "f8" | "u8" | "i8" => 8,
        _ => return None,
    })
}

/// A numeric array or list (or scalar) as f32 values, with its shape (lists are 1-D).
pub fn to_f32(v: &Value) -> Result<(Vec<f32>, Vec<usize>), String> {
    if let Some(a) = as_array(v)? {
        if a.dtype.starts_with('>') && !a.dtype.ends_with('1') {
            return Err(format!("big-endian arrays ({}) are not supported; send native little-endian", a.dtype));
        }
        let vals: Vec<f32> = match a.dtype.trim_start_matches(['<', '|', '=']) {
            "f4" => a.data.chunks_exact(4).map(|c| f32::from_le_bytes([c[0], c[1], c[2], c[3]])).collect(),
            "f8" => a.data.chunks_exact(8).map(|c| f64::from_le_bytes(c.try_into().expect("8 bytes")) as f32).collect(),
            "f2" => a.data.chunks_exact(2).map(|c| half::f16::from_le_bytes([c[0], c[1]]).to_f32()).collect(),
            "u1" => a.data.iter().map(|&b| b as f32).collect(),
            "i4" => a.data.chunks_exact(4).map(|c| i32::from_le_bytes([c[0], c[1], c[2], c[3]]) as f32).collect(),
            "i8" => a.data.chunks_exact(8).map(|c| i64::from_le_bytes(c.try_into().expect("8 bytes")) as f32).collect(),
            d => return Err(format!("a numeric array was expected, got dtype {d}")),
        };
        return Ok((vals, a.shape));
    }
    if get(v, "__npgeneric__").is_some() {
        let x = get(v, "data").and_then(Value::as_f64).ok_or("a NumPy scalar without a numeric value")?;
        return Ok((vec![x as f32], vec![]));
    }
    match v {
        Value::Array(items) => {
            let vals = items.iter().map(|x| x.as_f64().map(|f| f as f32)).collect::<Option<Vec<_>>>();
            let vals = vals.ok_or("a list of numbers was expected")?;
            let n = vals.len();
            Ok((vals, vec![n]))
        }
        x => x.as_f64().map(|f| (vec![f as f32], vec![])).ok_or_else(|| "a number or array was expected".to_string()),
    }
}

/// An f32 array, as `msgpack_numpy.pack_array` writes one.
pub fn f32_array(values: &[f32], shape: &[usize]) -> Value {
    let data: Vec<u8> = values.iter().flat_map(|v| v.to_le_bytes()).collect();
    Value::Map(vec![
        (Value::Binary(b"__ndarray__".to_vec()), Value::Boolean(true)),
        (Value::Binary(b"data".to_vec()), Value::Binary(data)),
        (Value::Binary(b"dtype".to_vec()), Value::from("<f4")),
        (Value::Binary(b"shape".to_vec()), Value::Array(shape.iter().map(|&d| Value::from(d as u64)).collect())),
    ])
}

/// A map with str keys.
pub fn map(entries: Vec<(&str, Value)>) -> Value {
    Value::Map(entries.into_iter().map(|(k, v)| (Value::from(k), v)).collect())
}

pub fn encode(v: &Value) -> Vec<u8> {
    let mut out = Vec::new();
    rmpv::encode::write_value(&mut out, v).expect("writing to a Vec cannot fail");
    out
}

/// Decode one msgpack value, refusing trailing bytes and nesting beyond `depth`.
pub fn decode(bytes: &[u8]) -> Result<Value, String> {
    let mut rd = bytes;
    let v = rmpv::decode::read_value_with_max_depth(&mut rd, 64).map_err(|e| format!("not a msgpack message: {e}"))?;
    if !rd.is_empty() {
        return Err(format!("{} bytes after the msgpack value", rd.len()));
    }
    Ok(v)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn arrays_round_trip_with_bin_marker_keys() {
        let v = f32_array(&[1.0, -2.5, 3.25, 0.0, 5.0, 6.0], &[2, 3]);
        let back = decode(&encode(&v)).unwrap();
        assert!(matches!(back.as_map().unwrap()[0].0, Value::Binary(_)), "marker keys are bin");
        let (vals, shape) = to_f32(&back).unwrap();
        assert_eq!((vals, shape), (vec![1.0, -2.5, 3.25, 0.0, 5.0, 6.0], vec![2, 3]));
    }

    #[test]
    fn bad_arrays_are_refused() {
        let mut v = f32_array(&[1.0, 2.0], &[3]);
        assert!(to_f32(&v).unwrap_err().contains("carries 8 bytes"));
        if let Value::Map(m) = &mut v {
            m[2].1 = Value::from("|O");
        }
        assert!(to_f32(&v).unwrap_err().contains("unsupported array dtype"));
        assert!(decode(&[0x92, 0xc0]).is_err(), "a truncated message");
        assert!(decode(&[0xc0, 0xc0]).unwrap_err().contains("after the msgpack value"));
        assert!(to_f32(&Value::from("text")).is_err());
    }
}
