//! NumPy arrays over msgpack the way openpi's `msgpack_numpy` writes them: a map whose marker
//! keys are msgpack *bin* — `{b"__ndarray__": True, b"data": bytes, b"dtype": "<f4", b"shape": [..]}`.
//! An array's data stays a slice of the received message until a field converts it.

use super::msgpack::{Out, Value};

/// An array received from a client: its dtype string (`|u1`, `<f4`, …), shape and raw bytes.
pub struct Array<'a> {
    pub dtype: &'a str,
    pub shape: Vec<usize>,
    pub data: &'a [u8],
}

/// The most dimensions an array may have (the server reads vectors, matrices and images).
const MAX_DIMS: usize = 8;

/// `v` as an array, if it is a `__ndarray__` map.
pub fn as_array<'a>(v: &Value<'a>) -> Result<Option<Array<'a>>, String> {
    match v.get("__ndarray__")? {
        None => return Ok(None),
        Some(Value::Bool(true)) => {}
        Some(other) => return Err(format!("an `__ndarray__` marker of {}, not true", other.kind())),
    }
    let dtype = match v.get("dtype")? {
        Some(d) => d.as_str()?.ok_or_else(|| format!("an __ndarray__ whose `dtype` is {}, not a string", d.kind()))?,
        None => return Err("an __ndarray__ without a `dtype`".into()),
    };
    // NumPy's dtype strings are a few characters ("<f4", "|u1"); a longer one is never repeated
    // back in an error in full.
    if dtype.len() > 16 {
        return Err(format!("an __ndarray__ dtype of {} bytes (NumPy's are like `<f4`)", dtype.len()));
    }
    let data = match v.get("data")? {
        Some(Value::Bin(b)) => b,
        Some(other) => return Err(format!("an __ndarray__ whose `data` is {}, not bytes", other.kind())),
        None => return Err("an __ndarray__ without `data`".into()),
    };
    let shape: Vec<usize> = match v.get("shape")? {
        Some(Value::Array(dims)) if dims.len <= MAX_DIMS => dims
            .map(|d| match d {
                Value::Uint(d) => usize::try_from(d).map_err(|_| "a dimension that overflows"),
                _ => Err("a negative or non-integer dimension"),
            })
            .collect::<Result<_, _>>()?,
        Some(Value::Array(_)) => return Err(format!("an __ndarray__ of over {MAX_DIMS} dimensions")),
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

/// A floating-point array's values as f32, with its shape. Integer arrays are refused: a state or
/// noise sent as integers is a client's mistake, not something to round.
pub fn floats(a: &Array) -> Result<Vec<f32>, String> {
    if a.dtype.starts_with('>') {
        return Err(format!("big-endian arrays ({}) are not supported; send native little-endian", a.dtype));
    }
    Ok(match a.dtype.trim_start_matches(['<', '=']) {
        "f4" => a.data.chunks_exact(4).map(|c| f32::from_le_bytes([c[0], c[1], c[2], c[3]])).collect(),
        "f8" => a.data.chunks_exact(8).map(|c| f64::from_le_bytes(c.try_into().expect("8 bytes")) as f32).collect(),
        "f2" => a.data.chunks_exact(2).map(|c| half::f16::from_le_bytes([c[0], c[1]]).to_f32()).collect(),
        d => return Err(format!("a float array (float16, float32 or float64) was expected, got dtype {d}")),
    })
}

/// An f32 array, as `msgpack_numpy.pack_array` writes one.
pub fn f32_array(values: &[f32], shape: &[usize]) -> Out {
    let data: Vec<u8> = values.iter().flat_map(|v| v.to_le_bytes()).collect();
    Out::Map(vec![
        (Out::Bin(b"__ndarray__".to_vec()), Out::Bool(true)),
        (Out::Bin(b"data".to_vec()), Out::Bin(data)),
        (Out::Bin(b"dtype".to_vec()), Out::from("<f4")),
        (Out::Bin(b"shape".to_vec()), Out::Array(shape.iter().map(|&d| Out::from(d)).collect())),
    ])
}

#[cfg(test)]
mod tests {
    use super::super::msgpack::{parse, Limits};
    use super::*;

    fn array(v: &Out) -> Result<(Vec<f32>, Vec<usize>), String> {
        let bytes = v.encode();
        let v = parse(&bytes, Limits::default())?;
        let a = as_array(&v)?.ok_or("not an array")?;
        Ok((floats(&a)?, a.shape))
    }

    #[test]
    fn arrays_round_trip_with_bin_marker_keys() {
        let v = f32_array(&[1.0, -2.5, 3.25, 0.0, 5.0, 6.0], &[2, 3]);
        assert!(matches!(&v, Out::Map(m) if matches!(m[0].0, Out::Bin(_))), "marker keys are bin");
        assert_eq!(array(&v).unwrap(), (vec![1.0, -2.5, 3.25, 0.0, 5.0, 6.0], vec![2, 3]));
    }

    #[test]
    fn bad_arrays_are_refused() {
        let mut v = f32_array(&[1.0, 2.0], &[3]);
        assert!(array(&v).unwrap_err().contains("carries 8 bytes"));
        if let Out::Map(m) = &mut v {
            m[2].1 = Out::from("|O");
        }
        assert!(array(&v).unwrap_err().contains("unsupported array dtype"));
        if let Out::Map(m) = &mut v {
            m[2].1 = Out::from("<i4");
            m[3].1 = Out::Array(vec![Out::from(2usize)]);
        }
        assert!(array(&v).unwrap_err().contains("float array"), "integers are not a state");
        if let Out::Map(m) = &mut v {
            m[3].1 = Out::Array(vec![Out::from(1usize); 9]);
        }
        assert!(array(&v).unwrap_err().contains("dimensions"));
    }
}
