//! The `.pt` reader against real `torch.save` output (fixtures from tests/fixtures/generate_pt.py,
//! torch 2.5.1), against hostile pickles that must be refused without running anything, and against
//! archives built here: ZIP64 (in memory and, sparse, beyond 4 GiB), compressed entries, truncated and
//! mutated files, which must give errors and never panics.

use std::borrow::Cow;
use std::path::{Path, PathBuf};
use worldtokens_loader::{LoadError, PtArchive, PtDtype};

fn fixture(name: &str) -> PathBuf {
    Path::new(env!("CARGO_MANIFEST_DIR")).join("../tests/fixtures/pt").join(name)
}

fn tmp(name: &str) -> PathBuf {
    let d = std::env::temp_dir().join(format!("worldtokens-loader-pt-{}-{name}", std::process::id()));
    let _ = std::fs::remove_dir_all(&d);
    std::fs::create_dir_all(&d).unwrap();
    d
}

fn message(e: LoadError) -> String {
    match e {
        LoadError::Checkpoint(m) => m,
        other => panic!("expected a checkpoint error, got {other:?}"),
    }
}

/// Opens `bytes` written to `path`; on success every tensor's data is read too, so a bad extent
/// would show as a panic here.
fn open_bytes(path: &Path, bytes: &[u8]) -> Result<PtArchive, String> {
    std::fs::write(path, bytes).unwrap();
    let a = PtArchive::open(path).map_err(message)?;
    for t in a.tensors() {
        let d = a.data(t).map_err(message)?;
        assert_eq!(d.len(), t.nbytes(), "{}", t.name);
    }
    Ok(a)
}

fn unhex(s: &str) -> Vec<u8> {
    (0..s.len()).step_by(2).map(|i| u8::from_str_radix(&s[i..i + 2], 16).unwrap()).collect()
}

// ---------------------------------------------------------------------------------------------
// Real torch output

fn check_against_torch(file: &str) {
    let a = PtArchive::open(&fixture(file)).unwrap();
    let json: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(fixture("state_dict.json")).unwrap()).unwrap();
    let want = json["tensors"].as_array().unwrap();
    let names: Vec<&str> = a.tensors().iter().map(|t| t.name.as_str()).collect();
    let want_names: Vec<&str> = want.iter().map(|w| w["name"].as_str().unwrap()).collect();
    assert_eq!(names, want_names, "{file}: names in pickle order");
    for (t, w) in a.tensors().iter().zip(want) {
        assert_eq!(t.dtype.name(), w["dtype"].as_str().unwrap(), "{file}: {}", t.name);
        let shape: Vec<usize> = w["shape"].as_array().unwrap().iter().map(|v| v.as_u64().unwrap() as usize).collect();
        assert_eq!(t.shape, shape, "{file}: {}", t.name);
        let contiguous = w["contiguous"].as_bool().unwrap();
        assert_eq!(t.is_contiguous(), contiguous, "{file}: {}", t.name);
        let data = a.data(t).unwrap();
        assert_eq!(matches!(data, Cow::Borrowed(_)), contiguous, "{file}: {} borrowed iff contiguous", t.name);
        assert_eq!(*data, unhex(w["hex"].as_str().unwrap()), "{file}: {} bytes", t.name);
        assert_eq!(data.len(), t.nbytes());
    }
    let other: Vec<(String, String)> = json["other_entries"]
        .as_array()
        .unwrap()
        .iter()
        .map(|o| (o[0].as_str().unwrap().to_string(), o[1].as_str().unwrap().to_string()))
        .collect();
    assert_eq!(a.other_entries(), other.as_slice(), "{file}");
}

#[test]
fn state_dict_matches_torch_bit_for_bit() {
    check_against_torch("state_dict.pt");
}

#[test]
fn protocol_4_file_object_save_matches_torch() {
    // FRAME, MEMOIZE, SHORT_BINUNICODE, STACK_GLOBAL, and the folder `archive/`.
    check_against_torch("legacy_protocol.pt");
}

#[test]
fn views_and_tied_weights() {
    let a = PtArchive::open(&fixture("state_dict.pt")).unwrap();
    let f32s = |name: &str| -> Vec<f32> {
        let t = a.get(name).unwrap();
        assert_eq!(t.dtype, PtDtype::F32);
        a.data(t).unwrap().chunks_exact(4).map(|c| f32::from_le_bytes(c.try_into().unwrap())).collect()
    };
    // base = arange(24).reshape(4, 6); transposed = base.t(); sliced = base[1:3, 2:5]; row_view = base[2:].
    let want: Vec<f32> = (0..6).flat_map(|i| (0..4).map(move |j| (j * 6 + i) as f32)).collect();
    assert_eq!(f32s("transposed"), want);
    assert_eq!(f32s("sliced"), [8.0, 9.0, 10.0, 14.0, 15.0, 16.0]);
    assert_eq!(f32s("row_view"), (12..24).map(|v| v as f32).collect::<Vec<_>>());
    assert_eq!(f32s("expanded"), [0.0, 1.0, 2.0, 0.0, 1.0, 2.0]);
    // Tied weights: one storage, so both borrow the very same bytes of the mapping.
    let (e, l) = (a.get("embed_tokens.weight").unwrap(), a.get("lm_head.weight").unwrap());
    assert_eq!(a.data(e).unwrap().as_ptr(), a.data(l).unwrap().as_ptr());
    let s = a.get("scalar").unwrap();
    assert!(s.shape.is_empty() && s.numel() == 1);
    assert_eq!(a.get("empty").unwrap().nbytes(), 0);
    assert!(a.data(a.get("empty").unwrap()).unwrap().is_empty());
    assert_eq!(PtDtype::BF16.size(), 2);
    assert_eq!(PtDtype::Bool.name(), "bool");
}

// ---------------------------------------------------------------------------------------------
// Hostile pickles

/// The path that the evil fixtures' command would create.
const MARKER: &str = "/tmp/worldtokens_pt_pwned";

#[test]
fn evil_fixtures_are_refused_and_nothing_runs() {
    let _ = std::fs::remove_file(MARKER);
    for (file, global) in [("evil.pt", "posix.system"), ("evil_builtins.pt", "builtins.eval")] {
        let e = message(PtArchive::open(&fixture(file)).unwrap_err());
        assert!(e.contains(file), "{e}");
        assert!(e.contains(&format!("asks to call `{global}`, which could run code")), "{e}");
        assert!(e.contains("weights_only=True"), "{e}");
    }
    assert!(!Path::new(MARKER).exists(), "a refused pickle must not have run its command");
}

// A tiny pickle writer, to build what torch writes and what an attacker might.

fn s(x: &str) -> Vec<u8> {
    [&b"X"[..], &(x.len() as u32).to_le_bytes(), x.as_bytes()].concat()
}

fn int(i: i64) -> Vec<u8> {
    match i32::try_from(i) {
        Ok(v) => [&b"J"[..], &v.to_le_bytes()].concat(),
        Err(_) => [&[0x8a, 8][..], &i.to_le_bytes()].concat(),
    }
}

fn global(module: &str, name: &str) -> Vec<u8> {
    format!("c{module}\n{name}\n").into_bytes()
}

fn tuple(items: &[Vec<u8>]) -> Vec<u8> {
    [&b"("[..], &items.concat(), b"t"].concat()
}

fn ints(v: &[i64]) -> Vec<u8> {
    tuple(&v.iter().map(|&i| int(i)).collect::<Vec<_>>())
}

/// `_rebuild_tensor_v2(persistent_load(('storage', torch.<ty>, key, 'cpu', numel)), offset, size, stride,
/// False, OrderedDict())`, as torch writes it.
fn tensor(ty: &str, key: &str, numel: i64, offset: i64, size: &[i64], stride: &[i64]) -> Vec<u8> {
    let pid = tuple(&[s("storage"), global("torch", ty), s(key), s("cpu"), int(numel)]);
    let hooks = [global("collections", "OrderedDict"), b")R".to_vec()].concat();
    let args = [pid, b"Q".to_vec(), int(offset), ints(size), ints(stride), b"\x89".to_vec(), hooks].concat();
    [global("torch._utils", "_rebuild_tensor_v2"), b"(".to_vec(), args, b"tR".to_vec()].concat()
}

fn dict(items: &[(&str, Vec<u8>)]) -> Vec<u8> {
    let body: Vec<u8> = items.iter().flat_map(|(k, v)| [s(k), v.clone()].concat()).collect();
    [&b"}("[..], &body, b"u"].concat()
}

fn pickle(body: &[u8]) -> Vec<u8> {
    [&b"\x80\x02"[..], body, b"."].concat()
}

fn f32_bytes(v: &[f32]) -> Vec<u8> {
    v.iter().flat_map(|x| x.to_le_bytes()).collect()
}

// A tiny zip writer: stored entries, torch-like padding in the local extra field, optionally ZIP64
// everywhere (all 32-bit fields saturated, the values in extra fields and the ZIP64 EOCD records).

struct Entry {
    name: String,
    data: Vec<u8>,
    method: u16,
    /// Place the local header at this offset (a hole before it), for the > 4 GiB test.
    at: Option<u64>,
}

fn entry(name: &str, data: &[u8]) -> Entry {
    Entry { name: name.to_string(), data: data.to_vec(), method: 0, at: None }
}

/// The archive as (offset, bytes) chunks, in order.
fn build_zip(entries: &[Entry], zip64: bool) -> Vec<(u64, Vec<u8>)> {
    let mut chunks = Vec::new();
    let mut cd = Vec::new();
    let mut pos = 0u64;
    let sat32 = |v: u64| if zip64 { 0xFFFF_FFFFu32 } else { u32::try_from(v).unwrap() };
    for e in entries {
        if let Some(at) = e.at {
            assert!(at >= pos);
            pos = at;
        }
        let len = e.data.len() as u64;
        let mut extra = Vec::new();
        if zip64 {
            extra.extend_from_slice(&1u16.to_le_bytes());
            extra.extend_from_slice(&16u16.to_le_bytes());
            extra.extend_from_slice(&len.to_le_bytes());
            extra.extend_from_slice(&len.to_le_bytes());
        }
        // torch's alignment padding ("FB" field); a reader must use the local header's own lengths.
        extra.extend_from_slice(&[b'F', b'B', 5, 0, b'Z', b'Z', b'Z', b'Z', b'Z']);
        let mut h = Vec::new();
        h.extend_from_slice(&0x0403_4b50u32.to_le_bytes());
        h.extend_from_slice(&[45, 0, 0, 8]); // version needed, flags (UTF-8)
        h.extend_from_slice(&e.method.to_le_bytes());
        h.extend_from_slice(&[0; 8]); // time, date, crc
        h.extend_from_slice(&sat32(len).to_le_bytes());
        h.extend_from_slice(&sat32(len).to_le_bytes());
        h.extend_from_slice(&(e.name.len() as u16).to_le_bytes());
        h.extend_from_slice(&(extra.len() as u16).to_le_bytes());
        h.extend_from_slice(e.name.as_bytes());
        h.extend_from_slice(&extra);
        h.extend_from_slice(&e.data);

        let mut cextra = Vec::new();
        if zip64 {
            cextra.extend_from_slice(&1u16.to_le_bytes());
            cextra.extend_from_slice(&24u16.to_le_bytes());
            cextra.extend_from_slice(&len.to_le_bytes());
            cextra.extend_from_slice(&len.to_le_bytes());
            cextra.extend_from_slice(&pos.to_le_bytes());
        }
        cd.extend_from_slice(&0x0201_4b50u32.to_le_bytes());
        cd.extend_from_slice(&[45, 3, 45, 0, 0, 8]); // made by, needed, flags
        cd.extend_from_slice(&e.method.to_le_bytes());
        cd.extend_from_slice(&[0; 8]);
        cd.extend_from_slice(&sat32(len).to_le_bytes());
        cd.extend_from_slice(&sat32(len).to_le_bytes());
        cd.extend_from_slice(&(e.name.len() as u16).to_le_bytes());
        cd.extend_from_slice(&(cextra.len() as u16).to_le_bytes());
        cd.extend_from_slice(&[0; 10]); // comment length, disk, attributes
        cd.extend_from_slice(&(if zip64 { 0xFFFF_FFFF } else { pos as u32 }).to_le_bytes());
        cd.extend_from_slice(e.name.as_bytes());
        cd.extend_from_slice(&cextra);
        let n = h.len() as u64;
        chunks.push((pos, h));
        pos += n;
    }
    let (cd_offset, cd_size, count) = (pos, cd.len() as u64, entries.len() as u64);
    let mut tail = cd;
    if zip64 {
        let eocd64 = cd_offset + cd_size;
        tail.extend_from_slice(&0x0606_4b50u32.to_le_bytes());
        tail.extend_from_slice(&44u64.to_le_bytes());
        tail.extend_from_slice(&[45, 3, 45, 0, 0, 0, 0, 0, 0, 0, 0, 0]);
        tail.extend_from_slice(&count.to_le_bytes());
        tail.extend_from_slice(&count.to_le_bytes());
        tail.extend_from_slice(&cd_size.to_le_bytes());
        tail.extend_from_slice(&cd_offset.to_le_bytes());
        tail.extend_from_slice(&0x0706_4b50u32.to_le_bytes());
        tail.extend_from_slice(&0u32.to_le_bytes());
        tail.extend_from_slice(&eocd64.to_le_bytes());
        tail.extend_from_slice(&1u32.to_le_bytes());
    }
    tail.extend_from_slice(&0x0605_4b50u32.to_le_bytes());
    tail.extend_from_slice(&[0; 4]);
    let count16 = if zip64 { 0xFFFF } else { count as u16 };
    tail.extend_from_slice(&count16.to_le_bytes());
    tail.extend_from_slice(&count16.to_le_bytes());
    tail.extend_from_slice(&sat32(cd_size).to_le_bytes());
    tail.extend_from_slice(&sat32(cd_offset).to_le_bytes());
    tail.extend_from_slice(&[0, 0]);
    chunks.push((pos, tail));
    chunks
}

fn zip_bytes(entries: &[Entry], zip64: bool) -> Vec<u8> {
    let mut out = Vec::new();
    for (at, c) in build_zip(entries, zip64) {
        assert_eq!(at, out.len() as u64);
        out.extend_from_slice(&c);
    }
    out
}

/// An `archive/` checkpoint with this pickle and these storages.
fn checkpoint(pkl: &[u8], storages: &[(&str, &[u8])], zip64: bool) -> Vec<u8> {
    let mut e = vec![entry("archive/data.pkl", pkl), entry("archive/byteorder", b"little")];
    e.extend(storages.iter().map(|(k, d)| entry(&format!("archive/data/{k}"), d)));
    e.push(entry("archive/version", b"3\n"));
    zip_bytes(&e, zip64)
}

/// The stored records of a real torch zip, read naively (torch writes no comment, no ZIP64 here).
fn stored_records(zip: &[u8]) -> Vec<(String, Vec<u8>)> {
    let u16_ = |at: usize| u16::from_le_bytes([zip[at], zip[at + 1]]) as usize;
    let u32_ = |at: usize| u32::from_le_bytes(zip[at..at + 4].try_into().unwrap()) as usize;
    let eocd = zip.len() - 22;
    assert_eq!(u32_(eocd), 0x0605_4b50);
    let mut at = u32_(eocd + 16);
    let mut out = Vec::new();
    for _ in 0..u16_(eocd + 10) {
        let (nl, xl, cl) = (u16_(at + 28), u16_(at + 30), u16_(at + 32));
        let name = String::from_utf8(zip[at + 46..at + 46 + nl].to_vec()).unwrap();
        let (size, local) = (u32_(at + 20), u32_(at + 42));
        let start = local + 30 + u16_(local + 26) + u16_(local + 28);
        out.push((name, zip[start..start + size].to_vec()));
        at += 46 + nl + xl + cl;
    }
    out
}

#[test]
fn handmade_checkpoint_reads() {
    let dir = tmp("handmade");
    let w = f32_bytes(&[1.0, 2.0, 3.0, 4.0, 5.0, 6.0]);
    let body = dict(&[
        ("w", tensor("FloatStorage", "0", 6, 0, &[2, 3], &[3, 1])),
        ("wt", tensor("FloatStorage", "0", 6, 1, &[2, 2], &[1, 3])),
        ("big", int(1 << 40)),
        ("neg", [&[0x8a, 1][..], &[0xFF]].concat()),
        ("bytes", [global("_codecs", "encode"), tuple(&[s("ab\u{e9}"), s("latin1")]), b"R".to_vec()].concat()),
        ("empty", b"]".to_vec()),
        ("by_dtype", tensor("float32", "0", 6, 5, &[1], &[1])),
    ]);
    let a = open_bytes(&dir.join("x.pt"), &checkpoint(&pickle(&body), &[("0", &w)], false)).unwrap();
    assert_eq!(a.tensors().iter().map(|t| t.name.as_str()).collect::<Vec<_>>(), ["w", "wt", "by_dtype"]);
    assert_eq!(*a.data(&a.tensors()[0]).unwrap(), w[..]);
    assert_eq!(*a.data(&a.tensors()[1]).unwrap(), f32_bytes(&[2.0, 5.0, 3.0, 6.0]));
    assert_eq!(*a.data(&a.tensors()[2]).unwrap(), f32_bytes(&[6.0]));
    let other: Vec<(&str, &str)> = a.other_entries().iter().map(|(n, d)| (n.as_str(), d.as_str())).collect();
    assert_eq!(
        other,
        [("big", "int 1099511627776"), ("neg", "int -1"), ("bytes", "bytes (3)"), ("empty", "empty list")]
    );

    // A bare tensor; an OrderedDict made by NEWOBJ and given state by BUILD; integer keys.
    let bare = pickle(&tensor("FloatStorage", "0", 6, 0, &[6], &[1]));
    let a = open_bytes(&dir.join("bare.pt"), &checkpoint(&bare, &[("0", &w)], false)).unwrap();
    assert_eq!(a.tensors()[0].name, "");
    let od = [global("collections", "OrderedDict"), b")\x81".to_vec()].concat();
    let body = [od, int(7), tensor("FloatStorage", "0", 6, 0, &[6], &[1]), b"s".to_vec(), dict(&[]), b"b".to_vec()];
    let a = open_bytes(&dir.join("od.pt"), &checkpoint(&pickle(&body.concat()), &[("0", &w)], false)).unwrap();
    assert_eq!(a.tensors()[0].name, "7");
}

#[test]
fn other_globals_are_refused() {
    let dir = tmp("globals");
    let w = f32_bytes(&[1.0]);
    for (module, name) in [
        ("__builtin__", "getattr"),
        ("builtins", "exec"),
        ("nt", "system"),
        ("posix", "system"),
        ("subprocess", "Popen"),
        ("torch", "load"),
        ("torch._utils", "_rebuild_tensor_v2x"),
        ("torch.serialization", "_get_layout"),
        ("torch._tensor", "_rebuild_from_type_v2"),
        ("numpy.core.multiarray", "_reconstruct"),
        ("collections", "OrderedDictX"),
    ] {
        // As a dict value after a valid tensor, so refusing must not depend on where it is.
        let evil = [global(module, name), tuple(&[s("touch /tmp/worldtokens_pt_pwned")]), b"R".to_vec()].concat();
        let body = dict(&[("ok", tensor("FloatStorage", "0", 1, 0, &[1], &[1])), ("x", evil)]);
        let e = open_bytes(&dir.join("g.pt"), &checkpoint(&pickle(&body), &[("0", &w)], false)).unwrap_err();
        assert!(e.contains(&format!("asks to call `{module}.{name}`, which could run code")), "{e}");
        // The same by STACK_GLOBAL.
        let sg = [s(module), s(name), b"\x93".to_vec()].concat();
        let e = open_bytes(&dir.join("g.pt"), &checkpoint(&pickle(&sg), &[], false)).unwrap_err();
        assert!(e.contains(&format!("`{module}.{name}`")), "{e}");
    }
    let e = open_bytes(&dir.join("c.pt"), &checkpoint(&pickle(&global("torch", "ComplexFloatStorage")), &[], false));
    assert!(e.unwrap_err().contains("`torch.ComplexFloatStorage`, which this reader does not support"));
    let e = open_bytes(&dir.join("c.pt"), &checkpoint(&pickle(&global("torch", "float8_e4m3fn")), &[], false));
    assert!(e.unwrap_err().contains("does not support"));
    assert!(!Path::new(MARKER).exists());
}

#[test]
fn malformed_pickles_are_errors() {
    let dir = tmp("malformed");
    let w = f32_bytes(&[1.0, 2.0, 3.0, 4.0]);
    let t = |offset: i64, size: &[i64], stride: &[i64]| {
        pickle(&dict(&[("t", tensor("FloatStorage", "0", 4, offset, size, stride))]))
    };
    let deep_lists = [vec![b']'; 10_000], vec![b'a'; 9_999]].concat();
    let mut shared = b"]".to_vec(); // a list holding one list twice, nested 40 times: 2^40 paths
    shared.extend(tensor("FloatStorage", "0", 4, 0, &[1], &[1]));
    shared.push(b'a');
    for _ in 0..40 {
        shared.extend(b"q\x00](h\x00h\x00e");
    }
    let cases: Vec<(&str, Vec<u8>, &str)> = vec![
        ("past the storage", t(0, &[5], &[1]), "reaches past the end of its 16-byte storage"),
        ("offset past", t(4, &[1], &[1]), "reaches past"),
        ("strided past", t(0, &[2, 2], &[3, 1]), "reaches past"),
        ("huge offset", t(i64::MAX, &[2], &[1]), "reaches past"),
        ("stride overflow", t(0, &[3, 3], &[i64::MAX, 1]), "reaches past"),
        ("numel overflow", t(0, &[1 << 40, 1 << 40, 1 << 40], &[0, 0, 0]), "overflows"),
        ("negative stride", t(0, &[2], &[-1]), "negative"),
        ("rank mismatch", t(0, &[2, 2], &[1]), "2 sizes but 1 strides"),
        ("no stop", b"\x80\x02}".to_vec(), "ends before its STOP"),
        ("huge string", b"\x80\x02X\xff\xff\xff\xff.".to_vec(), "ends inside its argument"),
        ("huge string8", b"\x80\x02\x8d\xff\xff\xff\xff\xff\xff\xff\xff.".to_vec(), "ends inside its argument"),
        ("underflow", b"\x80\x02t.".to_vec(), "no MARK"),
        ("underflow 2", b"\x80\x02\x86.".to_vec(), "stack underflow"),
        ("fence", b"\x80\x02N(\x85.".to_vec(), "stack underflow"),
        ("memo", b"\x80\x02h\x07.".to_vec(), "memo entry 7 was never stored"),
        ("opcode INST", b"\x80\x02ios\nsystem\n.".to_vec(), "opcode INST (0x69)"),
        ("opcode EXT1", b"\x80\x02\x82\x01.".to_vec(), "opcode EXT1"),
        ("protocol", b"\x80\x09N.".to_vec(), "protocol 9"),
        ("deep marks", [vec![b'('; 10_000], b"N.".to_vec()].concat(), "nested containers"),
        ("deep lists", pickle(&deep_lists), "nested more than 256 levels"),
        ("self reference", pickle(b"]q\x00h\x00a"), "contains itself"),
        ("shared blowup", pickle(&shared), "counting shared ones"),
        ("build on list", pickle(b"]}b"), "cannot set the state of a list"),
        ("call a storage type", pickle(&[global("torch", "FloatStorage"), b")R".to_vec()].concat()), "cannot call"),
        ("call a str", pickle(&[s("os"), b")R".to_vec()].concat()), "cannot call"),
        ("bad pid", pickle(&[s("x"), b"Q".to_vec()].concat()), "persistent id"),
        ("tuple key", pickle(b"}(NN\x86Nu"), "not a string or integer"),
        ("duplicate key", pickle(&dict(&[("a", int(1)), ("a", int(2))])), "both flatten to the name `a`"),
        ("flattened clash", pickle(&dict(&[("a.b", int(1)), ("a", dict(&[("b", int(2))]))])), "`a.b`"),
        (
            "missing storage",
            pickle(&dict(&[("t", tensor("FloatStorage", "9", 1, 0, &[1], &[1]))])),
            "no record `archive/data/9`",
        ),
        ("bad utf-8", pickle(b"X\x01\x00\x00\x00\xff"), "not UTF-8"),
        (
            "parameter of int",
            pickle(
                &[global("torch._utils", "_rebuild_parameter"), tuple(&[int(1), int(0), int(0)]), b"R".to_vec()]
                    .concat(),
            ),
            "wraps",
        ),
    ];
    for (what, pkl, want) in cases {
        let e = open_bytes(&dir.join("m.pt"), &checkpoint(&pkl, &[("0", &w)], false)).unwrap_err();
        assert!(e.contains(want), "{what}: {e}");
        assert!(e.contains("m.pt"), "{what}: {e}");
    }
}

#[test]
fn zip_problems_are_errors() {
    let dir = tmp("zip");
    let w = f32_bytes(&[1.0, 2.0]);
    let pkl = pickle(&dict(&[("t", tensor("FloatStorage", "0", 2, 0, &[2], &[1]))]));
    let err = |name: &str, bytes: &[u8]| open_bytes(&dir.join(name), bytes).unwrap_err();

    // Compressed records: torch never writes them, and this reader does not inflate.
    let mut e = vec![entry("archive/data.pkl", &pkl), entry("archive/data/0", &w)];
    e[0].method = 8;
    let m = err("deflated.pt", &zip_bytes(&e, false));
    assert!(m.contains("record `archive/data.pkl` is compressed with zip method 8 (deflate)"), "{m}");
    assert!(m.contains("deflated.pt") && m.contains("zip -0"), "{m}");
    e[0].method = 0;
    e[1].method = 8;
    let m = err("deflated.pt", &zip_bytes(&e, false));
    assert!(m.contains("tensor `t`") && m.contains("method 8"), "{m}");

    let big_endian =
        zip_bytes(&[entry("a/data.pkl", &pkl), entry("a/byteorder", b"big"), entry("a/data/0", &w)], false);
    assert!(err("be.pt", &big_endian).contains("big-endian"));
    let twice = zip_bytes(&[entry("a/data.pkl", &pkl), entry("a/data.pkl", &pkl)], false);
    assert!(err("twice.pt", &twice).contains("appears twice"));
    let two = zip_bytes(&[entry("a/data.pkl", &pkl), entry("b/data.pkl", &pkl)], false);
    assert!(err("two.pt", &two).contains("several `data.pkl` records (in a, b)"));
    let script = zip_bytes(&[entry("m/constants.pkl", &pkl), entry("m/code/m.py", b"")], false);
    assert!(err("script.pt", &script).contains("TorchScript"));
    assert!(err("empty.pt", &zip_bytes(&[], false)).contains("without a `<folder>/data.pkl`"));
    assert!(err("legacy.pt", &pkl).contains("legacy format of `torch.save` before PyTorch 1.6"));
    assert!(err("zero.pt", b"").contains("too short"));
    assert!(err("short.pt", b"PK\x05\x06").contains("too short"));
    let mut noise = vec![0u8; 4096];
    let mut x = 0x9E37_79B9_7F4A_7C15u64;
    for b in &mut noise {
        x ^= x << 13;
        x ^= x >> 7;
        x ^= x << 17;
        *b = x as u8;
    }
    assert!(err("noise.pt", &noise).contains("truncated or not a zip archive"));
    // A valid EOCD after noise points at a central directory that is not there.
    let mut fake = noise.clone();
    fake.extend_from_slice(&[0x50, 0x4b, 5, 6, 0, 0, 0, 0, 3, 0, 3, 0, 200, 0, 0, 0, 16, 0, 0, 0, 0, 0]);
    assert!(err("fake.pt", &fake).contains("not a readable zip archive"));
}

#[test]
fn zip64_archive_reads() {
    let dir = tmp("zip64");
    let w = f32_bytes(&[1.0, 2.0, 3.0, 4.0]);
    let pkl = pickle(&dict(&[("w", tensor("FloatStorage", "0", 4, 0, &[2, 2], &[1, 2]))]));
    let a = open_bytes(&dir.join("z.pt"), &checkpoint(&pkl, &[("0", &w)], true)).unwrap();
    assert_eq!(*a.data(&a.tensors()[0]).unwrap(), f32_bytes(&[1.0, 3.0, 2.0, 4.0]));

    // The real torch records re-packed as ZIP64 read the same as the original.
    let real = std::fs::read(fixture("state_dict.pt")).unwrap();
    let entries: Vec<Entry> = stored_records(&real).iter().map(|(n, d)| entry(n, d)).collect();
    let a = open_bytes(&dir.join("state_dict.pt"), &zip_bytes(&entries, true)).unwrap();
    let b = PtArchive::open(&fixture("state_dict.pt")).unwrap();
    assert_eq!(a.tensors().len(), b.tensors().len());
    for (x, y) in a.tensors().iter().zip(b.tensors()) {
        assert_eq!((&x.name, &x.shape, x.dtype), (&y.name, &y.shape, y.dtype));
        assert_eq!(a.data(x).unwrap(), b.data(y).unwrap());
    }

    // Saturated 32-bit fields whose ZIP64 extra field is not there (its id changed).
    let mut z = checkpoint(&pkl, &[("0", &w)], true);
    let cd = z.windows(4).position(|w| w == [0x50, 0x4b, 1, 2]).unwrap();
    let extra = cd + 46 + "archive/data.pkl".len();
    assert_eq!(z[extra..extra + 2], [1, 0]);
    z[extra] = 0x99;
    let e = open_bytes(&dir.join("bad64.pt"), &z).unwrap_err();
    assert!(e.contains("local header of `archive/data.pkl` is missing"), "{e}");
}

/// A storage placed past 4 GiB in a sparse file, so that only ZIP64 offsets can reach it.
#[cfg(all(unix, target_pointer_width = "64"))]
#[test]
fn zip64_beyond_4_gib() {
    use std::io::{Seek, SeekFrom, Write};
    let dir = tmp("zip64-big");
    let path = dir.join("big.pt");
    let w = f32_bytes(&[1.0, 2.0, 3.0, 4.0, 5.0, 6.0]);
    let pkl = pickle(&dict(&[("w", tensor("FloatStorage", "0", 6, 1, &[2, 2], &[1, 3]))]));
    let mut far = entry("archive/data/0", &w);
    far.at = Some((1 << 32) + 4096);
    let entries = [entry("archive/data.pkl", &pkl), entry("archive/byteorder", b"little"), far];
    let mut f = std::fs::File::create(&path).unwrap();
    for (at, c) in build_zip(&entries, true) {
        f.seek(SeekFrom::Start(at)).unwrap();
        f.write_all(&c).unwrap();
    }
    drop(f);
    let result = PtArchive::open(&path).map(|a| a.data(&a.tensors()[0]).map(|d| d.into_owned()));
    let _ = std::fs::remove_dir_all(&dir);
    assert_eq!(result.unwrap().unwrap(), f32_bytes(&[2.0, 5.0, 3.0, 6.0]));
}

#[test]
fn truncated_files_are_errors() {
    let dir = tmp("truncated");
    let path = dir.join("state_dict.pt");
    let real = std::fs::read(fixture("state_dict.pt")).unwrap();
    let records = stored_records(&real);
    let cd_start = u32::from_le_bytes(real[real.len() - 6..real.len() - 2].try_into().unwrap()) as usize;
    // Every cut inside the central directory and end record, and a sample of the rest (data.pkl
    // is the first record).
    let cuts = (0..cd_start).step_by(29).chain(cd_start..real.len());
    for cut in cuts {
        assert!(open_bytes(&path, &real[..cut]).is_err(), "cut at {cut} of {}", real.len());
    }

    // The real pickle cut at every byte, in an otherwise valid archive.
    let pkl = &records.iter().find(|(n, _)| n.ends_with("/data.pkl")).unwrap().1;
    for cut in 0..pkl.len() {
        let entries: Vec<Entry> = records
            .iter()
            .map(|(n, d)| if n.ends_with("/data.pkl") { entry(n, &pkl[..cut]) } else { entry(n, d) })
            .collect();
        assert!(open_bytes(&path, &zip_bytes(&entries, false)).is_err(), "pickle cut at {cut}");
    }
}

#[test]
fn mutated_files_never_panic() {
    let dir = tmp("mutated");
    let path = dir.join("m.pt");
    let real = std::fs::read(fixture("state_dict.pt")).unwrap();
    let records = stored_records(&real);
    let pkl = &records.iter().find(|(n, _)| n.ends_with("/data.pkl")).unwrap().1;
    let mut rng = 0x2545_F491_4F6C_DD1Du64;
    let mut next = move || {
        rng ^= rng << 13;
        rng ^= rng >> 7;
        rng ^= rng << 17;
        rng
    };
    // Each pickle byte replaced by a large length byte and by noise.
    let mut ok = 0;
    for i in 0..pkl.len() {
        for v in [0xFF, next() as u8] {
            let mut p = pkl.clone();
            p[i] = v;
            let entries: Vec<Entry> = records
                .iter()
                .map(|(n, d)| if n.ends_with("/data.pkl") { entry(n, &p) } else { entry(n, d) })
                .collect();
            ok += open_bytes(&path, &zip_bytes(&entries, false)).is_ok() as usize;
        }
    }
    assert!(ok > 0, "some mutations (e.g. of tensor values' digits) still load");
    // Random bytes of the whole file changed.
    for _ in 0..1000 {
        let mut f = real.clone();
        for _ in 0..1 + next() % 4 {
            let at = (next() % f.len() as u64) as usize;
            f[at] = next() as u8;
        }
        let _ = open_bytes(&path, &f);
    }
}

#[test]
fn tensors_of_another_archive_are_errors() {
    let dir = tmp("foreign");
    let w = f32_bytes(&[1.0]);
    let small = open_bytes(
        &dir.join("small.pt"),
        &checkpoint(&pickle(&dict(&[("t", tensor("FloatStorage", "0", 1, 0, &[1], &[1]))])), &[("0", &w)], false),
    )
    .unwrap();
    let real = PtArchive::open(&fixture("state_dict.pt")).unwrap();
    for t in real.tensors() {
        assert!(small.data(t).is_err(), "{}", t.name);
    }
}
