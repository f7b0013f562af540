//! The SSR network, stage by stage, named as the paper and the spec name them.

pub mod backbone;
pub mod bev_encoder;
pub mod future_predictor;
pub mod geometry;
pub mod keys;
pub mod planning_head;
pub mod scene_state;
pub mod vars;

use crate::device::Capabilities;
use crate::error::{Error, Result};
use crate::kernels::winograd::ConvAlgo;
use crate::tensor::DType;

/// What a stage's `load` depends on besides the weights (the stages that store no f16 weights
/// and run no convs ignore it).
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq)]
pub struct StageOptions {
    pub precision: Precision,
    /// Algorithm of the backbone's 3×3 stride-1 convs.
    pub conv_algo: ConvAlgo,
}

/// Numeric precision of an engine (`--precision`).
///
/// * `F32`: every tensor f32.
/// * `F16`: conv and encoder linear weights stored in f16, and the backbone + FPN feature maps
///   (the big NHWC tensors, from the stem's output to the FPN lateral) in f16; the kernels
///   convert on load and accumulate in f32. The stem reads the f32 images; `img_feats`, the
///   encoder's activations (residual stream, layer norms, softmax, deformable sampling) and the
///   whole planning head / future predictor, weights included, stay f32.
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq, Hash)]
pub enum Precision {
    #[default]
    F32,
    F16,
}

impl Precision {
    pub fn parse(s: &str) -> Result<Self> {
        match s.trim().to_ascii_lowercase().as_str() {
            "f32" | "fp32" => Ok(Self::F32),
            "f16" | "fp16" => Ok(Self::F16),
            other => Err(Error::InvalidArgument(format!("unknown precision '{other}': expected f32 or f16"))),
        }
    }

    pub fn name(self) -> &'static str {
        match self {
            Self::F32 => "f32",
            Self::F16 => "f16",
        }
    }

    /// Storage type of the conv weights and of the encoder's linear weight matrices.
    pub fn weight_dtype(self) -> DType {
        match self {
            Self::F32 => DType::F32,
            Self::F16 => DType::F16,
        }
    }

    /// Storage type of the backbone and FPN feature maps (not `img_feats`, which stays f32).
    pub fn feature_dtype(self) -> DType {
        self.weight_dtype()
    }

    /// `Error::MissingFeature` where adapter `adapter` with `caps` cannot run this precision.
    pub fn check_supported(self, caps: &Capabilities, adapter: &str) -> Result<()> {
        if self == Self::F16 && !caps.shader_f16 {
            return Err(Error::MissingFeature(format!(
                "--precision f16 needs the SHADER_F16 feature, which adapter '{adapter}' does not offer \
                 (see `ssr-gpu info`); use --precision f32"
            )));
        }
        Ok(())
    }
}

impl std::str::FromStr for Precision {
    type Err = Error;
    fn from_str(s: &str) -> Result<Self> {
        Self::parse(s)
    }
}

impl std::fmt::Display for Precision {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.write_str(self.name())
    }
}
