//! GPU tensors: a storage buffer with a shape and an element type, upload and readback.

use std::sync::Arc;

use crate::device::GpuContext;
use crate::error::{Error, Result};

/// Element type of a tensor in GPU memory.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Hash, PartialOrd, Ord)]
pub enum DType {
    F32,
    F16,
    /// Counts and flags written by kernels (e.g. the non-finite output check); on the host they
    /// are converted to and from f32 like the float types (exact up to 2^24).
    U32,
}

impl DType {
    pub fn size(self) -> usize {
        match self {
            DType::F32 => 4,
            DType::F16 => 2,
            DType::U32 => 4,
        }
    }

    /// The WGSL scalar type of one element.
    pub fn wgsl(self) -> &'static str {
        match self {
            DType::F32 => "f32",
            DType::F16 => "f16",
            DType::U32 => "u32",
        }
    }
}

/// Number of elements of a shape (1 for a scalar).
pub fn numel(shape: &[usize]) -> usize {
    shape.iter().product()
}

/// Buffer sizes are rounded up to 16 bytes: vec4 loads at the tail stay inside the binding, and
/// f16 tensors of odd length still have a valid (4-byte multiple) binding size.
pub fn padded_bytes(n_bytes: usize) -> u64 {
    (n_bytes.max(16) as u64).div_ceil(16) * 16
}

pub(crate) const STORAGE_USAGE: wgpu::BufferUsages =
    wgpu::BufferUsages::STORAGE.union(wgpu::BufferUsages::COPY_DST).union(wgpu::BufferUsages::COPY_SRC);

/// A tensor resident on the GPU. Cloning shares the buffer.
#[derive(Clone, Debug)]
pub struct GpuTensor {
    pub buffer: Arc<wgpu::Buffer>,
    pub shape: Vec<usize>,
    pub dtype: DType,
}

impl GpuTensor {
    pub fn numel(&self) -> usize {
        numel(&self.shape)
    }

    pub fn byte_len(&self) -> usize {
        self.numel() * self.dtype.size()
    }

    /// Upload f32 data (converted to f16 if `dtype` is F16).
    pub fn from_f32(ctx: &GpuContext, label: &str, shape: &[usize], data: &[f32], dtype: DType) -> Result<Self> {
        if data.len() != numel(shape) {
            return Err(Error::InvalidArgument(format!(
                "tensor '{label}': {} values given for shape {shape:?} ({} elements)",
                data.len(),
                numel(shape)
            )));
        }
        let bytes = encode(data, dtype);
        Self::from_bytes(ctx, label, shape, dtype, &bytes)
    }

    /// Upload raw little-endian bytes of `dtype`.
    pub fn from_bytes(ctx: &GpuContext, label: &str, shape: &[usize], dtype: DType, bytes: &[u8]) -> Result<Self> {
        let want = numel(shape) * dtype.size();
        if bytes.len() != want {
            return Err(Error::InvalidArgument(format!(
                "tensor '{label}': {} bytes given for shape {shape:?} of {dtype:?} ({want} bytes)",
                bytes.len()
            )));
        }
        check_binding_size(ctx, label, want as u64)?;
        let buffer = create_buffer_with_data(ctx, label, bytes, STORAGE_USAGE)?;
        Ok(Self { buffer: Arc::new(buffer), shape: shape.to_vec(), dtype })
    }

    /// An uninitialised tensor (contents are whatever the allocator gives: zero on wgpu).
    pub fn empty(ctx: &GpuContext, label: &str, shape: &[usize], dtype: DType) -> Result<Self> {
        let bytes = numel(shape) * dtype.size();
        let buffer = create_storage_buffer(ctx, label, bytes as u64)?;
        Ok(Self { buffer: Arc::new(buffer), shape: shape.to_vec(), dtype })
    }

    /// Read the tensor back as f32 (one staging copy, blocking).
    pub fn to_f32(&self, ctx: &GpuContext) -> Result<Vec<f32>> {
        let mut v = read_back(ctx, &[self])?;
        Ok(v.pop().unwrap_or_default())
    }

    /// Overwrite the contents from f32 values (converted to the tensor's dtype).
    pub fn write_f32(&self, ctx: &GpuContext, data: &[f32]) -> Result<()> {
        if data.len() != self.numel() {
            return Err(Error::InvalidArgument(format!(
                "write of {} values into a tensor of shape {:?}",
                data.len(),
                self.shape
            )));
        }
        ctx.queue.write_buffer(&self.buffer, 0, &encode_for_write(data, self.dtype));
        Ok(())
    }
}

/// f32 values to the little-endian bytes of `dtype`.
pub fn encode(data: &[f32], dtype: DType) -> Vec<u8> {
    match dtype {
        DType::F32 => bytemuck::cast_slice(data).to_vec(),
        DType::F16 => {
            let h: Vec<half::f16> = data.iter().map(|&v| half::f16::from_f32(v)).collect();
            bytemuck::cast_slice(&h).to_vec()
        }
        DType::U32 => data.iter().flat_map(|&v| (v as u32).to_le_bytes()).collect(),
    }
}

/// [`encode`] zero-padded to a multiple of 4 bytes, the copy alignment of `Queue::write_buffer`
/// (an odd-length f16 tensor is 2 bytes short; its buffer is padded, so the write fits).
pub fn encode_for_write(data: &[f32], dtype: DType) -> Vec<u8> {
    let mut b = encode(data, dtype);
    b.resize(b.len().next_multiple_of(wgpu::COPY_BUFFER_ALIGNMENT as usize), 0);
    b
}

/// Little-endian bytes of `dtype` to f32 values.
pub fn decode(bytes: &[u8], dtype: DType, n: usize) -> Vec<f32> {
    match dtype {
        DType::F32 => bytemuck::pod_collect_to_vec::<u8, f32>(&bytes[..n * 4]),
        DType::F16 => {
            bytemuck::pod_collect_to_vec::<u8, half::f16>(&bytes[..n * 2]).into_iter().map(f32::from).collect()
        }
        DType::U32 => bytemuck::pod_collect_to_vec::<u8, u32>(&bytes[..n * 4]).into_iter().map(|v| v as f32).collect(),
    }
}

pub(crate) fn check_binding_size(ctx: &GpuContext, label: &str, bytes: u64) -> Result<()> {
    let max = ctx.caps.max_storage_buffer_binding_size.min(ctx.caps.max_buffer_size);
    if bytes > max {
        return Err(Error::AdapterLimit {
            adapter: ctx.adapter_info.name.clone(),
            details: format!(
                "tensor '{label}' needs a {bytes}-byte storage binding, the device allows {max} \
                 (max_storage_buffer_binding_size)"
            ),
        });
    }
    Ok(())
}

pub(crate) fn create_storage_buffer(ctx: &GpuContext, label: &str, bytes: u64) -> Result<wgpu::Buffer> {
    check_binding_size(ctx, label, bytes)?;
    ctx.scoped(&format!("allocating buffer '{label}' ({bytes} bytes)"), || {
        ctx.device.create_buffer(&wgpu::BufferDescriptor {
            label: Some(label),
            size: padded_bytes(bytes as usize),
            usage: STORAGE_USAGE,
            mapped_at_creation: false,
        })
    })
}

/// A buffer holding `contents` (zero-padded to [`padded_bytes`]). Not wgpu's `create_buffer_init`:
/// that maps the new buffer and panics inside wgpu when the device is lost, while a plain create
/// and a queue write report a lost device as an error.
pub(crate) fn create_buffer_with_data(
    ctx: &GpuContext,
    label: &str,
    contents: &[u8],
    usage: wgpu::BufferUsages,
) -> Result<wgpu::Buffer> {
    let mut padded = contents.to_vec();
    padded.resize(padded_bytes(contents.len()) as usize, 0);
    ctx.scoped(&format!("allocating buffer '{label}' ({} bytes)", padded.len()), || {
        let buffer = ctx.device.create_buffer(&wgpu::BufferDescriptor {
            label: Some(label),
            size: padded.len() as u64,
            usage: usage | wgpu::BufferUsages::COPY_DST,
            mapped_at_creation: false,
        });
        ctx.queue.write_buffer(&buffer, 0, &padded);
        buffer
    })
}

/// Read several tensors back with one staging buffer, one submit and one map.
pub fn read_back(ctx: &GpuContext, tensors: &[&GpuTensor]) -> Result<Vec<Vec<f32>>> {
    let regions: Vec<(&wgpu::Buffer, u64)> =
        tensors.iter().map(|t| (t.buffer.as_ref(), padded_bytes(t.byte_len()))).collect();
    let total: u64 = regions.iter().map(|r| r.1).sum();
    let staging = ctx.device.create_buffer(&wgpu::BufferDescriptor {
        label: Some("readback staging"),
        size: total.max(16),
        usage: wgpu::BufferUsages::MAP_READ | wgpu::BufferUsages::COPY_DST,
        mapped_at_creation: false,
    });
    let mut enc = ctx.device.create_command_encoder(&wgpu::CommandEncoderDescriptor { label: Some("readback") });
    let mut off = 0;
    for (buf, size) in &regions {
        enc.copy_buffer_to_buffer(buf, 0, &staging, off, *size);
        off += size;
    }
    let idx = ctx.submit(enc.finish());
    ctx.wait(Some(idx))?;
    let bytes = map_read(ctx, &staging, total)?;
    let mut out = Vec::with_capacity(tensors.len());
    let mut off = 0usize;
    for (t, (_, size)) in tensors.iter().zip(&regions) {
        out.push(decode(&bytes[off..], t.dtype, t.numel()));
        off += *size as usize;
    }
    Ok(out)
}

/// Map a MAP_READ buffer and copy out its first `len` bytes.
pub(crate) fn map_read(ctx: &GpuContext, staging: &wgpu::Buffer, len: u64) -> Result<Vec<u8>> {
    let len = len.max(16);
    let slice = staging.slice(..len);
    let (tx, rx) = std::sync::mpsc::channel();
    slice.map_async(wgpu::MapMode::Read, move |r| {
        let _ = tx.send(r);
    });
    ctx.wait(None)?;
    match rx.recv() {
        Ok(Ok(())) => {}
        Ok(Err(e)) => return Err(ctx.lost_or(Error::Device(format!("mapping the readback buffer failed: {e}")))),
        Err(_) => return Err(ctx.lost_or(Error::Device("readback mapping callback never ran".into()))),
    }
    let bytes = {
        let view = slice
            .get_mapped_range()
            .map_err(|e| ctx.lost_or(Error::Device(format!("reading the mapped readback buffer failed: {e}"))))?;
        view.to_vec()
    };
    staging.unmap();
    Ok(bytes)
}
