//! Helpers shared by the golden tests.
#![allow(dead_code)]

use std::path::PathBuf;

use avblip_loader::SafetensorsFile;

/// `tests/fixtures/...` under the repository root.
pub fn fixture(rel: &str) -> PathBuf {
    PathBuf::from(env!("CARGO_MANIFEST_DIR")).join("tests/fixtures").join(rel)
}

/// A golden file written by `weights-tools` (`python -m avblip_tools golden ...`).
pub struct Golden {
    pub file: SafetensorsFile,
}

impl Golden {
    pub fn open(rel: &str) -> Golden {
        let path = fixture(rel);
        Golden { file: SafetensorsFile::open(&path).unwrap_or_else(|e| panic!("{e}")) }
    }
    pub fn has(&self, name: &str) -> bool {
        self.file.info(name).is_some()
    }
    pub fn f32(&self, name: &str) -> Vec<f32> {
        self.file.f32(name).unwrap_or_else(|| panic!("golden tensor {name} missing")).unwrap().as_slice().to_vec()
    }
    pub fn shape(&self, name: &str) -> Vec<usize> {
        self.file.info(name).unwrap_or_else(|| panic!("golden tensor {name} missing")).shape.clone()
    }
    pub fn ids(&self, name: &str) -> Vec<u32> {
        self.file
            .i64(name)
            .unwrap_or_else(|| panic!("golden tensor {name} missing"))
            .unwrap()
            .into_iter()
            .map(|v| v as u32)
            .collect()
    }
    pub fn usizes(&self, name: &str) -> Vec<usize> {
        self.ids(name).into_iter().map(|v| v as usize).collect()
    }
}

/// `|got − want| ≤ atol + rtol·|want|` everywhere; on failure, the first
/// mismatches and the largest difference (llm.c `check_tensor` style).
pub fn assert_close(got: &[f32], want: &[f32], atol: f32, rtol: f32, what: &str) {
    assert_eq!(got.len(), want.len(), "{what}: {} values, expected {}", got.len(), want.len());
    let mut bad = Vec::new();
    let mut max_diff = 0.0f32;
    for (i, (&g, &w)) in got.iter().zip(want).enumerate() {
        let d = (g - w).abs();
        max_diff = max_diff.max(d);
        // Negated on purpose: NaN must count as a mismatch.
        #[allow(clippy::neg_cmp_op_on_partial_ord)]
        if !(d <= atol + rtol * w.abs()) {
            bad.push((i, g, w));
        }
    }
    assert!(
        bad.is_empty(),
        "{what}: {} of {} values differ (max |diff| {max_diff:e}); first (index, got, want): {:?}",
        bad.len(),
        got.len(),
        &bad[..bad.len().min(5)]
    );
}
