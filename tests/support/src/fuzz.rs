//! The fuzz driver the crates' fuzz targets share (loader/tests/fuzz.rs, models/tests/fuzz.rs): a
//! target is a plain entry point `fn(&[u8])` that must return — an error is fine — and never panic,
//! hang or allocate out of proportion, whatever the bytes. [`drive`] runs it on stable Rust:
//!
//! * every file of the committed corpus `tests/fixtures/fuzz/<target>/` as it is;
//! * then a seeded mutation loop over the corpus (bit flips, interesting integers, interesting
//!   numbers in place of digit runs, deleted, duplicated, repeated and inserted ranges,
//!   truncation): `FUZZ_CASES` cases per target (default 1500, what CI runs) from `FUZZ_SEED`
//!   (default 1). A case that panics is saved to `target/fuzz-failures/` and named; one that takes
//!   over 10 s fails too.
//!
//! (cargo-fuzz would need nightly and cargo-fuzz installed; these entry points are what its
//! `fuzz_target!` bodies would call.)

use std::path::{Path, PathBuf};
use std::time::{Duration, Instant};

/// The corpus folder of a target: `tests/fixtures/fuzz/<target>/`.
pub fn corpus_dir(target: &str) -> PathBuf {
    crate::fixture("fuzz").join(target)
}

/// splitmix64, so a run is reproducible from its seed.
struct Rng(u64);

impl Rng {
    fn next(&mut self) -> u64 {
        self.0 = self.0.wrapping_add(0x9E37_79B9_7F4A_7C15);
        let mut z = self.0;
        z = (z ^ (z >> 30)).wrapping_mul(0xBF58_476D_1CE4_E5B9);
        z = (z ^ (z >> 27)).wrapping_mul(0x94D0_49BB_1331_11EB);
        z ^ (z >> 31)
    }
    fn below(&mut self, n: usize) -> usize {
        (self.next() % n.max(1) as u64) as usize
    }
}

const INTERESTING: [u64; 12] =
    [0, 1, 0x7F, 0x80, 0xFF, 0x7FFF, 0xFFFF, 0x7FFF_FFFF, 0xFFFF_FFFF, 1 << 32, i64::MAX as u64, u64::MAX];
const NUMBERS: [&str; 10] =
    ["0", "-1", "1000000000", "18446744073709551615", "1e309", "-0", "NaN", "4294967296", "1.5", "999999999999999"];

/// One mutation of `seed`: 1 to 8 edits.
fn mutate(rng: &mut Rng, seed: &[u8]) -> Vec<u8> {
    let mut d = seed.to_vec();
    for _ in 0..1 + rng.below(8) {
        let len = d.len();
        match rng.below(9) {
            0 if len > 0 => {
                let i = rng.below(len);
                d[i] ^= 1 << rng.below(8);
            }
            1 if len > 0 => {
                let i = rng.below(len);
                d[i] = INTERESTING[rng.below(5)] as u8;
            }
            2 if len >= 8 => {
                let (i, v) = (rng.below(len - 7), INTERESTING[rng.below(INTERESTING.len())]);
                let n = [2, 4, 8][rng.below(3)];
                let bytes = if rng.below(2) == 0 { v.to_le_bytes() } else { v.to_be_bytes() };
                d[i..i + n].copy_from_slice(&bytes[..n]);
            }
            3 if len > 0 => {
                let (a, n) = (rng.below(len), 1 + rng.below(64));
                d.drain(a..(a + n).min(len));
            }
            4 if len > 0 => {
                let (a, n) = (rng.below(len), 1 + rng.below(256));
                let chunk: Vec<u8> = d[a..(a + n).min(len)].to_vec();
                let at = rng.below(len + 1);
                d.splice(at..at, chunk);
            }
            5 if len > 0 => d.truncate(rng.below(len)),
            6 => {
                let at = rng.below(len + 1);
                let junk: Vec<u8> = (0..1 + rng.below(16)).map(|_| rng.next() as u8).collect();
                d.splice(at..at, junk);
            }
            7 => {
                // A run of digits becomes an interesting number (sizes in JSON and pickles).
                let starts: Vec<usize> =
                    (0..len).filter(|&i| d[i].is_ascii_digit() && (i == 0 || !d[i - 1].is_ascii_digit())).collect();
                if let Some(&s) = starts.get(rng.below(starts.len().max(1))) {
                    let e = (s..len).find(|&i| !d[i].is_ascii_digit()).unwrap_or(len);
                    d.splice(s..e, NUMBERS[rng.below(NUMBERS.len())].bytes());
                }
            }
            _ => {
                // Repeat a range many times (long names, many scans, deep nesting).
                if len > 0 {
                    let (a, n) = (rng.below(len), 1 + rng.below(32));
                    let chunk: Vec<u8> = d[a..(a + n).min(len)].to_vec();
                    let times = 1 + rng.below(200);
                    let at = rng.below(len + 1);
                    d.splice(at..at, chunk.iter().copied().cycle().take(chunk.len() * times));
                }
            }
        }
    }
    d.truncate(1 << 20);
    d
}

fn env_usize(name: &str, default: usize) -> usize {
    std::env::var(name).ok().and_then(|v| v.parse().ok()).unwrap_or(default)
}

/// Replay the corpus, then the mutation loop; a panic names the target and where its input went.
pub fn drive(target: &str, f: fn(&[u8])) {
    let mut seeds: Vec<(String, Vec<u8>)> = std::fs::read_dir(corpus_dir(target))
        .unwrap_or_else(|e| panic!("corpus tests/fixtures/fuzz/{target}: {e}"))
        .map(|e| e.unwrap().path())
        .map(|p| (p.file_name().unwrap().to_string_lossy().into_owned(), std::fs::read(&p).unwrap()))
        .collect();
    seeds.sort();
    assert!(!seeds.is_empty(), "empty corpus for {target}");
    let run = |what: &str, data: &[u8]| {
        let t = Instant::now();
        if std::panic::catch_unwind(|| f(data)).is_err() {
            let dir = Path::new(env!("CARGO_MANIFEST_DIR")).join("../../target/fuzz-failures");
            std::fs::create_dir_all(&dir).unwrap();
            let file = dir.join(format!("{target}-{}.bin", what.replace(['/', ' '], "_")));
            std::fs::write(&file, data).unwrap();
            panic!("fuzz target {target} panicked on {what}; input saved to {}", file.display());
        }
        let took = t.elapsed();
        assert!(took < Duration::from_secs(10), "fuzz target {target} took {took:?} on {what}");
        took
    };
    for (name, data) in &seeds {
        run(&format!("corpus {name}"), data);
    }
    let (cases, seed) = (env_usize("FUZZ_CASES", 1500), env_usize("FUZZ_SEED", 1) as u64);
    let mut rng = Rng(seed ^ target.bytes().fold(0u64, |h, b| h.wrapping_mul(31).wrapping_add(b as u64)));
    let mut slowest = Duration::ZERO;
    let t0 = Instant::now();
    for case in 0..cases {
        let (_, base) = &seeds[rng.below(seeds.len())];
        let data = mutate(&mut rng, base);
        slowest = slowest.max(run(&format!("case {case} (seed {seed})"), &data));
    }
    eprintln!(
        "fuzz {target}: {} corpus files, {cases} mutations in {:?} (slowest {slowest:?})",
        seeds.len(),
        t0.elapsed()
    );
}
