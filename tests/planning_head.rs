//! The whole planning head (ssr-head.md §2) and the Future Feature Predictor (§4) on the device
//! against their Rust CPU references (`head_reference`, `future_predictor_reference`), on random
//! full-size B_t with the full-size synthetic seed-7 head weights; plus spec properties.

mod common;
use common::*;

use std::path::Path;

use ssr_gpu::kernels::Graph;
use ssr_gpu::model::future_predictor::{self as ffp, command_onehot, FfpHost, FfpWeights, COMMAND_ONEHOT_INPUT};
use ssr_gpu::model::keys::{model_keys, KeyGroup};
use ssr_gpu::model::planning_head::{self as head, cumulative_trajectories, HeadHost, HeadWeights, NAVI_GATE_INPUT};
use ssr_gpu::synthetic::{generate_weight, Recipe};
use ssr_gpu::tensor::DType;
use ssr_gpu::weights::{encode_f32, write_safetensors, Weights};

/// The head + FFP weights of the seed-7 case (only those keys), written to a temp file.
fn head_weights() -> (tempfile::TempDir, Weights) {
    let recipe = Recipe::load(Path::new(env!("CARGO_MANIFEST_DIR")).join("tests/golden/seed7/recipe.json")).unwrap();
    let keys = model_keys();
    let wanted = |name: &str| {
        keys.iter().any(|k| {
            k.name == name
                && (matches!(k.group, KeyGroup::Head | KeyGroup::FuturePredictor)
                    || name.contains("positional_encoding"))
        })
    };
    let data: Vec<(String, Vec<usize>, Vec<u8>)> = recipe
        .weights
        .iter()
        .filter(|e| wanted(&e.name))
        .map(|e| (e.name.clone(), e.shape.clone(), encode_f32(&generate_weight(e, recipe.seed))))
        .collect();
    assert_eq!(data.len(), 68 + 42);
    let dir = tempfile::tempdir().unwrap();
    let path = dir.path().join("head.safetensors");
    let t: Vec<(&str, &[usize], safetensors::Dtype, &[u8])> =
        data.iter().map(|(n, s, b)| (n.as_str(), s.as_slice(), safetensors::Dtype::F32, b.as_slice())).collect();
    write_safetensors(&path, &t, None).unwrap();
    let w = Weights::open_unchecked(&path).unwrap();
    (dir, w)
}

struct Case {
    out: std::collections::HashMap<String, Vec<f32>>,
    dispatches: usize,
    stages: Vec<String>,
}

fn run_head(hw: &HeadWeights, fw: Option<&FfpWeights>, bev: &[f32], k_cmd: usize) -> Case {
    let gpu = gpu();
    let mut g = Graph::new(&gpu.ctx);
    let b = g.input("bev", &[head::N_BEV, head::C], DType::F32);
    let o = hw.build(&mut g, b).unwrap();
    for t in [o.ego_fut_preds, o.scene_tokens, o.scene_tokens_decoded, o.token_attention, o.scene_pos] {
        g.mark_output(t).unwrap();
    }
    if let Some(fw) = fw {
        let f = fw.build(&mut g, b, o.scene_tokens_decoded, o.ego_fut_preds).unwrap().future_bev;
        g.mark_output(f).unwrap();
    }
    let mut stages: Vec<String> = g.ops().iter().map(|op| op.stage.clone()).collect();
    stages.dedup();
    let gate = hw.navi_gate(k_cmd).unwrap().to_vec();
    let oh = command_onehot(k_cmd);
    let mut inputs: Vec<(&str, &[f32])> = vec![("bev", bev), (NAVI_GATE_INPUT, &gate)];
    if fw.is_some() {
        inputs.push((COMMAND_ONEHOT_INPUT, &oh));
    }
    let (plan, out) = run(g, &inputs);
    assert_eq!(plan.submits(), 1);
    Case { out: out.tensors, dispatches: plan.stats().dispatches, stages }
}

#[test]
fn head_and_ffp_match_cpu_reference() {
    let gpu = gpu();
    let (_dir, w) = head_weights();
    let hh = HeadHost::load(&w).unwrap();
    let fh = FfpHost::load(&w).unwrap();
    let hw = HeadWeights::from_host(&gpu.ctx, &hh).unwrap();
    let fw = FfpWeights::from_host(&gpu.ctx, &fh).unwrap();
    let mut rng = Rng::new(11);
    let bev = rng.vec(head::N_BEV * head::C, -1.75, 1.75);

    for k_cmd in [2usize, 1] {
        let c = run_head(&hw, Some(&fw), &bev, k_cmd);
        let r = head::head_reference(&hh, &bev, k_cmd);
        let t0 = std::time::Instant::now();
        let fb = ffp::future_predictor_reference(&fh, &bev, &r.scene_tokens_decoded, &r.ego_fut_preds, k_cmd);
        eprintln!("ffp reference {:?}", t0.elapsed());
        for (name, want) in [
            ("token_attention", &r.token_attention),
            ("scene_tokens", &r.scene_tokens),
            ("head.scene_pos", &r.scene_pos),
            ("scene_tokens_decoded", &r.scene_tokens_decoded),
            ("ego_fut_preds", &r.ego_fut_preds),
            ("future_bev", &fb),
        ] {
            let e = rel_error(&c.out[name], want);
            eprintln!("k_cmd {k_cmd} {name}: rel error {e:.3e}");
            assert_close(&format!("k_cmd {k_cmd} {name}"), &c.out[name], want, 1e-4);
        }
        // token_attention rows sum to 1.
        for (s, row) in c.out["token_attention"].chunks(head::N_BEV).enumerate() {
            let sum: f64 = row.iter().map(|&v| v as f64).sum();
            assert!((sum - 1.0).abs() < 1e-4, "token {s}: attention sums to {sum}");
        }
        // trajectories = cumsum of ego_fut_preds; trajectory = trajectories[k_cmd].
        let tr = cumulative_trajectories(&c.out["ego_fut_preds"]);
        let d = &c.out["ego_fut_preds"];
        for m in 0..3 {
            let (mut x, mut y) = (0f64, 0f64);
            for t in 0..6 {
                x += d[(m * 6 + t) * 2] as f64;
                y += d[(m * 6 + t) * 2 + 1] as f64;
                assert!(
                    (tr[(m * 6 + t) * 2] as f64 - x).abs() < 1e-5 && (tr[(m * 6 + t) * 2 + 1] as f64 - y).abs() < 1e-5
                );
            }
        }
        assert!(c.stages.iter().any(|s| s.starts_with("ffp.")));
    }
}

#[test]
fn ffp_off_adds_nothing() {
    let gpu = gpu();
    let (_dir, w) = head_weights();
    let hh = HeadHost::load(&w).unwrap();
    let hw = HeadWeights::from_host(&gpu.ctx, &hh).unwrap();
    let fw = FfpWeights::load(&gpu.ctx, &w, &ssr_gpu::model::StageOptions::default()).unwrap();
    let mut rng = Rng::new(12);
    let bev = rng.vec(head::N_BEV * head::C, -1.75, 1.75);
    let off = run_head(&hw, None, &bev, 0);
    let on = run_head(&hw, Some(&fw), &bev, 0);
    assert!(!off.out.contains_key("future_bev"));
    assert!(off.stages.iter().all(|s| s.starts_with("head.")), "{:?}", off.stages);
    assert!(on.dispatches > off.dispatches);
    // The head's outputs do not depend on whether the FFP is built.
    for name in ["ego_fut_preds", "scene_tokens_decoded", "token_attention"] {
        assert_eq!(off.out[name], on.out[name], "{name}");
    }
    // Command 0 (turn right) through the reference as well.
    let r = head::head_reference(&hh, &bev, 0);
    assert_close("k_cmd 0 ego_fut_preds", &off.out["ego_fut_preds"], &r.ego_fut_preds, 1e-4);
}

#[test]
fn command_validation() {
    assert_eq!(head::command_index(&[0.0, 0.0, 1.0]).unwrap(), 2);
    assert_eq!(head::command_index(&[0.0, 1.0, 1.0]).unwrap(), 1);
    assert!(head::command_index(&[0.0, 0.0, 0.0]).is_err());
    assert!(head::command_index(&[f32::NAN, 1.0, 0.0]).is_err());
}
