//! Strict weights loading (io.md §1): valid files in every accepted dtype, and one test per way a
//! file can be wrong, each asserting the error variant and what the message names.

use std::collections::HashMap;
use std::path::{Path, PathBuf};

use ssr_gpu::model::keys::{model_keys, KeyGroup, KeySpec};
use ssr_gpu::weights::{
    encode_bf16, encode_f16, encode_f32, encode_i64, write_safetensors, Dtype, LoadOptions, Weights, WeightsError,
};

const BIG: &str = "pts_bbox_head.transformer.encoder.layers.0.attentions.0.sampling_offsets.weight";
const NO_FFP: LoadOptions = LoadOptions { future_predictor: false };
const FFP: LoadOptions = LoadOptions { future_predictor: true };

/// Deterministic values k/32 - 1.5 (k < 97): exact in F32, F16 and BF16.
fn value(key: usize, i: usize) -> f32 {
    ((i * 7 + key * 13) % 97) as f32 / 32.0 - 1.5
}

#[derive(Clone)]
struct T {
    name: String,
    shape: Vec<usize>,
    dtype: Dtype,
    data: Vec<u8>,
}

fn tensor(key: usize, spec: &KeySpec, dtype: Dtype) -> T {
    let n = spec.numel();
    let data = if spec.group == KeyGroup::NumBatchesTracked {
        encode_i64(&[key as i64])
    } else {
        let vals: Vec<f32> = (0..n).map(|i| value(key, i)).collect();
        match dtype {
            Dtype::F32 => encode_f32(&vals),
            Dtype::F16 => encode_f16(&vals),
            Dtype::BF16 => encode_bf16(&vals),
            other => panic!("tensor(): unsupported {other}"),
        }
    };
    let dtype = if spec.group == KeyGroup::NumBatchesTracked { Dtype::I64 } else { dtype };
    T { name: spec.name.clone(), shape: spec.shape.clone(), dtype, data }
}

/// One tensor per table entry accepted by `keep`, all floats in `dtype`, NBT as I64.
fn build(table: &[KeySpec], dtype: Dtype, keep: impl Fn(&KeySpec) -> bool) -> Vec<T> {
    table.iter().enumerate().filter(|(_, s)| keep(s)).map(|(k, s)| tensor(k, s, dtype)).collect()
}

fn write(path: &Path, ts: &[T]) {
    let refs: Vec<(&str, &[usize], Dtype, &[u8])> =
        ts.iter().map(|t| (t.name.as_str(), t.shape.as_slice(), t.dtype, t.data.as_slice())).collect();
    write_safetensors(path, &refs, None).expect("write_safetensors");
}

/// All 583 real names and groups with every dimension clamped to 3, except BIG (full [128, 512]).
fn mini_table() -> Vec<KeySpec> {
    model_keys()
        .into_iter()
        .map(|mut k| {
            if k.name != BIG {
                for d in &mut k.shape {
                    *d = (*d).min(3);
                }
            }
            k
        })
        .collect()
}

fn set_f32(ts: &mut [T], name: &str, index: usize, v: f32) {
    let t = ts.iter_mut().find(|t| t.name == name).expect("tensor present");
    match t.dtype {
        Dtype::F32 => t.data[4 * index..4 * index + 4].copy_from_slice(&v.to_le_bytes()),
        Dtype::F16 => t.data[2 * index..2 * index + 2].copy_from_slice(&half::f16::from_f32(v).to_le_bytes()),
        Dtype::BF16 => t.data[2 * index..2 * index + 2].copy_from_slice(&half::bf16::from_f32(v).to_le_bytes()),
        _ => panic!("not a float tensor"),
    }
}

fn dir() -> tempfile::TempDir {
    tempfile::tempdir().expect("tempdir")
}

/// A safetensors file from a hand-written header (padded with spaces to a multiple of 8).
fn raw_file(path: &Path, header: &str, data: &[u8]) {
    let mut h = header.as_bytes().to_vec();
    while !h.len().is_multiple_of(8) {
        h.push(b' ');
    }
    let mut bytes = (h.len() as u64).to_le_bytes().to_vec();
    bytes.extend_from_slice(&h);
    bytes.extend_from_slice(data);
    std::fs::write(path, bytes).unwrap();
}

fn small_table() -> Vec<KeySpec> {
    vec![
        KeySpec::new("a", &[2], KeyGroup::Encoder),
        KeySpec::new("b", &[2, 3], KeyGroup::Head),
        KeySpec::new("c.num_batches_tracked", &[], KeyGroup::NumBatchesTracked),
        KeySpec::new("d", &[4], KeyGroup::Unused),
        KeySpec::new("e", &[3], KeyGroup::FuturePredictor),
    ]
}

fn open(path: &Path, table: &[KeySpec], opts: &LoadOptions) -> Result<Weights, WeightsError> {
    Weights::open(path, table, opts)
}

fn err(path: &Path, table: &[KeySpec], opts: &LoadOptions) -> WeightsError {
    match open(path, table, opts) {
        Ok(_) => panic!("{} loaded but should not have", path.display()),
        Err(e) => e,
    }
}

// ------------------------------------------------------------------------------------------------
// Valid files
// ------------------------------------------------------------------------------------------------

#[test]
fn full_model_loads_with_mixed_dtypes() {
    let d = dir();
    let path = d.path().join("ssr.safetensors");
    let table = model_keys();
    let dtype_of = |k: usize, s: &KeySpec| {
        if s.numel() > 65536 {
            Dtype::F16
        } else {
            [Dtype::F32, Dtype::F16, Dtype::BF16][k % 3]
        }
    };
    let ts: Vec<T> = table.iter().enumerate().map(|(k, s)| tensor(k, s, dtype_of(k, s))).collect();
    write(&path, &ts);
    drop(ts);

    let w = open(&path, &table, &FFP).expect("complete checkpoint loads");
    assert_eq!(w.len(), 583);
    let s = w.summary();
    assert_eq!(s.tensors, 583);
    assert_eq!(s.per_dtype.get("I64"), Some(&53));
    assert_eq!(s.per_dtype.values().sum::<usize>(), 583);
    assert!(s.future_predictor);
    assert_eq!(s.future_predictor_keys, 42);
    assert_eq!(s.unused_keys, 64);
    assert_eq!(s.num_batches_tracked_keys, 53);
    assert_eq!(s.file_bytes, std::fs::metadata(&path).unwrap().len());
    assert!(s.to_string().contains("tensors: 583"));

    let mut borrowed = 0;
    for (k, spec) in table.iter().enumerate() {
        let v = w.get(&spec.name).unwrap();
        assert_eq!(v.shape, spec.shape.as_slice(), "{}", spec.name);
        let vals = v.to_f32();
        assert_eq!(vals.len(), spec.numel(), "{}", spec.name);
        if spec.group == KeyGroup::NumBatchesTracked {
            assert_eq!(v.dtype, Dtype::I64);
            assert_eq!(vals[0], k as f32);
            continue;
        }
        assert_eq!(v.dtype, dtype_of(k, spec), "{}", spec.name);
        if v.dtype == Dtype::F32 && matches!(vals, std::borrow::Cow::Borrowed(_)) {
            borrowed += 1;
        }
        if let Some(i) = vals.iter().enumerate().position(|(i, &x)| x != value(k, i)) {
            panic!("{}: element {i} is {} not {}", spec.name, vals[i], value(k, i));
        }
    }
    assert!(borrowed > 0, "aligned F32 tensors should be borrowed from the map");

    // Also fine without the FFP requirement.
    open(&path, &table, &NO_FFP).expect("loads without FFP requirement");
}

#[test]
fn each_float_dtype_round_trips_exactly() {
    let d = dir();
    let table = mini_table();
    for dtype in [Dtype::F32, Dtype::F16, Dtype::BF16] {
        let path = d.path().join(format!("{dtype}.safetensors"));
        write(&path, &build(&table, dtype, |_| true));
        let w = open(&path, &table, &FFP).unwrap_or_else(|e| panic!("{dtype}: {e}"));
        for (k, spec) in table.iter().enumerate() {
            if spec.group == KeyGroup::NumBatchesTracked {
                continue;
            }
            let v = w.get(&spec.name).unwrap();
            assert_eq!(v.dtype, dtype);
            let expect: Vec<f32> = (0..spec.numel()).map(|i| value(k, i)).collect();
            assert_eq!(&*v.to_f32(), expect.as_slice(), "{dtype} {}", spec.name);
        }
        assert_eq!(&*w.get_f32(BIG).unwrap(), w.get(BIG).unwrap().to_f32().as_ref());
        let s = w.summary();
        assert_eq!(s.per_dtype.get(&dtype.to_string()), Some(&530));
    }
}

#[test]
fn get_unknown_name_is_not_found() {
    let d = dir();
    let path = d.path().join("w.safetensors");
    let table = mini_table();
    write(&path, &build(&table, Dtype::F16, |_| true));
    let w = open(&path, &table, &NO_FFP).unwrap();
    match w.get("no.such.key") {
        Err(e @ WeightsError::NotFound { .. }) => assert!(e.to_string().contains("no.such.key")),
        other => panic!("expected NotFound, got {other:?}"),
    }
}

// ------------------------------------------------------------------------------------------------
// Key-table strictness
// ------------------------------------------------------------------------------------------------

#[test]
fn missing_key_is_named() {
    let d = dir();
    let path = d.path().join("w.safetensors");
    let table = mini_table();
    let gone = "img_neck.fpn_convs.0.conv.bias";
    write(&path, &build(&table, Dtype::F16, |s| s.name != gone));
    let e = err(&path, &table, &NO_FFP);
    match &e {
        WeightsError::MissingKeys { keys, .. } => assert_eq!(keys, &[gone.to_string()]),
        other => panic!("expected MissingKeys, got {other:?}"),
    }
    let msg = e.to_string();
    assert!(msg.contains(gone) && msg.contains("w.safetensors"), "{msg}");
    assert!(msg.contains("tools/convert_checkpoint.py"), "{msg}");
}

#[test]
fn many_missing_keys_are_capped_in_the_message() {
    let d = dir();
    let path = d.path().join("w.safetensors");
    let table = mini_table();
    write(&path, &build(&table, Dtype::F16, |s| !s.name.starts_with("img_backbone.layer1.")));
    let e = err(&path, &table, &NO_FFP);
    let WeightsError::MissingKeys { keys, .. } = &e else { panic!("expected MissingKeys, got {e:?}") };
    // layer1: 3 blocks x 18 + downsample 6 = 60 keys, 10 of them num_batches_tracked (optional).
    assert_eq!(keys.len(), 50);
    let msg = e.to_string();
    assert!(msg.contains("50 required key(s) missing"), "{msg}");
    assert!(msg.contains("and 30 more"), "{msg}");
    assert!(msg.lines().count() <= 24, "{msg}");
}

#[test]
fn unexpected_key_is_named() {
    let d = dir();
    let path = d.path().join("w.safetensors");
    let table = mini_table();
    let mut ts = build(&table, Dtype::F16, |_| true);
    ts.push(T {
        name: "module.pts_bbox_head.bogus.weight".into(),
        shape: vec![2],
        dtype: Dtype::F32,
        data: encode_f32(&[1.0, 2.0]),
    });
    write(&path, &ts);
    let e = err(&path, &table, &NO_FFP);
    match &e {
        WeightsError::UnexpectedKeys { keys, .. } => {
            assert_eq!(keys, &["module.pts_bbox_head.bogus.weight".to_string()])
        }
        other => panic!("expected UnexpectedKeys, got {other:?}"),
    }
    assert!(e.to_string().contains("module.pts_bbox_head.bogus.weight"), "{e}");
}

#[test]
fn wrong_shape_names_key_and_both_shapes() {
    let d = dir();
    let path = d.path().join("w.safetensors");
    let table = mini_table();
    let mut ts = build(&table, Dtype::F16, |_| true);
    let t = ts.iter_mut().find(|t| t.name == BIG).unwrap();
    t.shape = vec![128, 511];
    t.data.truncate(128 * 511 * 2);
    write(&path, &ts);
    let e = err(&path, &table, &NO_FFP);
    match &e {
        WeightsError::ShapeMismatch { key, expected, found, .. } => {
            assert_eq!(key, BIG);
            assert_eq!(expected, &[128, 512]);
            assert_eq!(found, &[128, 511]);
        }
        other => panic!("expected ShapeMismatch, got {other:?}"),
    }
    let msg = e.to_string();
    assert!(msg.contains(BIG) && msg.contains("expected [128, 512], found [128, 511]"), "{msg}");
}

#[test]
fn wrong_dtype_is_named() {
    let d = dir();
    let path = d.path().join("w.safetensors");
    let table = mini_table();
    let key = "pts_bbox_head.navi_embedding.weight"; // clamped to [3, 3]
    let mut ts = build(&table, Dtype::F16, |_| true);
    let t = ts.iter_mut().find(|t| t.name == key).unwrap();
    t.dtype = Dtype::I32;
    t.data = vec![0u8; 9 * 4];
    write(&path, &ts);
    let e = err(&path, &table, &NO_FFP);
    match &e {
        WeightsError::BadDtype { key: k, dtype, .. } => {
            assert_eq!(k, key);
            assert_eq!(dtype, "I32");
        }
        other => panic!("expected BadDtype, got {other:?}"),
    }
    let msg = e.to_string();
    assert!(msg.contains(key) && msg.contains("I32") && msg.contains("accepted are F32, F16, BF16"), "{msg}");

    // I64 is only for num_batches_tracked.
    let t = ts.iter_mut().find(|t| t.name == key).unwrap();
    t.dtype = Dtype::I64;
    t.data = vec![0u8; 9 * 8];
    write(&path, &ts);
    assert!(matches!(err(&path, &table, &NO_FFP), WeightsError::BadDtype { ref dtype, .. } if dtype == "I64"));

    // F64 too.
    let t = ts.iter_mut().find(|t| t.name == key).unwrap();
    t.dtype = Dtype::F64;
    write(&path, &ts);
    assert!(matches!(err(&path, &table, &NO_FFP), WeightsError::BadDtype { ref dtype, .. } if dtype == "F64"));
}

#[test]
fn unknown_dtype_string_is_bad_dtype() {
    let d = dir();
    let path = d.path().join("w.safetensors");
    raw_file(&path, r#"{"a":{"dtype":"Q4_K","shape":[2],"data_offsets":[0,8]}}"#, &[0u8; 8]);
    let e = err(&path, &small_table(), &NO_FFP);
    match &e {
        WeightsError::BadDtype { key, dtype, .. } => {
            assert_eq!((key.as_str(), dtype.as_str()), ("a", "Q4_K"))
        }
        other => panic!("expected BadDtype, got {other:?}"),
    }
    let msg = e.to_string();
    assert!(msg.contains("tensor `a` has dtype Q4_K, which is not a safetensors dtype"), "{msg}");
}

#[test]
fn all_problems_are_reported_together() {
    let d = dir();
    let path = d.path().join("w.safetensors");
    let table = mini_table();
    let mut ts = build(&table, Dtype::F32, |s| s.name != "img_neck.fpn_convs.0.conv.bias");
    ts.iter_mut().find(|t| t.name == "pts_bbox_head.way_point.weight").unwrap().shape = vec![9, 1];
    set_f32(&mut ts, "img_backbone.conv1.weight", 7, f32::NAN);
    set_f32(&mut ts, "pts_bbox_head.navi_se.mlp_reduce.bias", 1, f32::INFINITY);
    ts.push(T { name: "extra".into(), shape: vec![], dtype: Dtype::F32, data: encode_f32(&[0.0]) });
    write(&path, &ts);
    let e = err(&path, &table, &NO_FFP);
    let WeightsError::Multiple { problems, .. } = &e else { panic!("expected Multiple, got {e:?}") };
    assert_eq!(problems.len(), 5, "{e}");
    // Specific problems first, the (long) missing-key list last.
    assert!(matches!(problems[0], WeightsError::ShapeMismatch { .. }), "{e}");
    assert!(matches!(problems[4], WeightsError::MissingKeys { .. }), "{e}");
    let ps = e.problems();
    assert!(ps.iter().any(|p| matches!(p, WeightsError::MissingKeys { .. })));
    assert!(ps.iter().any(|p| matches!(p, WeightsError::UnexpectedKeys { .. })));
    assert!(ps
        .iter()
        .any(|p| matches!(p, WeightsError::ShapeMismatch { key, .. } if key == "pts_bbox_head.way_point.weight")));
    assert!(ps
        .iter()
        .any(|p| matches!(p, WeightsError::NonFinite { key, index: 7, .. } if key == "img_backbone.conv1.weight")));
    assert!(ps.iter().any(
        |p| matches!(p, WeightsError::NonFinite { key, index: 1, value, .. } if key == "pts_bbox_head.navi_se.mlp_reduce.bias" && value == "inf")
    ));
    let msg = e.to_string();
    for needle in [
        "5 problems found (1 shape mismatch, 2 non-finite tensors, 1 unexpected key, 1 missing key)",
        "missing key `img_neck.fpn_convs.0.conv.bias`",
        "unexpected key `extra`",
        "expected [3, 3], found [9, 1]",
        "img_backbone.conv1.weight",
        "flat index 7",
    ] {
        assert!(msg.contains(needle), "`{needle}` not in:\n{msg}");
    }
}

// ------------------------------------------------------------------------------------------------
// Container damage
// ------------------------------------------------------------------------------------------------

#[test]
fn truncated_mid_data() {
    let d = dir();
    let path = d.path().join("w.safetensors");
    let table = mini_table();
    write(&path, &build(&table, Dtype::F16, |_| true));
    let bytes = std::fs::read(&path).unwrap();
    for cut in [bytes.len() - 1, bytes.len() - 1000, bytes.len() - 100_000] {
        std::fs::write(&path, &bytes[..cut]).unwrap();
        let e = err(&path, &table, &NO_FFP);
        assert!(matches!(e, WeightsError::Truncated { .. }), "cut {cut}: {e:?}");
        assert!(e.to_string().contains("truncated"), "{e}");
    }
}

#[test]
fn truncated_mid_header() {
    let d = dir();
    let path = d.path().join("w.safetensors");
    let table = mini_table();
    write(&path, &build(&table, Dtype::F16, |_| true));
    let bytes = std::fs::read(&path).unwrap();
    let n = u64::from_le_bytes(bytes[..8].try_into().unwrap()) as usize;
    for cut in [8 + n / 2, 8 + n - 3, 9, 3, 0] {
        std::fs::write(&path, &bytes[..cut]).unwrap();
        let e = err(&path, &table, &NO_FFP);
        assert!(matches!(e, WeightsError::Truncated { .. }), "cut {cut}: {e:?}");
        assert!(e.to_string().contains("truncated"), "{e}");
    }
}

#[test]
fn header_length_larger_than_file() {
    let d = dir();
    let path = d.path().join("w.safetensors");
    // A complete JSON object followed by binary data: the length field is simply wrong.
    let mut bytes = 10_000u64.to_le_bytes().to_vec();
    bytes.extend_from_slice(b"{}      \x00\x00\x80\x3f\x00\x00\x00\x40");
    std::fs::write(&path, &bytes).unwrap();
    let e = err(&path, &small_table(), &NO_FFP);
    match &e {
        WeightsError::HeaderLength { declared, file_len, .. } => {
            assert_eq!((*declared, *file_len), (10_000, 24));
        }
        other => panic!("expected HeaderLength, got {other:?}"),
    }
    assert!(e.to_string().contains("10000"), "{e}");

    // Not a safetensors file at all (e.g. the .pth zip).
    let mut bytes = b"PK\x03\x04\x14\x00\x00\x00".to_vec();
    bytes.extend_from_slice(&[0x55; 100]);
    std::fs::write(&path, &bytes).unwrap();
    assert!(matches!(err(&path, &small_table(), &NO_FFP), WeightsError::HeaderLength { .. }));
    let mut bytes = u64::MAX.to_le_bytes().to_vec();
    bytes.extend_from_slice(b"{\"a\":");
    std::fs::write(&path, &bytes).unwrap();
    assert!(matches!(err(&path, &small_table(), &NO_FFP), WeightsError::HeaderLength { .. }));
}

#[test]
fn header_over_the_format_limit() {
    // Sparse file: 150 MB long, header length 120 MB (> the 100 MB safetensors limit).
    let d = dir();
    let path = d.path().join("w.safetensors");
    {
        let f = std::fs::File::create(&path).unwrap();
        use std::io::Write;
        (&f).write_all(&120_000_000u64.to_le_bytes()).unwrap();
        f.set_len(150_000_000).unwrap();
    }
    let e = err(&path, &small_table(), &NO_FFP);
    assert!(matches!(e, WeightsError::HeaderTooLarge { declared: 120_000_000, .. }), "{e:?}");
}

#[test]
fn corrupt_header() {
    let d = dir();
    let path = d.path().join("w.safetensors");
    let cases: [&[u8]; 7] = [
        br#"{"a": {"dtype": "F32",, "shape": [2]}}"#,
        b"this is not json",
        br#"[{"a": 1}]"#,
        br#"{"a":{"dtype":"F32","shape":[2]}}"#,
        br#"{"a":{"dtype":"F32","shape":[-2],"data_offsets":[0,8]}}"#,
        br#"{"__metadata__":{"x":1}}"#,
        b"{\"\xff\xfe\": 1}",
    ];
    for case in cases {
        let mut h = case.to_vec();
        while !h.len().is_multiple_of(8) {
            h.push(b' ');
        }
        let mut bytes = (h.len() as u64).to_le_bytes().to_vec();
        bytes.extend_from_slice(&h);
        std::fs::write(&path, &bytes).unwrap();
        let e = err(&path, &small_table(), &NO_FFP);
        assert!(matches!(e, WeightsError::CorruptHeader { .. }), "{}: {e:?}", String::from_utf8_lossy(case));
        assert!(e.to_string().contains("corrupt safetensors header"), "{e}");
    }
}

#[test]
fn duplicate_keys_in_header() {
    let d = dir();
    let path = d.path().join("w.safetensors");
    let header = r#"{"a":{"dtype":"F32","shape":[2],"data_offsets":[0,8]},"b":{"dtype":"F32","shape":[2,3],"data_offsets":[8,32]},"a":{"dtype":"F32","shape":[2],"data_offsets":[32,40]}}"#;
    raw_file(&path, header, &encode_f32(&[0.0; 10]));
    let e = err(&path, &small_table(), &NO_FFP);
    match &e {
        WeightsError::DuplicateKey { keys, .. } => assert_eq!(keys, &["a".to_string()]),
        other => panic!("expected DuplicateKey, got {other:?}"),
    }
    assert!(e.to_string().contains("`a`"), "{e}");
    // The same duplicate with identical offsets (which a HashMap would silently merge).
    let header = r#"{"a":{"dtype":"F32","shape":[2],"data_offsets":[0,8]},"a":{"dtype":"F32","shape":[2],"data_offsets":[0,8]}}"#;
    raw_file(&path, header, &encode_f32(&[0.0; 2]));
    assert!(matches!(Weights::open_unchecked(&path), Err(WeightsError::DuplicateKey { .. })));
}

#[test]
fn bad_data_offsets() {
    let d = dir();
    let path = d.path().join("w.safetensors");
    let table = small_table();
    let cases = [
        // overlap
        (
            r#"{"a":{"dtype":"F32","shape":[2],"data_offsets":[0,8]},"b":{"dtype":"F32","shape":[2,3],"data_offsets":[4,28]}}"#,
            28,
            "overlap",
        ),
        // gap
        (
            r#"{"a":{"dtype":"F32","shape":[2],"data_offsets":[0,8]},"b":{"dtype":"F32","shape":[2,3],"data_offsets":[16,40]}}"#,
            40,
            "gap",
        ),
        // size does not match the shape
        (r#"{"a":{"dtype":"F32","shape":[2],"data_offsets":[0,12]}}"#, 12, "needs 8"),
        // end before start
        (r#"{"a":{"dtype":"F32","shape":[0],"data_offsets":[8,0]}}"#, 8, "end before"),
        // trailing bytes after the data
        (r#"{"a":{"dtype":"F32","shape":[2],"data_offsets":[0,8]}}"#, 16, "after the end"),
        // overflowing shape
        (r#"{"a":{"dtype":"F32","shape":[4294967296,4294967296,16],"data_offsets":[0,8]}}"#, 8, "impossible"),
    ];
    for (header, len, needle) in cases {
        raw_file(&path, header, &vec![0u8; len]);
        let e = err(&path, &table, &NO_FFP);
        assert!(matches!(e, WeightsError::DataLayout { .. }), "{header}: {e:?}");
        assert!(e.to_string().contains(needle), "{needle}: {e}");
    }
    // Offsets beyond the end of the file: truncated, naming the tensor.
    raw_file(
        &path,
        r#"{"a":{"dtype":"F32","shape":[2],"data_offsets":[0,8]},"b":{"dtype":"F32","shape":[2,3],"data_offsets":[8,32]}}"#,
        &[0u8; 20],
    );
    let e = err(&path, &table, &NO_FFP);
    assert!(matches!(e, WeightsError::Truncated { .. }) && e.to_string().contains("`b`"), "{e:?}");
}

// ------------------------------------------------------------------------------------------------
// Values
// ------------------------------------------------------------------------------------------------

#[test]
fn nan_in_a_used_weight_is_rejected() {
    let d = dir();
    let path = d.path().join("w.safetensors");
    let table = mini_table();
    for dtype in [Dtype::F32, Dtype::F16, Dtype::BF16] {
        let mut ts = build(&table, dtype, |_| true);
        set_f32(&mut ts, BIG, 12345, f32::NAN);
        write(&path, &ts);
        let e = err(&path, &table, &NO_FFP);
        match &e {
            WeightsError::NonFinite { key, index, value, .. } => {
                assert_eq!((key.as_str(), *index, value.as_str()), (BIG, 12345, "NaN"), "{dtype}");
            }
            other => panic!("{dtype}: expected NonFinite, got {other:?}"),
        }
        let msg = e.to_string();
        assert!(msg.contains(BIG) && msg.contains("12345"), "{msg}");
    }
}

#[test]
fn nan_in_unread_tensors_is_ignored() {
    let d = dir();
    let path = d.path().join("w.safetensors");
    let table = mini_table();
    let mut ts = build(&table, Dtype::F32, |_| true);
    set_f32(&mut ts, "pts_bbox_head.query_embedding.weight", 0, f32::NAN); // Unused
    set_f32(&mut ts, "tokenfuser.dense.weight", 2, f32::NEG_INFINITY); // FFP
    write(&path, &ts);
    open(&path, &table, &NO_FFP).expect("NaN in unused/FFP tensors is fine without FFP");
    let e = err(&path, &table, &FFP);
    assert!(
        matches!(&e, WeightsError::NonFinite { key, index: 2, value, .. } if key == "tokenfuser.dense.weight" && value == "-inf"),
        "{e:?}"
    );
}

// ------------------------------------------------------------------------------------------------
// Optional groups
// ------------------------------------------------------------------------------------------------

#[test]
fn future_predictor_keys_optional_unless_requested() {
    let d = dir();
    let path = d.path().join("w.safetensors");
    let table = mini_table();
    write(&path, &build(&table, Dtype::F16, |s| s.group != KeyGroup::FuturePredictor));
    let w = open(&path, &table, &NO_FFP).expect("FFP keys are optional");
    let s = w.summary();
    assert!(!s.future_predictor);
    assert_eq!(s.future_predictor_keys, 0);
    assert_eq!(s.tensors, 583 - 42);

    let e = err(&path, &table, &FFP);
    match &e {
        WeightsError::MissingKeys { keys, .. } => {
            assert_eq!(keys.len(), 42);
            assert!(keys.contains(&"tokenfuser.mlp.fc2.bias".to_string()));
        }
        other => panic!("expected MissingKeys, got {other:?}"),
    }
    assert!(e.to_string().contains("Future Feature Predictor"), "{e}");

    // Present but wrong shape: an error even when not requested.
    let mut ts = build(&table, Dtype::F16, |_| true);
    ts.iter_mut().find(|t| t.name == "tokenfuser.dense.weight").unwrap().shape = vec![1, 9];
    write(&path, &ts);
    let e = err(&path, &table, &NO_FFP);
    assert!(matches!(&e, WeightsError::ShapeMismatch { key, .. } if key == "tokenfuser.dense.weight"), "{e:?}");
}

#[test]
fn unused_keys_may_be_absent_or_present() {
    let d = dir();
    let path = d.path().join("w.safetensors");
    let table = mini_table();
    write(&path, &build(&table, Dtype::F16, |s| s.group != KeyGroup::Unused));
    let w = open(&path, &table, &FFP).expect("unused keys absent");
    assert_eq!(w.summary().unused_keys, 0);
    assert!(!w.contains("pts_bbox_head.transformer.reference_points.weight"));

    write(&path, &build(&table, Dtype::F16, |_| true));
    let w = open(&path, &table, &FFP).expect("unused keys present");
    assert_eq!(w.summary().unused_keys, 64);

    // Present with a wrong shape is still an error.
    let mut ts = build(&table, Dtype::F16, |_| true);
    let t = ts.iter_mut().find(|t| t.name == "pts_bbox_head.code_weights").unwrap();
    t.shape = vec![2];
    t.data.truncate(4);
    write(&path, &ts);
    let e = err(&path, &table, &NO_FFP);
    assert!(
        matches!(&e, WeightsError::ShapeMismatch { key, expected, found, .. }
            if key == "pts_bbox_head.code_weights" && expected == &[3] && found == &[2]),
        "{e:?}"
    );
}

#[test]
fn num_batches_tracked_as_i64_present_or_absent() {
    let d = dir();
    let path = d.path().join("w.safetensors");
    let table = mini_table();
    let nbt = "img_backbone.layer2.1.bn2.num_batches_tracked";
    let k = table.iter().position(|s| s.name == nbt).unwrap();
    write(&path, &build(&table, Dtype::F16, |_| true));
    let w = open(&path, &table, &NO_FFP).unwrap();
    let v = w.get(nbt).unwrap();
    assert_eq!((v.dtype, v.shape), (Dtype::I64, &[][..]));
    assert_eq!(&*v.to_f32(), &[k as f32]);
    assert_eq!(w.summary().num_batches_tracked_keys, 53);

    write(&path, &build(&table, Dtype::F16, |s| s.group != KeyGroup::NumBatchesTracked));
    let w = open(&path, &table, &NO_FFP).expect("num_batches_tracked absent");
    assert_eq!(w.summary().num_batches_tracked_keys, 0);

    // Shape [1] instead of [] is a mismatch.
    let mut ts = build(&table, Dtype::F16, |_| true);
    ts.iter_mut().find(|t| t.name == nbt).unwrap().shape = vec![1];
    write(&path, &ts);
    let e = err(&path, &table, &NO_FFP);
    assert!(matches!(&e, WeightsError::ShapeMismatch { key, .. } if key == nbt), "{e:?}");
    assert!(e.to_string().contains("expected [], found [1]"), "{e}");
}

// ------------------------------------------------------------------------------------------------
// Writer
// ------------------------------------------------------------------------------------------------

#[test]
fn writer_is_atomic_and_validates() {
    let d = dir();
    let path = d.path().join("w.safetensors");
    let a = encode_f32(&[1.0, 2.0]);
    let mut meta = HashMap::new();
    meta.insert("source".to_string(), "test".to_string());
    write_safetensors(&path, &[("a", &[2], Dtype::F32, &a)], Some(meta)).unwrap();
    let w = Weights::open_unchecked(&path).unwrap();
    assert_eq!(w.metadata().get("source").map(String::as_str), Some("test"));
    assert_eq!(&*w.get_f32("a").unwrap(), &[1.0, 2.0]);
    drop(w);

    // Overwrite in place; data of the wrong length or a repeated name is refused.
    write_safetensors(&path, &[("b", &[1], Dtype::F32, &a[..4])], None).unwrap();
    assert!(Weights::open_unchecked(&path).unwrap().contains("b"));
    let e = write_safetensors(&path, &[("c", &[3], Dtype::F32, &a)], None).unwrap_err();
    assert!(matches!(e, WeightsError::Write { .. }) && e.to_string().contains("`c`"), "{e}");
    let e = write_safetensors(&path, &[("c", &[2], Dtype::F32, &a), ("c", &[2], Dtype::F32, &a)], None).unwrap_err();
    assert!(matches!(e, WeightsError::Write { .. }), "{e}");
    // The previous file is intact and no temporary files are left.
    assert!(Weights::open_unchecked(&path).unwrap().contains("b"));
    let names: Vec<PathBuf> = std::fs::read_dir(d.path()).unwrap().map(|e| e.unwrap().path()).collect();
    assert_eq!(names, vec![path.clone()]);
}

#[test]
fn io_error_names_the_path() {
    let e = err(Path::new("/nonexistent/dir/ssr.safetensors"), &small_table(), &NO_FFP);
    assert!(matches!(e, WeightsError::Io { .. }), "{e:?}");
    assert!(e.to_string().contains("/nonexistent/dir/ssr.safetensors"), "{e}");
}

// ------------------------------------------------------------------------------------------------
// Fuzz-ish robustness: mutated and truncated files never panic
// ------------------------------------------------------------------------------------------------

#[test]
fn random_mutations_never_panic() {
    const ALPHABET: &[u8] = b"{}[],:\"0123456789-eE.aFI \\";
    let d = dir();
    let good = d.path().join("good.safetensors");
    let path = d.path().join("fuzz.safetensors");
    let table = small_table();
    let ts: Vec<T> =
        table.iter().enumerate().map(|(k, s)| tensor(k, s, [Dtype::F32, Dtype::F16, Dtype::BF16][k % 3])).collect();
    write(&good, &ts);
    open(&good, &table, &FFP).expect("fuzz seed file is valid");
    let bytes = std::fs::read(&good).unwrap();

    let mut state = 0x9E37_79B9_7F4A_7C15u64;
    let mut rng = move || {
        state ^= state << 13;
        state ^= state >> 7;
        state ^= state << 17;
        state
    };
    let (mut ok, mut errs) = (0, 0);
    for iter in 0..300 {
        let mut b = bytes.clone();
        match rng() % 5 {
            0 => b.truncate((rng() as usize) % b.len()),
            1 => {
                // header-length field
                let n = match rng() % 3 {
                    0 => rng(),
                    1 => rng() % (b.len() as u64 + 16),
                    _ => (u64::from_le_bytes(b[..8].try_into().unwrap()) as i64 + (rng() % 17) as i64 - 8) as u64,
                };
                b[..8].copy_from_slice(&n.to_le_bytes());
            }
            2 => {
                // printable noise in the header, where it bites
                let n = u64::from_le_bytes(b[..8].try_into().unwrap()) as usize;
                for _ in 0..1 + rng() % 4 {
                    let i = 8 + (rng() as usize) % n;
                    b[i] = ALPHABET[(rng() as usize) % ALPHABET.len()];
                }
            }
            3 => {
                for _ in 0..1 + rng() % 8 {
                    let i = (rng() as usize) % b.len();
                    b[i] = rng() as u8;
                }
            }
            _ => {
                // insert or delete a byte
                let i = (rng() as usize) % b.len();
                if rng() % 2 == 0 {
                    b.insert(i, rng() as u8);
                } else {
                    b.remove(i);
                }
            }
        }
        std::fs::write(&path, &b).unwrap();
        let result = std::panic::catch_unwind(|| {
            let strict = open(&path, &table, &FFP).map(|w| {
                // Accessors must not panic either.
                for name in w.names().map(str::to_string).collect::<Vec<_>>() {
                    let _ = w.get(&name).unwrap().to_f32();
                }
                let _ = w.summary().to_string();
            });
            let loose = Weights::open_unchecked(&path).map(|w| w.summary());
            if let Err(e) = &strict {
                let _ = e.to_string();
            }
            (strict.is_ok(), loose.is_ok())
        });
        match result {
            Ok((true, _)) => ok += 1,
            Ok((false, _)) => errs += 1,
            Err(_) => panic!("iteration {iter} panicked on {:?}", b),
        }
    }
    eprintln!("fuzz: ok {ok} err {errs}");
    assert_eq!(ok + errs, 300);
    assert!(errs > 200, "most mutations should be rejected (ok {ok}, err {errs})");
}

/// Every error: its message names the file (and, but for a write, gives the weights advice) around
/// [`WeightsError::container_message`], which has neither (the frame and output bundle readers name
/// the file as what it is and give their own advice).
#[test]
fn container_messages_have_neither_the_file_nor_the_weights_advice() {
    let path = PathBuf::from("/some/dir/w.safetensors");
    let p = || path.clone();
    let errors = [
        WeightsError::Io { path: p(), source: std::io::Error::from(std::io::ErrorKind::NotFound) },
        WeightsError::Truncated { path: p(), detail: "data ends at 10 of 20 bytes".into() },
        WeightsError::HeaderLength { path: p(), declared: 99, available: 5, file_len: 13 },
        WeightsError::HeaderTooLarge { path: p(), declared: 1 << 40 },
        WeightsError::CorruptHeader { path: p(), detail: "expected value at line 1".into() },
        WeightsError::DuplicateKey { path: p(), keys: vec!["a".into()] },
        WeightsError::DataLayout { path: p(), key: "a".into(), detail: "gap of 4 bytes".into() },
        WeightsError::BadDtype { path: p(), key: "a".into(), dtype: "Q4_K".into() },
        WeightsError::NotFound { path: p(), key: "a".into() },
        WeightsError::Write { path: p(), detail: "No space left on device".into() },
        WeightsError::MissingKeys { path: p(), keys: vec!["a".into(), "b".into()] },
        WeightsError::UnexpectedKeys { path: p(), keys: vec!["c".into()] },
        WeightsError::Multiple {
            path: p(),
            problems: vec![
                WeightsError::MissingKeys { path: p(), keys: vec!["a".into()] },
                WeightsError::ShapeMismatch { path: p(), key: "b".into(), expected: vec![2], found: vec![3] },
            ],
        },
    ];
    for e in &errors {
        let (full, bare) = (e.to_string(), e.container_message());
        // An unreadable or truncated file is named in the sentence ("cannot read weights file P",
        // "weights file P is truncated"): there the detail is what both hold.
        let shared = match e {
            WeightsError::Io { source, .. } => source.to_string(),
            WeightsError::Truncated { detail, .. } | WeightsError::Write { detail, .. } => detail.clone(),
            _ => bare.clone(),
        };
        assert!(!bare.is_empty() && bare.contains(&shared), "{e:?}: {bare:?}");
        assert!(full.contains(&shared), "{e:?}: {full:?} does not hold {shared:?}");
        assert!(full.contains("/some/dir/w.safetensors"), "{full}");
        for word in ["/some/dir", "weights file", "convert_checkpoint", "re-copy", "check the path"] {
            assert!(!bare.contains(word), "{e:?}: container message {bare:?} has '{word}'");
        }
    }
}
