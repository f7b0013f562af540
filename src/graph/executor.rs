//! The executable plan: every GPU object a run needs is created here once; a run only writes the
//! inputs, records one command encoder, submits once and maps one staging buffer.

use std::collections::HashMap;
use std::sync::atomic::{AtomicU64, Ordering};
use std::sync::Arc;

use super::planner::{self, Assignment};
use super::{Graph, OpKind, Pipelines, Storage, TensorId, TensorInfo};
use crate::device::GpuContext;
use crate::error::{Error, Result};
use crate::tensor::{self, create_storage_buffer, decode, encode, encode_for_write, padded_bytes, DType};

/// Memory and work figures of a compiled plan.
#[derive(Clone, Debug)]
pub struct PlanStats {
    /// Sum of all intermediate tensor sizes.
    pub intermediate_bytes: u64,
    /// Bytes actually allocated for intermediates after liveness-based sharing.
    pub pooled_bytes: u64,
    pub pooled_buffers: usize,
    pub dispatches: usize,
    pub flops: u64,
    /// Per stage, in execution order: (stage, dispatches, FLOPs, compulsory bytes).
    pub stages: Vec<StageWork>,
}

/// The work of one graph stage, for the per-stage performance table.
#[derive(Clone, Debug, PartialEq, Eq)]
pub struct StageWork {
    pub stage: String,
    pub dispatches: usize,
    pub flops: u64,
    pub bytes: u64,
}

/// What one run returns.
#[derive(Clone, Debug, Default)]
pub struct RunOutputs {
    /// Output tensors by name, as f32.
    pub tensors: HashMap<String, Vec<f32>>,
    /// GPU time per stage in nanoseconds, in execution order (empty unless profiling is on and the
    /// adapter has timestamp queries).
    pub stage_ns: Vec<(String, u64)>,
}

enum Step {
    Pass { stage: String, ops: Vec<CompiledDispatch> },
    Copy { src: Arc<wgpu::Buffer>, dst: Arc<wgpu::Buffer>, dst_offset: u64, bytes: u64 },
}

struct CompiledDispatch {
    pipeline: Arc<wgpu::ComputePipeline>,
    bind_group: wgpu::BindGroup,
    workgroups: [u32; 3],
}

struct Profiler {
    query_set: wgpu::QuerySet,
    resolve: wgpu::Buffer,
    readback: wgpu::Buffer,
    count: u32,
}

/// A compiled graph.
pub struct Plan {
    tensors: Vec<TensorInfo>,
    buffers: Vec<Arc<wgpu::Buffer>>,
    steps: Vec<Step>,
    inputs: HashMap<String, TensorId>,
    outputs: Vec<(TensorId, u64)>,
    staging: wgpu::Buffer,
    staging_bytes: u64,
    profiler: Option<Profiler>,
    stats: PlanStats,
    submits: AtomicU64,
    _params: wgpu::Buffer,
}

impl Plan {
    pub(crate) fn build<T>(g: Graph<T>, ctx: &GpuContext, pipelines: &dyn Pipelines) -> Result<Self> {
        let assignment: Assignment = planner::plan(&g.tensors, &g.ops)?;

        // Buffers: pooled slots for intermediates, own buffers for inputs and outputs.
        let slots: Vec<Arc<wgpu::Buffer>> = assignment
            .slot_bytes
            .iter()
            .enumerate()
            .map(|(i, &b)| create_storage_buffer(ctx, &format!("pool {i}"), b).map(Arc::new))
            .collect::<Result<_>>()?;
        let mut buffers = Vec::with_capacity(g.tensors.len());
        let mut inputs = HashMap::new();
        let mut outputs = Vec::new();
        let mut staging_bytes = 0u64;
        for (i, t) in g.tensors.iter().enumerate() {
            let buf = match &t.storage {
                Storage::External(gt) => gt.buffer.clone(),
                Storage::Placeholder => Arc::new(create_storage_buffer(ctx, "unused binding", 16)?),
                Storage::Intermediate => match assignment.slot_of[i] {
                    Some(s) => slots[s].clone(),
                    // Declared but never used: give it a tiny placeholder.
                    None => Arc::new(create_storage_buffer(ctx, &t.name, 16)?),
                },
                Storage::Input => {
                    if inputs.insert(t.name.clone(), TensorId(i)).is_some() {
                        return Err(Error::Graph(format!("two inputs named '{}'", t.name)));
                    }
                    Arc::new(create_storage_buffer(ctx, &t.name, t.byte_len() as u64)?)
                }
                Storage::Output => {
                    outputs.push((TensorId(i), staging_bytes));
                    staging_bytes += padded_bytes(t.byte_len());
                    Arc::new(create_storage_buffer(ctx, &t.name, t.byte_len() as u64)?)
                }
            };
            buffers.push(buf);
        }
        let mut names = std::collections::HashSet::new();
        for (id, _) in &outputs {
            if !names.insert(&g.tensors[id.0].name) {
                return Err(Error::Graph(format!("two outputs named '{}'", g.tensors[id.0].name)));
            }
        }

        // All per-op parameters in one uniform buffer, each at an aligned offset.
        let align = ctx.caps.min_uniform_buffer_offset_alignment.max(16) as usize;
        let mut param_bytes = Vec::new();
        let mut param_offsets = Vec::new();
        for op in &g.ops {
            if let OpKind::Dispatch(d) = &op.kind {
                let off = param_bytes.len().div_ceil(align) * align;
                param_bytes.resize(off, 0);
                param_offsets.push(off as u64);
                param_bytes.extend_from_slice(&d.params);
            }
        }
        param_bytes.resize(param_bytes.len().max(16).div_ceil(16) * 16, 0);
        let params = tensor::create_buffer_with_data(ctx, "op params", &param_bytes, wgpu::BufferUsages::UNIFORM)?;

        // Pipelines (compiled in parallel first) and bind groups; consecutive dispatches of one
        // stage share a compute pass.
        let keys: Vec<&super::KernelKey> = g.kernel_keys().collect();
        pipelines.precompile(ctx, &keys)?;
        let mut steps: Vec<Step> = Vec::new();
        let mut flops = 0u64;
        let mut dispatches = 0usize;
        let mut stages: Vec<StageWork> = Vec::new();
        let mut pi = 0usize;
        for op in &g.ops {
            match &op.kind {
                OpKind::Dispatch(d) => {
                    let pipeline = pipelines.pipeline(ctx, &d.key)?;
                    let layout = pipeline.get_bind_group_layout(0);
                    let mut entries = vec![wgpu::BindGroupEntry {
                        binding: 0,
                        resource: wgpu::BindingResource::Buffer(wgpu::BufferBinding {
                            buffer: &params,
                            offset: param_offsets[pi],
                            size: wgpu::BufferSize::new(d.params.len() as u64),
                        }),
                    }];
                    pi += 1;
                    for b in &d.bindings {
                        let t = &g.tensors[b.tensor.0];
                        entries.push(wgpu::BindGroupEntry {
                            binding: b.slot,
                            resource: wgpu::BindingResource::Buffer(wgpu::BufferBinding {
                                buffer: &buffers[b.tensor.0],
                                offset: 0,
                                size: wgpu::BufferSize::new(padded_bytes(t.byte_len())),
                            }),
                        });
                    }
                    let bind_group =
                        ctx.scoped(&format!("bind group of '{}' ({})", op.label, d.key.label()), || {
                            ctx.device.create_bind_group(&wgpu::BindGroupDescriptor {
                                label: Some(&op.label),
                                layout: &layout,
                                entries: &entries,
                            })
                        })?;
                    let cd = CompiledDispatch { pipeline, bind_group, workgroups: d.workgroups };
                    flops += d.flops;
                    dispatches += 1;
                    match stages.last_mut() {
                        Some(w) if w.stage == op.stage => {
                            w.dispatches += 1;
                            w.flops += d.flops;
                            w.bytes += d.bytes;
                        }
                        _ => stages.push(StageWork {
                            stage: op.stage.clone(),
                            dispatches: 1,
                            flops: d.flops,
                            bytes: d.bytes,
                        }),
                    }
                    match steps.last_mut() {
                        Some(Step::Pass { stage, ops }) if *stage == op.stage => ops.push(cd),
                        _ => steps.push(Step::Pass { stage: op.stage.clone(), ops: vec![cd] }),
                    }
                }
                OpKind::Copy { src, dst, dst_offset } => {
                    let bytes = padded_bytes(g.tensors[src.0].byte_len());
                    let (src, dst) = (buffers[src.0].clone(), buffers[dst.0].clone());
                    steps.push(Step::Copy { src, dst, dst_offset: *dst_offset, bytes });
                }
            }
        }

        let staging = ctx.device.create_buffer(&wgpu::BufferDescriptor {
            label: Some("output staging"),
            size: staging_bytes.max(16),
            usage: wgpu::BufferUsages::MAP_READ | wgpu::BufferUsages::COPY_DST,
            mapped_at_creation: false,
        });

        let stats = PlanStats {
            intermediate_bytes: assignment.intermediate_bytes,
            pooled_bytes: assignment.pooled_bytes(),
            pooled_buffers: slots.len(),
            dispatches,
            flops,
            stages,
        };
        ctx.check_errors()?;
        Ok(Self {
            tensors: g.tensors,
            buffers,
            steps,
            inputs,
            outputs,
            staging,
            staging_bytes,
            profiler: None,
            stats,
            submits: AtomicU64::new(0),
            _params: params,
        })
    }

    pub fn stats(&self) -> &PlanStats {
        &self.stats
    }

    /// Number of queue submits made by runs of this plan so far.
    pub fn submits(&self) -> u64 {
        self.submits.load(Ordering::SeqCst)
    }

    /// Record GPU timestamps around every stage's pass (no-op without TIMESTAMP_QUERY).
    pub fn enable_profiling(&mut self, ctx: &GpuContext) -> bool {
        if !ctx.caps.timestamps {
            return false;
        }
        let passes = self.steps.iter().filter(|s| matches!(s, Step::Pass { .. })).count() as u32;
        let count = (passes * 2).max(2);
        let query_set = ctx.device.create_query_set(&wgpu::QuerySetDescriptor {
            label: Some("stage timestamps"),
            ty: wgpu::QueryType::Timestamp,
            count,
        });
        let size = count as u64 * 8;
        let resolve = ctx.device.create_buffer(&wgpu::BufferDescriptor {
            label: Some("timestamp resolve"),
            size,
            usage: wgpu::BufferUsages::QUERY_RESOLVE | wgpu::BufferUsages::COPY_SRC,
            mapped_at_creation: false,
        });
        let readback = ctx.device.create_buffer(&wgpu::BufferDescriptor {
            label: Some("timestamp readback"),
            size,
            usage: wgpu::BufferUsages::MAP_READ | wgpu::BufferUsages::COPY_DST,
            mapped_at_creation: false,
        });
        self.profiler = Some(Profiler { query_set, resolve, readback, count });
        true
    }

    /// Id of the input named `name`.
    pub fn input_id(&self, name: &str) -> Result<TensorId> {
        self.inputs.get(name).copied().ok_or_else(|| Error::Graph(format!("the graph has no input '{name}'")))
    }

    /// Fill every output and intermediate buffer with `value` (tests poison them with NaN so that
    /// an element a kernel forgets to write shows up).
    pub fn poison(&self, ctx: &GpuContext, value: f32) {
        let mut done = std::collections::HashSet::new();
        for (i, t) in self.tensors.iter().enumerate() {
            if matches!(t.storage, Storage::Output | Storage::Intermediate) {
                let b = &self.buffers[i];
                if done.insert(Arc::as_ptr(b)) {
                    let n = (b.size() / t.dtype.size() as u64) as usize;
                    // NaN converts to 0 as an integer, which is a plausible count: poison integer
                    // tensors with all ones instead.
                    let bytes = match t.dtype {
                        DType::U32 => vec![0xff; n * 4],
                        d => encode(&vec![value; n], d),
                    };
                    ctx.queue.write_buffer(b, 0, &bytes);
                }
            }
        }
    }

    /// Run once. `inputs` are f32 values per input name (converted to each input's dtype); every
    /// input must be given.
    pub fn run(&self, ctx: &GpuContext, inputs: &[(&str, &[f32])]) -> Result<RunOutputs> {
        ctx.check_executes()?;
        if inputs.len() != self.inputs.len() {
            let missing: Vec<&String> = self.inputs.keys().filter(|k| !inputs.iter().any(|(n, _)| n == k)).collect();
            if !missing.is_empty() {
                return Err(Error::InvalidInput(format!("missing graph inputs: {missing:?}")));
            }
        }
        for (name, data) in inputs {
            let id = self.input_id(name)?;
            let t = &self.tensors[id.0];
            if data.len() != tensor::numel(&t.shape) {
                return Err(Error::InvalidInput(format!(
                    "input '{name}' has {} values, shape {:?} needs {}",
                    data.len(),
                    t.shape,
                    tensor::numel(&t.shape)
                )));
            }
            ctx.queue.write_buffer(&self.buffers[id.0], 0, &encode_for_write(data, t.dtype));
        }

        let mut enc = ctx.device.create_command_encoder(&wgpu::CommandEncoderDescriptor { label: Some("frame") });
        let mut stage_names = Vec::new();
        let mut q = 0u32;
        for step in &self.steps {
            match step {
                Step::Pass { stage, ops } => {
                    let ts = self.profiler.as_ref().map(|p| wgpu::ComputePassTimestampWrites {
                        query_set: &p.query_set,
                        beginning_of_pass_write_index: Some(q),
                        end_of_pass_write_index: Some(q + 1),
                    });
                    if ts.is_some() {
                        stage_names.push(stage.clone());
                        q += 2;
                    }
                    let mut pass = enc
                        .begin_compute_pass(&wgpu::ComputePassDescriptor { label: Some(stage), timestamp_writes: ts });
                    for d in ops {
                        pass.set_pipeline(&d.pipeline);
                        pass.set_bind_group(0, &d.bind_group, &[]);
                        pass.dispatch_workgroups(d.workgroups[0], d.workgroups[1], d.workgroups[2]);
                    }
                }
                Step::Copy { src, dst, dst_offset, bytes } => {
                    enc.copy_buffer_to_buffer(src, 0, dst, *dst_offset, *bytes)
                }
            }
        }
        for (id, off) in &self.outputs {
            let bytes = padded_bytes(self.tensors[id.0].byte_len());
            enc.copy_buffer_to_buffer(&self.buffers[id.0], 0, &self.staging, *off, bytes);
        }
        if let Some(p) = &self.profiler {
            let used = q.min(p.count);
            if used > 0 {
                enc.resolve_query_set(&p.query_set, 0..used, &p.resolve, 0);
                enc.copy_buffer_to_buffer(&p.resolve, 0, &p.readback, 0, used as u64 * 8);
            }
        }
        let idx = ctx.submit(enc.finish());
        self.submits.fetch_add(1, Ordering::SeqCst);
        ctx.wait(Some(idx))?;

        let mut out = RunOutputs::default();
        if !self.outputs.is_empty() {
            let bytes = tensor::map_read(ctx, &self.staging, self.staging_bytes)?;
            for (id, off) in &self.outputs {
                let t = &self.tensors[id.0];
                out.tensors.insert(t.name.clone(), decode(&bytes[*off as usize..], t.dtype, tensor::numel(&t.shape)));
            }
        }
        if let Some(p) = &self.profiler {
            if q > 0 {
                let raw = tensor::map_read(ctx, &p.readback, q as u64 * 8)?;
                let ticks: Vec<u64> = bytemuck::pod_collect_to_vec(&raw[..q as usize * 8]);
                let period = ctx.caps.timestamp_period_ns as f64;
                for (k, name) in stage_names.into_iter().enumerate() {
                    let dt = ticks[2 * k + 1].saturating_sub(ticks[2 * k]);
                    out.stage_ns.push((name, (dt as f64 * period) as u64));
                }
            }
        }
        Ok(out)
    }
}
