//! libFuzzer target: see `harness::weights` for what one input goes through.
#![no_main]

use libfuzzer_sys::fuzz_target;

fuzz_target!(|data: &[u8]| {
    ssr_gpu_fuzz::weights(data);
});
