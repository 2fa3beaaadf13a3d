//! `--json` output: each command describes its object with `#[derive(Serialize)]` structs (fields in
//! declaration order) and prints it with [`print`], one line of serde_json.
//!
//! Numbers: integers as they are; f64 values as serde_json writes them (the shortest decimal that
//! reads back as the same f64); f32 values through [`F32`], as the shortest decimal that reads back
//! as the same f32 (`0.1`, not `0.10000000149011612`). JSON has no NaN or infinity: a non-finite
//! value, f64 or f32, is written as `null`.

use serde::{Serialize, Serializer};

/// An f32 written with its shortest f32 decimal; `null` when it is not finite.
#[derive(Clone, Copy)]
pub struct F32(pub f32);

impl Serialize for F32 {
    fn serialize<S: Serializer>(&self, s: S) -> Result<S::Ok, S::Error> {
        if !self.0.is_finite() {
            return s.serialize_none();
        }
        // Display gives the shortest decimal that reads back as this f32; as an f64 it has at most
        // 9 significant digits, which serde_json writes back out unchanged.
        let v: f64 = self.0.to_string().parse().expect("a finite f32 displays as a decimal number");
        s.serialize_f64(v)
    }
}

/// Name–value pairs written as a JSON object in this order (for keys known only at run time, such
/// as GPU timing regions or adapter limits).
pub struct Fields<K, V>(pub Vec<(K, V)>);

impl<K: Serialize, V: Serialize> Serialize for Fields<K, V> {
    fn serialize<S: Serializer>(&self, s: S) -> Result<S::Ok, S::Error> {
        s.collect_map(self.0.iter().map(|(k, v)| (k, v)))
    }
}

/// Print `value` as one line of JSON on stdout.
pub fn print(value: &impl Serialize) -> Result<(), String> {
    let line = serde_json::to_string(value).map_err(|e| format!("writing JSON: {e}"))?;
    println!("{line}");
    Ok(())
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn floats_print_shortest_and_non_finite_as_null() {
        let v = (F32(0.1), F32(-2.5e-8), F32(3.0), F32(f32::NAN), F32(f32::INFINITY), 0.1f64, f64::NAN);
        assert_eq!(serde_json::to_string(&v).unwrap(), "[0.1,-2.5e-8,3.0,null,null,0.1,null]");
    }

    #[test]
    fn fields_keep_their_order() {
        let f = Fields(vec![("total", 1.5), ("vision", 0.25), ("adapter", 2.0)]);
        assert_eq!(serde_json::to_string(&f).unwrap(), r#"{"total":1.5,"vision":0.25,"adapter":2.0}"#);
    }

    #[test]
    fn every_f32_reads_back_exactly() {
        let mut bits = 0x3dcc_cccd_u32; // 0.1f32, then a spread of other patterns
        for _ in 0..100_000 {
            let x = f32::from_bits(bits);
            if x.is_finite() {
                let s = serde_json::to_string(&F32(x)).unwrap();
                let back: f64 = serde_json::from_str(&s).unwrap();
                assert_eq!((back as f32).to_bits(), x.to_bits(), "{x:e} printed as {s}");
            }
            bits = bits.wrapping_mul(0x9e37_79b9).wrapping_add(0x7f4a_7c15);
        }
    }
}
