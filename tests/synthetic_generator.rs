//! Cross-language check of the synthetic generator (tests/README.md, "Generator contract"):
//! regenerates every weight and every frame image of the committed golden recipe and compares
//! them with the checksums that tools/reference/generator.py wrote into it.

use ssr_gpu::synthetic::{self, Recipe, WeightDType};
use std::path::PathBuf;

fn golden_dir() -> PathBuf {
    PathBuf::from(env!("CARGO_MANIFEST_DIR")).join("tests/golden/seed7")
}

fn recipe() -> Recipe {
    Recipe::load(golden_dir().join("recipe.json")).expect("load tests/golden/seed7/recipe.json")
}

#[test]
fn every_weight_matches_its_checksum() {
    let r = recipe();
    assert_eq!(r.weights.len(), 583, "full checkpoint key count");
    let n_i64 = r.weights.iter().filter(|w| w.dtype == "I64").count();
    assert_eq!(n_i64, 53, "num_batches_tracked entries");
    let tensors = synthetic::generate_weights(&r);
    let mut failures = Vec::new();
    for (t, e) in tensors.iter().zip(&r.weights) {
        assert_eq!(t.name, e.name);
        assert_eq!(t.data.len(), e.numel(), "{}", e.name);
        assert_eq!(t.dtype == WeightDType::I64, e.dtype == "I64");
        let check = e.check.as_ref().unwrap_or_else(|| panic!("{}: no check in recipe", e.name));
        if let Err(m) = check.verify(&t.data) {
            failures.push(format!("{}: {m}", e.name));
        }
    }
    assert!(failures.is_empty(), "{} keys differ:\n{}", failures.len(), failures.join("\n"));
}

#[test]
fn every_frame_image_matches_its_checksum() {
    let r = recipe();
    assert!(r.frames.len() >= 3, "golden recipe has frames 1..3");
    for f in &r.frames {
        let d = synthetic::generate_frame(f, r.seed).expect("frame");
        assert_eq!(d.img.len(), 6 * 3 * 384 * 640);
        let check = f.img.check.as_ref().expect("image check");
        check.verify(&d.img).unwrap_or_else(|m| panic!("{}: {m}", f.name));
        // padding rows 360..384 are exactly zero, the content is not constant
        for plane in 0..18 {
            let p = &d.img[plane * 384 * 640..(plane + 1) * 384 * 640];
            assert!(p[360 * 640..].iter().all(|&v| v == 0.0), "{}: padding", f.name);
            // (min/max folds drop NaN: finiteness first)
            assert!(p.iter().all(|v| v.is_finite()), "{}: image plane {plane} not finite", f.name);
            let (mn, mx) = p[..360 * 640].iter().fold((f32::MAX, f32::MIN), |(a, b), &v| (a.min(v), b.max(v)));
            assert!(mx - mn > 1.0, "{}: image plane {plane} nearly constant", f.name);
        }
        assert_eq!(d.command.iter().filter(|&&c| c == 1.0).count(), 1, "one-hot command");
    }
    // frame 2 continues frame 1's scene, frame 3 starts another one
    assert_eq!(r.frames[0].scene_token, r.frames[1].scene_token);
    assert_ne!(r.frames[1].scene_token, r.frames[2].scene_token);
}

#[test]
fn frame_bundle_round_trips_through_safetensors() {
    let r = recipe();
    let d = synthetic::generate_frame(&r.frames[0], r.seed).unwrap();
    let dir = std::env::temp_dir().join(format!("ssr_synth_{}", std::process::id()));
    std::fs::create_dir_all(&dir).unwrap();
    let path = dir.join("frame1.safetensors");
    synthetic::write_frame_safetensors(&d, &path).unwrap();
    let bytes = std::fs::read(&path).unwrap();
    let st = safetensors::SafeTensors::deserialize(&bytes).unwrap();
    let img = st.tensor("img").unwrap();
    assert_eq!(img.shape(), &[6, 3, 384, 640]);
    assert_eq!(img.dtype(), safetensors::Dtype::F32);
    let back: Vec<f32> = img.data().chunks_exact(4).map(|c| f32::from_le_bytes(c.try_into().unwrap())).collect();
    assert_eq!(back, d.img);
    let cb = st.tensor("can_bus").unwrap();
    assert_eq!(cb.dtype(), safetensors::Dtype::F64);
    let cbv: Vec<f64> = cb.data().chunks_exact(8).map(|c| f64::from_le_bytes(c.try_into().unwrap())).collect();
    assert_eq!(cbv, d.can_bus.to_vec());
    let (_, meta) = safetensors::SafeTensors::read_metadata(&bytes).unwrap();
    assert_eq!(meta.metadata().as_ref().unwrap().get("scene_token").unwrap(), &d.scene_token);
    std::fs::remove_dir_all(&dir).ok();
}

#[test]
fn weights_file_has_all_keys_with_original_dtypes() {
    let r = recipe();
    let dir = std::env::temp_dir().join(format!("ssr_synth_w_{}", std::process::id()));
    std::fs::create_dir_all(&dir).unwrap();
    let path = dir.join("weights.safetensors");
    synthetic::write_weights_safetensors(&r, &path).unwrap();
    let bytes = std::fs::read(&path).unwrap();
    let st = safetensors::SafeTensors::deserialize(&bytes).unwrap();
    assert_eq!(st.len(), 583);
    let nbt = st.tensor("img_backbone.layer4.2.bn3.num_batches_tracked").unwrap();
    assert_eq!(nbt.dtype(), safetensors::Dtype::I64);
    assert!(nbt.shape().is_empty());
    let w = st
        .tensor("pts_bbox_head.transformer.encoder.layers.2.attentions.1.deformable_attention.sampling_offsets.bias")
        .unwrap();
    assert_eq!((w.dtype(), w.shape()), (safetensors::Dtype::F32, &[128usize][..]));
    let e = r.weights.iter().find(|e| e.name == "pts_bbox_head.bev_embedding.weight").unwrap();
    let t = st.tensor(&e.name).unwrap();
    let v: Vec<f32> = t.data().chunks_exact(4).map(|c| f32::from_le_bytes(c.try_into().unwrap())).collect();
    e.check.as_ref().unwrap().verify(&v).unwrap();
    std::fs::remove_dir_all(&dir).ok();
}
