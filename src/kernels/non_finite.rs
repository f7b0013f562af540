//! Output check: the number of non-finite elements (NaN, ±Inf) of each of several tensors, counted
//! on the GPU (`shaders/non_finite.wgsl`) so that the engine can reject a frame whose plan or BEV
//! is not finite by reading back a few u32s instead of scanning every output on the host.

use crate::error::{Error, Result};
use crate::graph::{params, Access, Binding, Dispatch, TensorId};
use crate::kernels::norm::reduce_wg;
use crate::kernels::registry::{Define, KernelKey};
use crate::kernels::Graph;
use crate::tensor::{numel, DType};

/// `struct Params` of shaders/non_finite.wgsl.
#[repr(C)]
#[derive(Clone, Copy, bytemuck::Pod, bytemuck::Zeroable)]
struct NonFiniteParams {
    n: u32,
    chunk: u32,
    n_partials: u32,
    slot: u32,
}

/// At most this many per-workgroup counts per tensor, so that one workgroup sums them quickly.
const MAX_PARTIALS: usize = 1024;

/// A U32 tensor `[tensors.len()]`: element i is the number of NaN/±Inf elements of `tensors[i]`
/// (F32 or F16). Two dispatches per tensor, no atomics: the counts are exact and deterministic.
pub fn count_non_finite(g: &mut Graph, label: &str, tensors: &[TensorId]) -> Result<TensorId> {
    if tensors.is_empty() {
        return Err(Error::Graph(format!("{label}: no tensors to check")));
    }
    let counts = g.tensor(label, &[tensors.len()], DType::U32);
    let wg = reduce_wg(g.target().class);
    for (slot, &x) in tensors.iter().enumerate() {
        let name = g.name(x).to_string();
        let f16 = match g.dtype(x) {
            DType::F32 => false,
            DType::F16 => true,
            DType::U32 => return Err(Error::Graph(format!("{label}: '{name}' is U32, which is always finite"))),
        };
        let n = numel(g.shape(x));
        if n == 0 || u32::try_from(n).is_err() {
            return Err(Error::Graph(format!("{label}: '{name}' has {n} elements (need 1 ..= u32::MAX)")));
        }
        let chunk = n.div_ceil(MAX_PARTIALS).max(wg as usize);
        let n_partials = n.div_ceil(chunk);
        let partials = g.tensor(&format!("{label}.partials[{name}]"), &[n_partials], DType::U32);
        let params = params(&NonFiniteParams {
            n: n as u32,
            chunk: chunk as u32,
            n_partials: n_partials as u32,
            slot: slot as u32,
        });
        let defines = vec![Define::U32("WG", wg), Define::Bool("F16", f16)];
        let bytes = (n * g.dtype(x).size()) as u64;
        g.dispatch(
            &format!("{label}: count {name}"),
            Dispatch {
                key: KernelKey::new("non_finite", "count_partial", defines.clone()),
                params: params.clone(),
                bindings: vec![
                    Binding { slot: 1, tensor: x, access: Access::Read },
                    Binding { slot: 2, tensor: partials, access: Access::Write },
                ],
                workgroups: g.grid_1d(n_partials as u32),
                flops: n as u64,
                bytes,
            },
        )?;
        g.dispatch(
            &format!("{label}: total {name}"),
            Dispatch {
                key: KernelKey::new("non_finite", "count_total", defines),
                params,
                bindings: vec![
                    Binding { slot: 2, tensor: partials, access: Access::Read },
                    Binding { slot: 3, tensor: counts, access: Access::Write },
                ],
                workgroups: [1, 1, 1],
                flops: n_partials as u64,
                bytes: 4 * n_partials as u64,
            },
        )?;
    }
    Ok(counts)
}

/// CPU reference of [`count_non_finite`] for one f32 tensor.
pub fn count_non_finite_reference(x: &[f32]) -> u32 {
    x.iter().filter(|v| !v.is_finite()).count() as u32
}
