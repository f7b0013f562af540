//! libFuzzer target: see `harness::scene_json` for what one input goes through.
#![no_main]

use libfuzzer_sys::fuzz_target;

fuzz_target!(|data: &[u8]| {
    ssr_gpu_fuzz::scene_json(data);
});
