//! The engine can be shared between threads and a session moved to another thread (issue 9 asks
//! for this; checked at compile time, so it costs no GPU work).

use ssr_gpu::engine::{Engine, Session};

fn assert_send_sync<T: Send + Sync>() {}
fn assert_send<T: Send>() {}

#[test]
fn engine_is_send_and_sync_and_sessions_are_send() {
    assert_send_sync::<Engine>();
    assert_send::<Session>();
}
