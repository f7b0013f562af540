//! The temporal state machine of `SSR.forward_test` (bev-encoder.md §1.3), pure host logic.
//!
//! Per frame:
//! 1. [`SceneState::begin_frame`]`(scene_token, can_bus_abs)`: a new `scene_token` (also the very
//!    first frame) drops the previous BEV; the absolute pos (can_bus[0..3]) and yaw
//!    (can_bus[17], degrees) are remembered; with history they become f64 deltas against the
//!    previous frame (the yaw is **not** wrapped: 359° → 1° gives −358), without history they are
//!    zeroed. Returns [`FrameStep`] with `history` and the modified can_bus.
//! 2. The caller runs the encoder (history graph with `prev_bev` = the stored B_{t−1}, else the
//!    no-history graph) on `FrameStep::can_bus`.
//! 3. [`SceneState::commit_frame`]: prev_pos / prev_angle := this frame's absolute values and
//!    the previous BEV becomes present (the caller keeps B_t as prev_bev, e.g. by a graph copy).
//!
//! The BEV tensor itself lives with the caller (GPU); this type only tracks whether it is valid.

/// Persistent state (`prev_frame_info`).
#[derive(Clone, Debug, Default, PartialEq)]
pub struct SceneState {
    /// Whether a previous B_t is stored and valid for the current scene.
    pub has_prev_bev: bool,
    pub scene_token: Option<String>,
    /// Absolute position of the last committed frame (can_bus[0..3]).
    pub prev_pos: [f64; 3],
    /// Absolute yaw in degrees of the last committed frame (can_bus[17]).
    pub prev_angle: f64,
    pending: Option<([f64; 3], f64)>,
}

/// What one frame needs from the state machine.
#[derive(Clone, Debug, PartialEq)]
pub struct FrameStep {
    /// TSA with history (prev_bev, Q0) or without (x_l, x_l).
    pub history: bool,
    /// The modified can_bus (f64): [0..3] and [17] deltas or zeros, the rest absolute.
    pub can_bus: [f64; 18],
}

impl SceneState {
    /// Initial state: no previous BEV, no scene, prev_pos = 0, prev_angle = 0.
    pub fn new() -> Self {
        Self::default()
    }

    /// Steps 1–3 of §1.3 for a frame with absolute `can_bus`.
    pub fn begin_frame(&mut self, scene_token: &str, can_bus: &[f64; 18]) -> FrameStep {
        if self.scene_token.as_deref() != Some(scene_token) {
            self.has_prev_bev = false;
        }
        self.scene_token = Some(scene_token.to_string());
        let tmp_pos = [can_bus[0], can_bus[1], can_bus[2]];
        let tmp_angle = can_bus[17];
        let mut cb = *can_bus;
        if self.has_prev_bev {
            for (v, p) in cb.iter_mut().zip(self.prev_pos) {
                *v -= p;
            }
            cb[17] -= self.prev_angle;
        } else {
            cb[0] = 0.0;
            cb[1] = 0.0;
            cb[2] = 0.0;
            cb[17] = 0.0;
        }
        self.pending = Some((tmp_pos, tmp_angle));
        FrameStep { history: self.has_prev_bev, can_bus: cb }
    }

    /// Step 5 of §1.3, after B_t was computed (and stored as prev_bev by the caller).
    /// Without a preceding [`begin_frame`](Self::begin_frame) this does nothing.
    pub fn commit_frame(&mut self) {
        if let Some((pos, angle)) = self.pending.take() {
            self.prev_pos = pos;
            self.prev_angle = angle;
            self.has_prev_bev = true;
        }
    }

    /// The state right after a committed frame of `scene_token` with absolute `can_bus` (what
    /// [`begin_frame`](Self::begin_frame) then [`commit_frame`](Self::commit_frame) leave, from any
    /// state): for resuming a scene from that frame's saved BEV.
    pub fn after_frame(scene_token: &str, can_bus: &[f64; 18]) -> Self {
        let mut s = Self::new();
        s.begin_frame(scene_token, can_bus);
        s.commit_frame();
        s
    }

    /// Forget everything (back to the initial state).
    pub fn reset(&mut self) {
        *self = Self::default();
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn cb(pos: [f64; 3], yaw_deg: f64) -> [f64; 18] {
        let mut c = [0f64; 18];
        c[..3].copy_from_slice(&pos);
        for (k, v) in c.iter_mut().enumerate().take(16).skip(3) {
            *v = 0.1 * k as f64;
        }
        c[16] = yaw_deg.to_radians();
        c[17] = yaw_deg;
        c
    }

    #[test]
    fn first_frame_zeroes_deltas() {
        let mut s = SceneState::new();
        let a = cb([1234.5, -987.25, 0.75], 359.0);
        let f = s.begin_frame("scene-a", &a);
        assert!(!f.history);
        assert_eq!(&f.can_bus[..3], &[0.0, 0.0, 0.0]);
        assert_eq!(f.can_bus[17], 0.0);
        // Everything else stays absolute.
        assert_eq!(&f.can_bus[3..17], &a[3..17]);
    }

    #[test]
    fn second_frame_subtracts_in_f64_and_does_not_wrap() {
        let mut s = SceneState::new();
        let a = cb([1234.5678901, -987.25, 0.75], 359.0);
        s.begin_frame("scene-a", &a);
        s.commit_frame();
        let b = cb([1236.0000001, -985.5, 0.5], 1.0);
        let f = s.begin_frame("scene-a", &b);
        assert!(f.history);
        assert_eq!(f.can_bus[0], 1236.0000001 - 1234.5678901);
        assert_eq!(f.can_bus[1], -985.5 - -987.25);
        assert_eq!(f.can_bus[2], 0.5 - 0.75);
        assert_eq!(f.can_bus[17], -358.0);
        // can_bus[16] (radians) stays absolute.
        assert_eq!(f.can_bus[16], 1f64.to_radians());
        s.commit_frame();
        assert_eq!(s.prev_pos, [1236.0000001, -985.5, 0.5]);
        assert_eq!(s.prev_angle, 1.0);
    }

    #[test]
    fn scene_change_resets() {
        let mut s = SceneState::new();
        s.begin_frame("scene-a", &cb([10.0, 20.0, 0.0], 30.0));
        s.commit_frame();
        let f = s.begin_frame("scene-a", &cb([12.0, 21.0, 0.0], 32.0));
        assert!(f.history);
        s.commit_frame();
        let f = s.begin_frame("scene-b", &cb([500.0, 600.0, 1.0], 90.0));
        assert!(!f.history);
        assert_eq!(&f.can_bus[..3], &[0.0, 0.0, 0.0]);
        assert_eq!(f.can_bus[17], 0.0);
        s.commit_frame();
        // Next frame of scene-b subtracts scene-b's first frame.
        let f = s.begin_frame("scene-b", &cb([501.0, 600.5, 1.0], 91.5));
        assert!(f.history);
        assert_eq!(f.can_bus[0], 1.0);
        assert_eq!(f.can_bus[1], 0.5);
        assert_eq!(f.can_bus[17], 1.5);
    }

    /// A resumed state continues exactly as the state that ran the frame.
    #[test]
    fn after_frame_is_the_state_a_run_leaves() {
        let mut run = SceneState::new();
        run.begin_frame("other", &cb([3.0, 4.0, 5.0], 6.0));
        run.commit_frame();
        let a = cb([1234.5678901, -987.25, 0.75], 359.0);
        run.begin_frame("scene-a", &a);
        run.commit_frame();
        let mut resumed = SceneState::after_frame("scene-a", &a);
        assert_eq!(resumed, run);
        let b = cb([1236.0000001, -985.5, 0.5], 1.0);
        assert_eq!(resumed.begin_frame("scene-a", &b), run.begin_frame("scene-a", &b));
    }

    #[test]
    fn uncommitted_frame_keeps_old_reference() {
        let mut s = SceneState::new();
        s.begin_frame("a", &cb([1.0, 2.0, 3.0], 10.0));
        s.commit_frame();
        // A frame that failed (no commit) does not move prev_pos.
        s.begin_frame("a", &cb([5.0, 5.0, 5.0], 20.0));
        let f = s.begin_frame("a", &cb([2.0, 2.0, 3.0], 11.0));
        assert_eq!(f.can_bus[0], 1.0);
        assert_eq!(f.can_bus[17], 1.0);
        s.reset();
        assert_eq!(s, SceneState::new());
    }
}
