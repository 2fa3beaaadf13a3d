//! `--json` output: each command describes its object with `#[derive(Serialize)]` structs (fields in
//! declaration order) and prints it with [`print`], one line of serde_json.
//!
//! Numbers: integers as they are; each float as the shortest decimal that reads back as the same
//! value in its own type, which serde_json does for f32 and f64 alike (an f32 0.1 prints `0.1`, not
//! the `0.10000000149011612` of its f64 widening, so f32 fields stay f32 in these structs). JSON has
//! no NaN or infinity: serde_json writes a non-finite float as `null`.

use serde::{Serialize, Serializer};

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
        let v = (0.1f32, -2.5e-8f32, 3.0f32, f32::NAN, f32::INFINITY, 0.1f64, f64::NAN);
        assert_eq!(serde_json::to_string(&v).unwrap(), "[0.1,-2.5e-8,3.0,null,null,0.1,null]");
    }

    #[test]
    fn fields_keep_their_order() {
        let f = Fields(vec![("total", 1.5), ("vision", 0.25), ("adapter", 2.0)]);
        assert_eq!(serde_json::to_string(&f).unwrap(), r#"{"total":1.5,"vision":0.25,"adapter":2.0}"#);
    }

    /// Read back as the CLI tests read it (an f64, then rounded to f32), a printed f32 is the same
    /// f32, checked on a spread of bit patterns (every exponent, subnormals included). The double
    /// rounding can miss by one ulp at rare values (with Rust's f32 display and a correctly rounded
    /// f64 parse, exactly ±7.038531e-26 among all finite f32); parsing straight to f32 never does.
    #[test]
    fn f32_values_read_back_exactly() {
        let mut bits = 0x3dcc_cccd_u32; // 0.1f32, then a spread of other patterns
        for _ in 0..100_000 {
            let x = f32::from_bits(bits);
            if x.is_finite() {
                let s = serde_json::to_string(&x).unwrap();
                let back: f64 = serde_json::from_str(&s).unwrap();
                assert_eq!((back as f32).to_bits(), x.to_bits(), "{x:e} printed as {s}");
            }
            bits = bits.wrapping_mul(0x9e37_79b9).wrapping_add(0x7f4a_7c15);
        }
    }
}
