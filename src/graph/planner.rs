//! Liveness analysis and buffer assignment for intermediates (pure logic, no GPU).
//!
//! An intermediate lives from the op that first writes it to the op that last touches it. Ops run
//! in order, so two intermediates whose intervals do not overlap can share one buffer. At each op
//! the tensors it defines are placed first and the tensors it last uses are freed afterwards, so an
//! op's output never aliases one of its own inputs (wgpu would reject that binding anyway).

use super::{Access, Op, Storage, TensorId, TensorInfo};
use crate::error::{Error, Result};

/// The result: which pooled buffer ("slot") each intermediate uses, and each slot's size.
#[derive(Clone, Debug, Default)]
pub struct Assignment {
    /// `slot_of[tensor index]` for intermediates, `None` for every other tensor.
    pub slot_of: Vec<Option<usize>>,
    /// Byte size of each slot (max over the tensors placed in it).
    pub slot_bytes: Vec<u64>,
    /// Sum of the sizes of all intermediates (what a one-buffer-per-tensor plan would allocate).
    pub intermediate_bytes: u64,
}

impl Assignment {
    pub fn pooled_bytes(&self) -> u64 {
        self.slot_bytes.iter().sum()
    }
}

/// Check that every tensor read is written earlier (or is an input/external) and compute the
/// intervals, then assign slots best-fit.
pub fn plan(tensors: &[TensorInfo], ops: &[Op]) -> Result<Assignment> {
    let n = tensors.len();
    let mut first: Vec<Option<usize>> = vec![None; n];
    let mut last: Vec<Option<usize>> = vec![None; n];
    let mut written = vec![false; n];

    for (i, op) in ops.iter().enumerate() {
        let uses = op.uses();
        // Reads first: a tensor read by the op that also writes it (ReadWrite) must exist already.
        for &(TensorId(t), access) in &uses {
            let info = &tensors[t];
            let produced = matches!(info.storage, Storage::Intermediate | Storage::Output);
            if matches!(access, Access::Read | Access::ReadWrite) && produced && !written[t] {
                return Err(Error::Graph(format!("op '{}' reads '{}' before any op writes it", op.label, info.name)));
            }
        }
        // A tensor may be bound several times read-only, but a written tensor only once (a buffer
        // cannot be both read-only and writable storage in one dispatch).
        for &(TensorId(t), access) in &uses {
            let bound = uses.iter().filter(|(u, _)| u.0 == t).count();
            if bound > 1 && access != Access::Read {
                return Err(Error::Graph(format!(
                    "op '{}' binds written tensor '{}' twice",
                    op.label, tensors[t].name
                )));
            }
            if matches!(access, Access::Write | Access::ReadWrite) {
                if matches!(tensors[t].storage, Storage::Input | Storage::Placeholder) {
                    return Err(Error::Graph(format!("op '{}' writes input '{}'", op.label, tensors[t].name)));
                }
                written[t] = true;
            }
            first[t].get_or_insert(i);
            last[t] = Some(i);
        }
    }

    let mut a = Assignment { slot_of: vec![None; n], ..Default::default() };
    // Events per op: tensors defined here, tensors released after this op.
    let mut defs: Vec<Vec<usize>> = vec![Vec::new(); ops.len()];
    let mut frees: Vec<Vec<usize>> = vec![Vec::new(); ops.len()];
    for t in 0..n {
        if !matches!(tensors[t].storage, Storage::Intermediate) {
            continue;
        }
        if let (Some(f), Some(l)) = (first[t], last[t]) {
            defs[f].push(t);
            frees[l].push(t);
            a.intermediate_bytes += tensors[t].byte_len() as u64;
        }
    }

    let mut free_slots: Vec<usize> = Vec::new();
    for i in 0..ops.len() {
        for &t in &defs[i] {
            let size = tensors[t].byte_len() as u64;
            // Best fit: the smallest free slot that is big enough, else the biggest free one (it
            // grows), else a new slot.
            let fit = free_slots
                .iter()
                .enumerate()
                .filter(|(_, &s)| a.slot_bytes[s] >= size)
                .min_by_key(|(_, &s)| a.slot_bytes[s])
                .map(|(k, _)| k)
                .or_else(|| free_slots.iter().enumerate().max_by_key(|(_, &s)| a.slot_bytes[s]).map(|(k, _)| k));
            let slot = match fit {
                Some(k) => free_slots.swap_remove(k),
                None => {
                    a.slot_bytes.push(0);
                    a.slot_bytes.len() - 1
                }
            };
            a.slot_bytes[slot] = a.slot_bytes[slot].max(size);
            a.slot_of[t] = Some(slot);
        }
        for &t in &frees[i] {
            if let Some(s) = a.slot_of[t] {
                free_slots.push(s);
            }
        }
    }
    Ok(a)
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::graph::KernelKey;
    use crate::graph::{Binding, Dispatch, OpKind};
    use crate::tensor::DType;

    fn t(name: &str, n: usize, storage: Storage) -> TensorInfo {
        TensorInfo { name: name.into(), shape: vec![n], dtype: DType::F32, storage }
    }

    fn op(label: &str, reads: &[usize], writes: &[usize]) -> Op {
        let mut bindings = Vec::new();
        for &r in reads {
            bindings.push(Binding { slot: bindings.len() as u32 + 1, tensor: TensorId(r), access: Access::Read });
        }
        for &w in writes {
            bindings.push(Binding { slot: bindings.len() as u32 + 1, tensor: TensorId(w), access: Access::Write });
        }
        Op {
            label: label.into(),
            stage: "s".into(),
            kind: OpKind::Dispatch(Dispatch {
                key: KernelKey::new("elementwise", "main", vec![]),
                params: vec![0; 16],
                bindings,
                workgroups: [1, 1, 1],
                flops: 0,
                bytes: 0,
            }),
        }
    }

    #[test]
    fn chain_reuses_buffers_and_never_aliases_an_op_with_itself() {
        // in -> a -> b -> c -> d -> out: at most two intermediates are alive at once.
        let mut ts = vec![t("in", 100, Storage::Input)];
        for (k, n) in ["a", "b", "c", "d"].iter().enumerate() {
            ts.push(t(n, 100 + 10 * k, Storage::Intermediate));
        }
        ts.push(t("out", 100, Storage::Output));
        let ops = vec![
            op("0", &[0], &[1]),
            op("1", &[1], &[2]),
            op("2", &[2], &[3]),
            op("3", &[3], &[4]),
            op("4", &[4], &[5]),
        ];
        let a = plan(&ts, &ops).unwrap();
        assert_eq!(a.slot_bytes.len(), 2, "{a:?}");
        assert!(a.pooled_bytes() < a.intermediate_bytes);
        for o in &ops {
            let slots: Vec<_> = o.uses().iter().filter_map(|(t, _)| a.slot_of[t.0]).collect();
            let uniq: std::collections::HashSet<_> = slots.iter().collect();
            assert_eq!(uniq.len(), slots.len(), "op {} aliases itself", o.label);
        }
        assert!(a.slot_of[0].is_none() && a.slot_of[5].is_none());
    }

    #[test]
    fn long_lived_tensor_keeps_its_buffer() {
        // a is used by the last op: it must not share with b or c.
        let ts = vec![
            t("in", 8, Storage::Input),
            t("a", 8, Storage::Intermediate),
            t("b", 8, Storage::Intermediate),
            t("c", 8, Storage::Intermediate),
            t("out", 8, Storage::Output),
        ];
        let ops = vec![op("0", &[0], &[1]), op("1", &[1], &[2]), op("2", &[2], &[3]), op("3", &[1, 3], &[4])];
        let a = plan(&ts, &ops).unwrap();
        let sa = a.slot_of[1].unwrap();
        assert_ne!(Some(sa), a.slot_of[2]);
        assert_ne!(Some(sa), a.slot_of[3]);
        // b is dead after op 2, so c may reuse b's slot? No: c is defined at op 2 where b is read.
        assert_ne!(a.slot_of[2], a.slot_of[3]);
    }

    #[test]
    fn read_before_write_is_an_error() {
        let ts = vec![t("a", 8, Storage::Intermediate), t("out", 8, Storage::Output)];
        let ops = vec![op("0", &[0], &[1])];
        let e = plan(&ts, &ops).unwrap_err().to_string();
        assert!(e.contains("reads 'a' before any op writes it"), "{e}");
    }

    #[test]
    fn writing_an_input_is_an_error() {
        let ts = vec![t("in", 8, Storage::Input)];
        let ops = vec![op("0", &[], &[0])];
        assert!(plan(&ts, &ops).unwrap_err().to_string().contains("writes input"));
    }
}
