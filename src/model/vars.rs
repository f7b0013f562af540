//! The one way a stage reads its weights: a [`Vars`] scope over the opened checkpoint, in the
//! manner of candle's `VarBuilder` (`w.pp("layer1").get(shape, "weight")`). Every read checks the
//! dtype (a float type) and the shape, and every error names the full key and the stage.

use std::borrow::Cow;

use crate::device::GpuContext;
use crate::error::{Error, Result};
use crate::tensor::{DType, GpuTensor};
use crate::weights::{Dtype, Weights};

/// A key prefix over the checkpoint. `stage` says in errors who needed the key.
#[derive(Clone)]
pub struct Vars<'a> {
    w: &'a Weights,
    prefix: String,
    stage: &'static str,
}

impl<'a> Vars<'a> {
    /// The root scope (no prefix) of `w`, for `stage` (e.g. "the image backbone/neck").
    pub fn root(w: &'a Weights, stage: &'static str) -> Self {
        Self { w, prefix: String::new(), stage }
    }

    /// The scope `prefix.name` (as candle's `pp`).
    pub fn pp(&self, name: impl std::fmt::Display) -> Self {
        Self { w: self.w, prefix: self.key(&name.to_string()), stage: self.stage }
    }

    /// This scope's prefix (e.g. `img_backbone.layer1.0.conv1`).
    pub fn prefix(&self) -> &str {
        &self.prefix
    }

    /// The full key of `name` in this scope.
    pub fn key(&self, name: &str) -> String {
        if self.prefix.is_empty() {
            name.to_string()
        } else {
            format!("{}.{name}", self.prefix)
        }
    }

    /// The values of `name` as f32, after checking that it is present, of a float dtype
    /// (F32, F16 or BF16) and of `shape`.
    pub fn get(&self, shape: &[usize], name: &str) -> Result<Cow<'a, [f32]>> {
        let key = self.key(name);
        let v = self
            .w
            .get(&key)
            .map_err(|e| Error::InvalidArgument(format!("weights: {e} ({} needs key '{key}')", self.stage)))?;
        if v.shape != shape {
            return Err(Error::InvalidArgument(format!(
                "weights: '{key}' has shape {:?}, expected {shape:?} ({})",
                v.shape, self.stage
            )));
        }
        if !matches!(v.dtype, Dtype::F32 | Dtype::F16 | Dtype::BF16) {
            return Err(Error::InvalidArgument(format!(
                "weights: '{key}' has dtype {}, expected a float type (F32, F16 or BF16) ({})",
                v.dtype, self.stage
            )));
        }
        Ok(v.to_f32())
    }

    /// [`Vars::get`] into an owned vector.
    pub fn get_vec(&self, shape: &[usize], name: &str) -> Result<Vec<f32>> {
        Ok(self.get(shape, name)?.into_owned())
    }

    /// [`Vars::get`] uploaded as one `dtype` tensor labelled with the full key.
    pub fn upload(&self, ctx: &GpuContext, shape: &[usize], name: &str, dtype: DType) -> Result<GpuTensor> {
        let d = self.get(shape, name)?;
        GpuTensor::from_f32(ctx, &self.key(name), shape, &d, dtype)
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::weights::{encode_f32, write_safetensors};

    /// Each failure names the full key (prefix included) and the stage; a good read passes the
    /// values through.
    #[test]
    fn errors_name_the_full_key() {
        let dir = tempfile::tempdir().unwrap();
        let path = dir.path().join("w.safetensors");
        let f = encode_f32(&[1.0, 2.0, 3.0, 4.0]);
        let i: Vec<u8> = [7i64, 8].iter().flat_map(|v| v.to_le_bytes()).collect();
        write_safetensors(
            &path,
            &[("a.layer1.weight", &[2, 2], Dtype::F32, &f), ("a.layer1.count", &[2], Dtype::I64, &i)],
            None,
        )
        .unwrap();
        let w = Weights::open_unchecked(&path).unwrap();
        let v = Vars::root(&w, "the test stage").pp("a").pp("layer1");
        assert_eq!(v.prefix(), "a.layer1");
        assert_eq!(&*v.get(&[2, 2], "weight").unwrap(), &[1.0, 2.0, 3.0, 4.0]);
        let e = v.get(&[4], "weight").unwrap_err().to_string();
        assert!(e.contains("'a.layer1.weight'") && e.contains("[4]") && e.contains("the test stage"), "{e}");
        let e = v.get(&[2], "count").unwrap_err().to_string();
        assert!(e.contains("'a.layer1.count'") && e.contains("dtype"), "{e}");
        let e = v.get(&[2], "bias").unwrap_err().to_string();
        assert!(e.contains("a.layer1.bias") && e.contains("the test stage"), "{e}");
    }
}
