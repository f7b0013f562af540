//! The static graph: the model is described once as ops over tensors of known shapes, then
//! compiled into a [`Plan`] (buffers assigned by liveness, pipelines and bind groups created,
//! per-op parameters in one uniform buffer). A run writes the inputs, records one command encoder,
//! submits once and reads the outputs back with one staging copy.
//!
//! The three steps live in their own files: this builder, [`planner`] (liveness and buffer
//! assignment, pure logic) and [`executor`] (GPU objects and the per-frame run).

pub mod executor;
pub mod kernel;
pub mod planner;

pub use executor::{Plan, PlanStats, RunOutputs, StageWork};
pub use kernel::{Define, KernelKey, Pipelines};

use crate::device::GpuContext;
use crate::error::{Error, Result};
use crate::tensor::{numel, DType, GpuTensor};

/// Handle of a tensor in a [`Graph`].
#[derive(Clone, Copy, Debug, PartialEq, Eq, Hash, PartialOrd, Ord)]
pub struct TensorId(pub(crate) usize);

/// Where a tensor's memory comes from.
#[derive(Clone, Debug)]
pub enum Storage {
    /// Written by the caller before each run.
    Input,
    /// Produced by an op and read back after each run (own buffer, never reused).
    Output,
    /// Produced and consumed inside a run; shares pooled buffers with tensors of disjoint lifetime.
    Intermediate,
    /// A buffer owned outside the graph (weights, session state), bound as is.
    External(GpuTensor),
    /// Fills a binding that a kernel variant declares but never reads (e.g. the bias of a matmul
    /// without bias): WGSL cannot drop a declaration by a constant, so something must be bound.
    Placeholder,
}

#[derive(Clone, Debug)]
pub struct TensorInfo {
    pub name: String,
    pub shape: Vec<usize>,
    pub dtype: DType,
    pub storage: Storage,
}

impl TensorInfo {
    pub fn byte_len(&self) -> usize {
        numel(&self.shape) * self.dtype.size()
    }
}

/// How a dispatch uses a bound tensor.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum Access {
    Read,
    Write,
    /// Read and written by the same dispatch (in-place update).
    ReadWrite,
}

/// One binding of a dispatch: WGSL `@binding(slot)` gets `tensor`.
#[derive(Clone, Debug)]
pub struct Binding {
    pub slot: u32,
    pub tensor: TensorId,
    pub access: Access,
}

/// One compute dispatch.
#[derive(Clone, Debug)]
pub struct Dispatch {
    pub key: KernelKey,
    /// Uniform parameters, bound at `@binding(0)`. Every kernel takes at least its sizes.
    pub params: Vec<u8>,
    pub bindings: Vec<Binding>,
    pub workgroups: [u32; 3],
    /// Arithmetic work and compulsory memory traffic, for the per-stage performance table.
    pub flops: u64,
    pub bytes: u64,
}

#[derive(Clone, Debug)]
pub enum OpKind {
    Dispatch(Dispatch),
    /// Buffer-to-buffer copy of a whole tensor (e.g. carrying state to the next frame), into `dst`
    /// from byte `dst_offset` on (a part of a tensor made in parts).
    Copy {
        src: TensorId,
        dst: TensorId,
        dst_offset: u64,
    },
}

#[derive(Clone, Debug)]
pub struct Op {
    pub label: String,
    pub stage: String,
    pub kind: OpKind,
}

impl Op {
    /// (tensor, access) pairs this op touches.
    pub fn uses(&self) -> Vec<(TensorId, Access)> {
        match &self.kind {
            OpKind::Dispatch(d) => d.bindings.iter().map(|b| (b.tensor, b.access)).collect(),
            OpKind::Copy { src, dst, .. } => vec![(*src, Access::Read), (*dst, Access::Write)],
        }
    }
}

/// Graph builder. Kernel modules add ops through [`Graph::dispatch`]; the model builds its
/// network from those.
///
/// `T` is what the kernels build for (for the engine `kernels::Target`: adapter class, tiles,
/// f16, subgroup size), carried for them and never read here, so this module knows no kernel;
/// `kernels::Graph` is the graph the kernels and the model use.
pub struct Graph<T> {
    pub(crate) tensors: Vec<TensorInfo>,
    pub(crate) ops: Vec<Op>,
    stage: String,
    max_workgroups_per_dim: u32,
    target: T,
}

impl<T> Graph<T> {
    /// An empty graph for `ctx`'s device (its dispatch limit) whose kernels build for `target`.
    pub fn with_target(ctx: &GpuContext, target: T) -> Self {
        Self {
            tensors: Vec::new(),
            ops: Vec::new(),
            stage: "main".into(),
            max_workgroups_per_dim: ctx.caps.max_compute_workgroups_per_dimension,
            target,
        }
    }

    /// What the kernels build this graph for.
    pub fn target(&self) -> &T {
        &self.target
    }

    /// Change what the kernels build for (a tuned tile table, another adapter class) for every
    /// later op.
    pub fn target_mut(&mut self) -> &mut T {
        &mut self.target
    }

    /// The device's `max_compute_workgroups_per_dimension`, which [`dispatch`](Self::dispatch)
    /// enforces.
    pub fn max_workgroups_per_dim(&self) -> u32 {
        self.max_workgroups_per_dim
    }

    fn add(&mut self, name: &str, shape: &[usize], dtype: DType, storage: Storage) -> TensorId {
        self.tensors.push(TensorInfo { name: name.to_string(), shape: shape.to_vec(), dtype, storage });
        TensorId(self.tensors.len() - 1)
    }

    /// A tensor the caller writes before each run.
    pub fn input(&mut self, name: &str, shape: &[usize], dtype: DType) -> TensorId {
        self.add(name, shape, dtype, Storage::Input)
    }

    /// An intermediate produced by a later op.
    pub fn tensor(&mut self, name: &str, shape: &[usize], dtype: DType) -> TensorId {
        self.add(name, shape, dtype, Storage::Intermediate)
    }

    /// Bind a buffer owned elsewhere (weights, session state).
    pub fn external(&mut self, name: &str, t: &GpuTensor) -> TensorId {
        let (shape, dtype) = (t.shape.clone(), t.dtype);
        self.add(name, &shape, dtype, Storage::External(t.clone()))
    }

    /// A tiny never-read tensor for bindings a kernel variant does not use.
    pub fn placeholder(&mut self) -> TensorId {
        if let Some(i) = self.tensors.iter().position(|t| matches!(t.storage, Storage::Placeholder)) {
            return TensorId(i);
        }
        self.add("unused binding", &[4], DType::F32, Storage::Placeholder)
    }

    /// Read this tensor back after every run.
    pub fn mark_output(&mut self, id: TensorId) -> Result<()> {
        let t = self.info_mut(id)?;
        match t.storage {
            Storage::Intermediate | Storage::Output => {
                t.storage = Storage::Output;
                Ok(())
            }
            _ => Err(Error::Graph(format!("'{}' is an input or external tensor and cannot be an output", t.name))),
        }
    }

    pub fn info(&self, id: TensorId) -> Result<&TensorInfo> {
        self.tensors.get(id.0).ok_or_else(|| Error::Graph(format!("unknown tensor id {}", id.0)))
    }

    fn info_mut(&mut self, id: TensorId) -> Result<&mut TensorInfo> {
        self.tensors.get_mut(id.0).ok_or_else(|| Error::Graph(format!("unknown tensor id {}", id.0)))
    }

    pub fn shape(&self, id: TensorId) -> &[usize] {
        &self.tensors[id.0].shape
    }

    pub fn dtype(&self, id: TensorId) -> DType {
        self.tensors[id.0].dtype
    }

    pub fn name(&self, id: TensorId) -> &str {
        &self.tensors[id.0].name
    }

    /// Ops added from now on belong to `stage` (per-stage timing groups them).
    pub fn set_stage(&mut self, stage: &str) {
        self.stage = stage.to_string();
    }

    pub fn stage(&self) -> &str {
        &self.stage
    }

    /// Give every op a stage of its own, "stage · label", so that profiling times each dispatch
    /// in its own pass (bench --per-dispatch).
    pub fn stage_per_op(&mut self) {
        for op in &mut self.ops {
            op.stage = format!("{} · {}", op.stage, op.label);
        }
    }

    pub fn ops(&self) -> &[Op] {
        &self.ops
    }

    pub fn tensors(&self) -> &[TensorInfo] {
        &self.tensors
    }

    /// The kernel variant of every dispatch, in op order (repeats included): what compiling this
    /// graph asks the registry for.
    pub fn kernel_keys(&self) -> impl Iterator<Item = &KernelKey> {
        self.ops.iter().filter_map(|op| match &op.kind {
            OpKind::Dispatch(d) => Some(&d.key),
            OpKind::Copy { .. } => None,
        })
    }

    /// Add a compute dispatch.
    pub fn dispatch(&mut self, label: &str, d: Dispatch) -> Result<()> {
        for b in &d.bindings {
            self.info(b.tensor)?;
        }
        if d.params.is_empty() || d.params.len() % 4 != 0 {
            return Err(Error::Graph(format!("{label}: params must be a non-empty multiple of 4 bytes")));
        }
        if d.workgroups.iter().any(|&w| w > self.max_workgroups_per_dim) {
            return Err(Error::Graph(format!(
                "{label}: dispatch {:?} exceeds max_compute_workgroups_per_dimension {}",
                d.workgroups, self.max_workgroups_per_dim
            )));
        }
        self.ops.push(Op { label: label.to_string(), stage: self.stage.clone(), kind: OpKind::Dispatch(d) });
        Ok(())
    }

    /// Copy `src` into `dst` (same byte size).
    pub fn copy(&mut self, label: &str, src: TensorId, dst: TensorId) -> Result<()> {
        let (a, b) = (self.info(src)?.byte_len(), self.info(dst)?.byte_len());
        if a != b {
            return Err(Error::Graph(format!("{label}: copy of {a} bytes into {b} bytes")));
        }
        let kind = OpKind::Copy { src, dst, dst_offset: 0 };
        self.ops.push(Op { label: label.to_string(), stage: self.stage.clone(), kind });
        Ok(())
    }

    /// Copy all of `src` into `dst` at byte `dst_offset`: one part of a tensor that several ops
    /// make in parts. The size and the offset are multiples of 4 bytes (wgpu's copy alignment).
    pub fn copy_into(&mut self, label: &str, src: TensorId, dst: TensorId, dst_offset: usize) -> Result<()> {
        let (a, b) = (self.info(src)?.byte_len(), self.info(dst)?.byte_len());
        if !a.is_multiple_of(4) || !dst_offset.is_multiple_of(4) || dst_offset + a > b {
            return Err(Error::Graph(format!(
                "{label}: copy of {a} bytes to byte {dst_offset} of {b} bytes (multiples of 4, within the tensor)"
            )));
        }
        let kind = OpKind::Copy { src, dst, dst_offset: dst_offset as u64 };
        self.ops.push(Op { label: label.to_string(), stage: self.stage.clone(), kind });
        Ok(())
    }

    /// Spread `n` workgroups over x and y so that neither exceeds the per-dimension limit.
    /// Shaders recover the linear index as `wg.y * num_workgroups.x + wg.x`.
    pub fn grid_1d(&self, n: u32) -> [u32; 3] {
        let max = self.max_workgroups_per_dim.max(1);
        if n <= max {
            [n.max(1), 1, 1]
        } else {
            let y = n.div_ceil(max);
            [n.div_ceil(y), y, 1]
        }
    }

    /// Compile into an executable plan.
    pub fn compile(self, ctx: &GpuContext, pipelines: &dyn Pipelines) -> Result<Plan> {
        executor::Plan::build(self, ctx, pipelines)
    }
}

/// The bytes of a kernel's uniform parameters: its `#[repr(C)]` params struct, which mirrors the
/// WGSL `struct Params` field for field (4-byte scalars and `vec4<u32>`s, explicit padding to a
/// multiple of 16 bytes); tests/kernel_interfaces.rs checks each against naga's layout of the
/// shader.
pub fn params<P: bytemuck::Pod>(p: &P) -> Vec<u8> {
    bytemuck::bytes_of(p).to_vec()
}
