//! One test per loader error class: each message must name the culprit.

use std::collections::HashMap;
use std::path::{Path, PathBuf};

use avblip_loader::{Checkpoint, LoadError, read_json};
use safetensors::tensor::{Dtype, TensorView};

/// A fresh empty directory under the system temp dir.
fn tmpdir(name: &str) -> PathBuf {
    let d = std::env::temp_dir().join(format!("avblip-loader-{}-{name}", std::process::id()));
    let _ = std::fs::remove_dir_all(&d);
    std::fs::create_dir_all(&d).unwrap();
    d
}

/// Writes `tensors` (name → (dtype, shape, bytes)) to `path`.
fn write(path: &Path, tensors: &[(&str, Dtype, Vec<usize>, Vec<u8>)]) {
    let views: Vec<(String, TensorView<'_>)> =
        tensors.iter().map(|(n, d, s, b)| (n.to_string(), TensorView::new(*d, s.clone(), b).unwrap())).collect();
    safetensors::serialize_to_file(views, None::<HashMap<String, String>>, path).unwrap();
}

fn f32_bytes(v: &[f32]) -> Vec<u8> {
    v.iter().flat_map(|x| x.to_le_bytes()).collect()
}

fn msg(r: Result<Checkpoint, LoadError>) -> String {
    match r {
        Ok(_) => panic!("expected an error"),
        Err(e) => e.to_string(),
    }
}

#[test]
fn missing_directory_is_named() {
    let p = std::env::temp_dir().join("avblip-no-such-dir-xyz");
    let m = msg(Checkpoint::open(&p));
    assert!(m.contains("avblip-no-such-dir-xyz") && m.contains("no such file or directory"), "{m}");
}

#[test]
fn directory_without_weights_says_what_was_looked_for() {
    let d = tmpdir("empty");
    let m = msg(Checkpoint::open(&d));
    assert!(m.contains(&d.display().to_string()) && m.contains("model.safetensors"), "{m}");
    std::fs::write(d.join("pytorch_model.bin"), b"not really").unwrap();
    let m = msg(Checkpoint::open(&d));
    assert!(m.contains("pytorch_model.bin") && m.contains("safetensors"), "{m}");
}

#[test]
fn truncated_file_is_reported_with_sizes() {
    let d = tmpdir("trunc");
    let p = d.join("model.safetensors");
    write(&p, &[("a", Dtype::F32, vec![4, 4], f32_bytes(&[1.0; 16]))]);
    let bytes = std::fs::read(&p).unwrap();
    std::fs::write(&p, &bytes[..bytes.len() - 10]).unwrap();
    let m = msg(Checkpoint::open(&d));
    assert!(m.contains("model.safetensors") && m.contains("truncated") && m.contains("64 bytes"), "{m}");
    // Cut inside the header.
    std::fs::write(&p, &bytes[..20]).unwrap();
    let m = msg(Checkpoint::open(&d));
    assert!(m.contains("model.safetensors") && m.contains("truncated"), "{m}");
    std::fs::write(&p, &bytes[..3]).unwrap();
    let m = msg(Checkpoint::open(&d));
    assert!(m.contains("truncated: 3 bytes"), "{m}");
}

#[test]
fn over_large_header_is_rejected_before_reading_it() {
    let d = tmpdir("huge");
    let p = d.join("model.safetensors");
    let mut bytes = (1u64 << 40).to_le_bytes().to_vec();
    bytes.extend_from_slice(b"{}");
    std::fs::write(&p, bytes).unwrap();
    let m = msg(Checkpoint::open(&d));
    assert!(m.contains("model.safetensors") && m.contains("over the") && m.contains("limit"), "{m}");
}

#[test]
fn corrupt_header_is_reported() {
    let d = tmpdir("corrupt");
    let p = d.join("model.safetensors");
    let header = b"{\"a\": {\"dtype\": \"F32\", \"shape\": [2], \"data_offsets\": [0, 8]}";
    let mut bytes = (header.len() as u64).to_le_bytes().to_vec();
    bytes.extend_from_slice(header);
    bytes.extend_from_slice(&[0; 8]);
    std::fs::write(&p, bytes).unwrap();
    let m = msg(Checkpoint::open(&d));
    assert!(m.contains("model.safetensors") && m.contains("corrupt header"), "{m}");
}

#[test]
fn missing_tensor_names_tensor_and_checkpoint_with_a_hint() {
    let d = tmpdir("missing");
    write(&d.join("model.safetensors"), &[("decoder.fc1.weight", Dtype::F32, vec![2], f32_bytes(&[1.0, 2.0]))]);
    let ck = Checkpoint::open(&d).unwrap();
    let m = ck.f32("model.decoder.fc1.weight", &[2]).unwrap_err().to_string();
    assert!(m.contains("`model.decoder.fc1.weight`") && m.contains(&d.display().to_string()), "{m}");
    assert!(m.contains("decoder.fc1.weight` exists"), "hint expected: {m}");
}

#[test]
fn wrong_shape_gives_expected_and_found() {
    let d = tmpdir("shape");
    write(&d.join("model.safetensors"), &[("w", Dtype::F32, vec![2, 3], f32_bytes(&[0.0; 6]))]);
    let ck = Checkpoint::open(&d).unwrap();
    let m = ck.f32("w", &[3, 2]).unwrap_err().to_string();
    assert!(
        m.contains("`w`") && m.contains("[2, 3]") && m.contains("expected [3, 2]") && m.contains("model.safetensors"),
        "{m}"
    );
}

#[test]
fn unsupported_dtype_names_tensor_and_dtype() {
    let d = tmpdir("dtype");
    write(&d.join("model.safetensors"), &[("ids", Dtype::I64, vec![2], vec![0; 16])]);
    let ck = Checkpoint::open(&d).unwrap();
    let m = ck.f32("ids", &[2]).unwrap_err().to_string();
    assert!(m.contains("`ids`") && m.contains("I64") && m.contains("F32, F16, BF16"), "{m}");
}

#[test]
fn f16_and_bf16_convert_and_aligned_f32_is_zero_copy() {
    let d = tmpdir("dtypes");
    let h: Vec<u8> = [1.5f32, -2.0].iter().flat_map(|v| half::f16::from_f32(*v).to_le_bytes()).collect();
    let b: Vec<u8> = [0.25f32, 3.0].iter().flat_map(|v| half::bf16::from_f32(*v).to_le_bytes()).collect();
    write(
        &d.join("model.safetensors"),
        &[
            ("h", Dtype::F16, vec![2], h),
            ("b", Dtype::BF16, vec![2], b),
            ("f", Dtype::F32, vec![2], f32_bytes(&[7.0, 8.0])),
        ],
    );
    let ck = Checkpoint::open(&d).unwrap();
    assert_eq!(ck.f32("h", &[2]).unwrap().as_slice(), &[1.5, -2.0]);
    assert_eq!(ck.f32("b", &[2]).unwrap().as_slice(), &[0.25, 3.0]);
    let f = ck.f32("f", &[2]).unwrap();
    assert_eq!(f.as_slice(), &[7.0, 8.0]);
    assert!(f.is_zero_copy());
}

#[test]
fn sharded_index_errors_name_the_shard() {
    let d = tmpdir("shards");
    write(&d.join("a.safetensors"), &[("x", Dtype::F32, vec![1], f32_bytes(&[1.0]))]);
    std::fs::write(
        d.join("model.safetensors.index.json"),
        r#"{"weight_map": {"x": "a.safetensors", "y": "b.safetensors"}}"#,
    )
    .unwrap();
    let m = msg(Checkpoint::open(&d));
    assert!(m.contains("model.safetensors.index.json") && m.contains("`b.safetensors`"), "{m}");
    write(&d.join("b.safetensors"), &[("z", Dtype::F32, vec![1], f32_bytes(&[1.0]))]);
    let m = msg(Checkpoint::open(&d));
    assert!(m.contains("`y`") && m.contains("b.safetensors"), "{m}");
    std::fs::write(
        d.join("model.safetensors.index.json"),
        r#"{"weight_map": {"x": "a.safetensors", "z": "b.safetensors"}}"#,
    )
    .unwrap();
    let ck = Checkpoint::open(&d).unwrap();
    assert!(ck.contains("x") && ck.contains("z"));
}

#[test]
fn invalid_json_names_the_file() {
    let d = tmpdir("json");
    let p = d.join("config.json");
    std::fs::write(&p, "{\"hidden_size\": 32,").unwrap();
    let e = read_json::<serde_json::Value>(&p).unwrap_err().to_string();
    assert!(e.contains("config.json") && e.contains("invalid JSON"), "{e}");
}
