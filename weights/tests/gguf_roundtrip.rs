//! Writer → reader round trips, typed views, and the reader's rejection of malformed files.

use m2tok_kernels::DType;
use m2tok_kernels::dtype::{BlockQ8_0, QK, quantize_row_q8_0};
use m2tok_weights::gguf::{Gguf, GgufWriter, PendingTensor, Value, ValueType};
use m2tok_weights::{ModelFile, WeightsError};

fn tmp(name: &str) -> std::path::PathBuf {
    let d = std::env::temp_dir().join(format!("m2tok-weights-{}-{name}", std::process::id()));
    std::fs::create_dir_all(&d).unwrap();
    d.join("model.gguf")
}

/// A small file with every metadata type and one tensor of each element type.
fn sample() -> (GgufWriter, Vec<Vec<u8>>) {
    let mut w = GgufWriter::new();
    w.set("general.architecture", Value::String("test".into()));
    w.set("a.u8", Value::U8(7));
    w.set("a.i8", Value::I8(-7));
    w.set("a.u16", Value::U16(700));
    w.set("a.i16", Value::I16(-700));
    w.set("a.u32", Value::U32(70_000));
    w.set("a.i32", Value::I32(-70_000));
    w.set("a.f32", Value::F32(0.25));
    w.set("a.bool", Value::Bool(true));
    w.set("a.u64", Value::U64(1 << 40));
    w.set("a.i64", Value::I64(-(1 << 40)));
    w.set("a.f64", Value::F64(-2.5));
    w.set("a.str", Value::String("héllo".into()));
    w.set(
        "a.arr",
        Value::Array(ValueType::U32, vec![Value::U32(1), Value::U32(2)]),
    );
    w.set(
        "a.nested",
        Value::Array(
            ValueType::Array,
            vec![Value::Array(
                ValueType::String,
                vec![Value::String("x".into())],
            )],
        ),
    );
    let f32s: Vec<f32> = (0..6 * 5).map(|i| i as f32 * 0.5 - 3.0).collect();
    let q: Vec<f32> = (0..2 * 64).map(|i| ((i * 7) % 13) as f32 - 6.0).collect();
    let mut blocks = [BlockQ8_0 { d: 0, qs: [0; QK] }; 4];
    for r in 0..2 {
        quantize_row_q8_0(&q[r * 64..(r + 1) * 64], &mut blocks[r * 2..(r + 1) * 2]);
    }
    let q8: Vec<u8> = blocks
        .iter()
        .flat_map(|b| {
            b.d.to_le_bytes()
                .into_iter()
                .chain(b.qs.iter().map(|&x| x as u8))
        })
        .collect();
    let data = vec![
        f32s.iter()
            .flat_map(|v| v.to_le_bytes())
            .collect::<Vec<u8>>(),
        (0..10u16).flat_map(|v| (v * 100).to_le_bytes()).collect(),
        q8,
    ];
    w.add_tensor(PendingTensor {
        name: "w.f32".into(),
        dtype: DType::F32,
        shape: vec![6, 5],
    })
    .unwrap();
    w.add_tensor(PendingTensor {
        name: "w.bf16".into(),
        dtype: DType::BF16,
        shape: vec![10],
    })
    .unwrap();
    w.add_tensor(PendingTensor {
        name: "w.q8".into(),
        dtype: DType::Q8_0,
        shape: vec![2, 64],
    })
    .unwrap();
    (w, data)
}

fn write_sample(name: &str) -> (std::path::PathBuf, Vec<Vec<u8>>) {
    let (w, data) = sample();
    let path = tmp(name);
    let d = data.clone();
    w.write(&path, |i, _| Ok(d[i].clone())).unwrap();
    (path, data)
}

#[test]
fn round_trip_preserves_metadata_and_tensors() {
    let (path, data) = write_sample("rt");
    let f = ModelFile::open(&path).unwrap();
    let h = f.header();
    assert_eq!(h.alignment, 64);
    assert_eq!(h.get("a.i16"), Some(&Value::I16(-700)));
    assert_eq!(h.get("a.f64"), Some(&Value::F64(-2.5)));
    assert_eq!(h.get("a.str").and_then(Value::as_str), Some("héllo"));
    assert_eq!(
        h.get("a.nested").and_then(Value::as_array).map(|a| a.len()),
        Some(1)
    );
    for t in &h.tensors {
        assert_eq!(t.offset % 64, 0, "{} aligned", t.name);
    }
    let t = f.tensor("w.f32").unwrap();
    assert_eq!(t.shape(), vec![6, 5]);
    assert_eq!(t.bytes(), &data[0][..]);
    let v = t.as_f32().unwrap();
    assert_eq!(v[7], 0.5);
    // Zero copy: the view points into the file image.
    let m = t.matrix().unwrap();
    assert_eq!((m.rows(), m.cols()), (6, 5));
    assert_eq!(m.get(1, 2), v[7]);
    let q = f.tensor("w.q8").unwrap().matrix().unwrap();
    assert_eq!(q.dtype(), DType::Q8_0);
    assert!((q.get(1, 3) - (((64 + 3) * 7 % 13) as f32 - 6.0)).abs() < 0.03);
    assert!(f.tensor("w.bf16").unwrap().as_f32().is_err());
    assert!(matches!(
        f.tensor("nope"),
        Err(WeightsError::MissingTensor(_))
    ));
    assert!(f.tensor("w.f32").unwrap().expect_shape(&[5, 6]).is_err());
}

#[test]
fn failed_write_leaves_no_file() {
    let (w, _) = sample();
    let path = tmp("fail");
    let _ = std::fs::remove_file(&path);
    let err = w.write(&path, |i, _| {
        if i == 2 {
            Ok(vec![0; 3])
        } else {
            Ok(vec![0; 120])
        }
    });
    assert!(err.is_err());
    assert!(!path.exists());
    let leftovers = std::fs::read_dir(path.parent().unwrap()).unwrap().count();
    assert_eq!(leftovers, 0, "partial file removed");
}

fn header_of(bytes: &[u8]) -> Result<Gguf, WeightsError> {
    Gguf::parse(bytes)
}

#[test]
fn malformed_headers_are_named_errors() {
    let (path, _) = write_sample("bad");
    let good = std::fs::read(&path).unwrap();
    assert!(header_of(&good).is_ok());

    let mut b = good.clone();
    b[0] = b'X';
    assert!(matches!(header_of(&b), Err(WeightsError::BadMagic(_))));

    let mut b = good.clone();
    b[4] = 2;
    assert!(matches!(
        header_of(&b),
        Err(WeightsError::UnsupportedVersion(2))
    ));

    // Tensor count far beyond what the file could hold: refused before allocating.
    let mut b = good.clone();
    b[8..16].copy_from_slice(&u64::MAX.to_le_bytes());
    assert!(matches!(header_of(&b), Err(WeightsError::TooLarge { .. })));

    // Truncation anywhere in the header.
    let h = header_of(&good).unwrap();
    for cut in [3, 12, 30, 100, h.data_offset - 1] {
        assert!(header_of(&good[..cut]).is_err(), "cut at {cut}");
    }
    // Truncated data: the last tensor would run past the end.
    assert!(matches!(
        header_of(&good[..good.len() - 1]),
        Err(WeightsError::BadOffset { .. })
    ));

    // First key's length inflated past the file.
    let mut b = good.clone();
    b[24..32].copy_from_slice(&(1u64 << 40).to_le_bytes());
    assert!(header_of(&b).is_err());
}

#[test]
fn overlapping_misaligned_and_bad_shapes_are_rejected() {
    // Hand-built files: one or two tensors with chosen offsets and dims.
    fn build(tensors: &[(&str, &[u64], u32, u64)], data_len: usize, align: Option<u32>) -> Vec<u8> {
        let mut b = Vec::new();
        b.extend_from_slice(b"GGUF");
        b.extend_from_slice(&3u32.to_le_bytes());
        b.extend_from_slice(&(tensors.len() as u64).to_le_bytes());
        b.extend_from_slice(&(align.is_some() as u64).to_le_bytes());
        if let Some(a) = align {
            let k = b"general.alignment";
            b.extend_from_slice(&(k.len() as u64).to_le_bytes());
            b.extend_from_slice(k);
            b.extend_from_slice(&4u32.to_le_bytes());
            b.extend_from_slice(&a.to_le_bytes());
        }
        for (name, dims, ty, off) in tensors {
            b.extend_from_slice(&(name.len() as u64).to_le_bytes());
            b.extend_from_slice(name.as_bytes());
            b.extend_from_slice(&(dims.len() as u32).to_le_bytes());
            for d in *dims {
                b.extend_from_slice(&d.to_le_bytes());
            }
            b.extend_from_slice(&ty.to_le_bytes());
            b.extend_from_slice(&off.to_le_bytes());
        }
        let a = align.unwrap_or(32) as usize;
        b.resize(b.len().div_ceil(a) * a + data_len, 0);
        b
    }
    assert!(Gguf::parse(&build(&[("a", &[8], 0, 0), ("b", &[8], 0, 32)], 64, None)).is_ok());
    assert!(matches!(
        Gguf::parse(&build(&[("a", &[16], 0, 0), ("b", &[8], 0, 32)], 96, None)),
        Err(WeightsError::Overlap { .. })
    ));
    assert!(matches!(
        Gguf::parse(&build(&[("a", &[8], 0, 4)], 64, None)),
        Err(WeightsError::BadOffset { .. })
    ));
    assert!(matches!(
        Gguf::parse(&build(&[("a", &[8], 0, 0), ("a", &[8], 0, 32)], 64, None)),
        Err(WeightsError::DuplicateTensor(_))
    ));
    assert!(matches!(
        Gguf::parse(&build(&[("a", &[0], 0, 0)], 64, None)),
        Err(WeightsError::BadShape { .. })
    ));
    assert!(matches!(
        Gguf::parse(&build(&[("a", &[1, 1, 1, 1, 1], 0, 0)], 64, None)),
        Err(WeightsError::BadShape { .. })
    ));
    assert!(matches!(
        Gguf::parse(&build(&[("q", &[33], 8, 0)], 64, None)),
        Err(WeightsError::BadShape { .. })
    ));
    assert!(matches!(
        Gguf::parse(&build(&[("x", &[8], 99, 0)], 64, None)),
        Err(WeightsError::UnsupportedType { .. })
    ));
    assert!(
        Gguf::parse(&build(
            &[("a", &[u32::MAX as u64, u32::MAX as u64, 4], 0, 0)],
            64,
            None
        ))
        .is_err()
    );
    assert!(matches!(
        Gguf::parse(&build(&[("a", &[8], 0, 0)], 64, Some(48))),
        Err(WeightsError::WrongKey { .. })
    ));
    assert!(Gguf::parse(&build(&[("a", &[8], 0, 0)], 64, Some(64))).is_ok());
}
