//! The navigation command from a planned route, for inference without ground truth.
//!
//! In training the command comes from the ground-truth future (`tools/export_nuscenes.py`
//! `command_from_future`, VAD's rule): the ego's position 3 s ahead (the 6th future keyframe at
//! 2 Hz), in the ego's own frame; lateral ≥ 2 m to the right → right, ≤ −2 m (i.e. ≥ 2 m to the
//! left) → left, otherwise straight. At inference the future is unknown, so the same rule is
//! applied to the point of a route (a polyline in the global frame, e.g. from a navigation
//! system) that lies `speed × 3 s` of arc length beyond the ego's projection onto the route:
//! where the ego would be in 3 s at its current speed if it followed the route.
//!
//! The ego pose comes from the absolute `can_bus` (ssr-head.md §5.4): slots 0–1 the global
//! position (m), slot 16 the yaw in radians (slots 3–6 are `[w, w, w, w]`, not a quaternion),
//! slots 13–14 the velocity in the vehicle frame (m/s). The ego frame is nuScenes' (x forward,
//! y left); "lateral" is positive to the right, as the converter's lidar-frame x.
//!
//! A route file (`infer --route route.json`) is JSON `{"route_xy": [[x, y], ...]}`, metres in the
//! global frame, at least 2 points ([`read_route`]).

use std::path::Path;

use crate::error::{Error, Result};
use crate::io::scene::Command;

/// Look-ahead time of the rule (s): the converter's 6 future keyframes at 2 Hz.
pub const HORIZON_S: f64 = 3.0;
/// Lateral offset (m) at or beyond which the command is a turn.
pub const LATERAL_THRESHOLD_M: f64 = 2.0;

/// The command and how it was found.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct RouteCommand {
    pub command: Command,
    /// Offset of the look-ahead point to the ego's right (m, ego frame).
    pub lateral_m: f64,
    /// Offset of the look-ahead point ahead of the ego (m, ego frame).
    pub forward_m: f64,
    /// Arc length from the ego's projection to the look-ahead point (speed × 3 s).
    pub lookahead_m: f64,
    /// The look-ahead point (global frame).
    pub target_xy: [f64; 2],
}

/// The rule of `command_from_future` on a lateral offset (m, positive right).
pub fn command_from_lateral(lateral_m: f64) -> Command {
    if lateral_m >= LATERAL_THRESHOLD_M {
        Command::Right
    } else if lateral_m <= -LATERAL_THRESHOLD_M {
        Command::Left
    } else {
        Command::Straight
    }
}

/// The command for an ego with absolute `can_bus` following `route_xy` (global frame, metres):
/// see the module documentation for the rule. Errors on fewer than 2 points, non-finite values,
/// a route of zero length, or a route that ends before the look-ahead point.
pub fn command_from_route(route_xy: &[[f64; 2]], can_bus: &[f64; 18]) -> Result<RouteCommand> {
    if route_xy.len() < 2 {
        return Err(Error::InvalidInput(format!(
            "route has {} point(s); at least 2 are needed (a polyline [[x, y], ...] in the global frame)",
            route_xy.len()
        )));
    }
    if let Some(i) = route_xy.iter().position(|p| !p[0].is_finite() || !p[1].is_finite()) {
        return Err(Error::InvalidInput(format!("route point {i} is {:?} (must be finite)", route_xy[i])));
    }
    for slot in [0, 1, 13, 14, 16] {
        if !can_bus[slot].is_finite() {
            return Err(Error::InvalidInput(format!("can_bus[{slot}] is {} (must be finite)", can_bus[slot])));
        }
    }
    let ego = [can_bus[0], can_bus[1]];
    let yaw = can_bus[16];
    let speed = can_bus[13].hypot(can_bus[14]);
    let lookahead = speed * HORIZON_S;

    // Cumulative arc length at each vertex, and the closest point of the polyline to the ego
    // (the first of equally close ones).
    let mut cum = vec![0.0f64; route_xy.len()];
    let mut best = (f64::INFINITY, 0.0f64); // (squared distance, arc length of the projection)
    for i in 0..route_xy.len() - 1 {
        let (a, b) = (route_xy[i], route_xy[i + 1]);
        let d = [b[0] - a[0], b[1] - a[1]];
        let len2 = d[0] * d[0] + d[1] * d[1];
        let len = len2.sqrt();
        cum[i + 1] = cum[i] + len;
        let t =
            if len2 > 0.0 { (((ego[0] - a[0]) * d[0] + (ego[1] - a[1]) * d[1]) / len2).clamp(0.0, 1.0) } else { 0.0 };
        let p = [a[0] + t * d[0], a[1] + t * d[1]];
        let dist2 = (ego[0] - p[0]).powi(2) + (ego[1] - p[1]).powi(2);
        if dist2 < best.0 {
            best = (dist2, cum[i] + t * len);
        }
    }
    let total = cum[cum.len() - 1];
    if total <= 0.0 {
        return Err(Error::InvalidInput("route has zero length (all its points are the same)".into()));
    }
    let s = best.1 + lookahead;
    // A little slack for the rounding of the arc lengths.
    if s > total * (1.0 + 1e-12) + 1e-9 {
        return Err(Error::InvalidInput(format!(
            "route is too short: it ends {:.2} m beyond the ego's projection onto it, but the command needs the \
             point {lookahead:.2} m ahead (speed {speed:.2} m/s × {HORIZON_S} s); extend the route",
            total - best.1
        )));
    }
    let s = s.min(total);
    // The segment holding arc length s (the last one with cum[i] <= s).
    let i = (0..route_xy.len() - 1).rev().find(|&i| cum[i] <= s && cum[i + 1] > cum[i]).unwrap_or(0);
    let seg = cum[i + 1] - cum[i];
    let t = if seg > 0.0 { ((s - cum[i]) / seg).clamp(0.0, 1.0) } else { 0.0 };
    let (a, b) = (route_xy[i], route_xy[i + 1]);
    let target = [a[0] + t * (b[0] - a[0]), a[1] + t * (b[1] - a[1])];
    let (dx, dy) = (target[0] - ego[0], target[1] - ego[1]);
    let (sin, cos) = yaw.sin_cos();
    let forward = cos * dx + sin * dy;
    let left = -sin * dx + cos * dy;
    let lateral = -left;
    Ok(RouteCommand {
        command: command_from_lateral(lateral),
        lateral_m: lateral,
        forward_m: forward,
        lookahead_m: lookahead,
        target_xy: target,
    })
}

/// A route from JSON text `{"route_xy": [[x, y], ...]}`; `label` names it in errors.
pub fn parse_route(label: &str, text: &str) -> Result<Vec<[f64; 2]>> {
    let bad = |m: String| {
        Error::InvalidInput(format!(
            "route file {label}: {m} (format: {{\"route_xy\": [[x, y], ...]}}, metres, global frame)"
        ))
    };
    let v: serde_json::Value = serde_json::from_str(text).map_err(|e| bad(format!("not valid JSON: {e}")))?;
    let pts = v
        .get("route_xy")
        .ok_or_else(|| bad("no \"route_xy\" key".into()))?
        .as_array()
        .ok_or_else(|| bad("\"route_xy\" is not a list".into()))?;
    let mut route = Vec::with_capacity(pts.len());
    for (i, p) in pts.iter().enumerate() {
        let xy = p.as_array().filter(|a| a.len() == 2).and_then(|a| Some([a[0].as_f64()?, a[1].as_f64()?]));
        route.push(xy.ok_or_else(|| bad(format!("route_xy[{i}] is {p}, expected [x, y] (two numbers)")))?);
    }
    if route.len() < 2 {
        return Err(bad(format!("route_xy has {} point(s), at least 2 are needed", route.len())));
    }
    Ok(route)
}

/// Read a route file (see [`parse_route`]).
pub fn read_route(path: &Path) -> Result<Vec<[f64; 2]>> {
    let text =
        std::fs::read_to_string(path).map_err(|e| Error::io(format!("reading route file {}", path.display()), e))?;
    parse_route(&path.display().to_string(), &text)
}
